"""NMS and the score threshold against a brute-force shapely reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from loopgap.agent.postprocess import PostprocessConfig, bev_overlap, nms_bev, postprocess


def _poly(b: np.ndarray) -> Polygon:
    x, y, length, w, yaw = b[0], b[1], b[3], b[4], b[6]
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, w / 2
    pts = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
    return Polygon(pts)


def _brute_nms(
    boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, thr: float, groups: np.ndarray
) -> np.ndarray:
    """Textbook sequential greedy NMS with shapely IoU."""
    order = np.argsort(-scores, kind="stable")
    keep = np.zeros(len(scores), dtype=bool)
    polys = [_poly(b) for b in boxes]
    kept: list[int] = []
    for i in order:
        ok = True
        for j in kept:
            if classes[i] != classes[j] or groups[i] != groups[j]:
                continue
            inter = polys[i].intersection(polys[j]).area
            union = polys[i].area + polys[j].area - inter
            if union > 0 and inter / union > thr:
                ok = False
                break
        if ok:
            kept.append(int(i))
            keep[i] = True
    return keep


def _random_scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    boxes = np.zeros((n, 7))
    # Clustered centres so that many boxes overlap.
    centres = rng.uniform(-6, 6, (max(1, n // 4), 2))
    boxes[:, :2] = centres[rng.integers(0, centres.shape[0], n)] + rng.normal(0, 0.8, (n, 2))
    boxes[:, 2] = 0.8
    boxes[:, 3] = rng.uniform(0.5, 5.0, n)
    boxes[:, 4] = rng.uniform(0.5, 2.2, n)
    boxes[:, 5] = 1.6
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    # Quantised scores create ties, which must break by input order in both implementations.
    scores = np.round(rng.uniform(0, 1, n), 1)
    classes = rng.integers(0, 2, n)
    groups = rng.integers(0, 2, n)
    return boxes, scores, classes, groups


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 40), thr=st.sampled_from([0.0, 0.1, 0.2, 0.5]))
def test_nms_matches_brute_force(seed: int, n: int, thr: float) -> None:
    boxes, scores, classes, groups = _random_scene(np.random.default_rng(seed), n)
    got = nms_bev(boxes, scores, classes, thr, groups)
    want = _brute_nms(boxes, scores, classes, thr, groups)
    np.testing.assert_array_equal(got, want)


def test_nms_hand_case() -> None:
    # Two 4x2 cars 1 m apart along x: intersection 3x2 = 6, union 8 + 8 - 6 = 10, IoU 0.6 > 0.2, so the
    # lower-scored one goes. A third car 10 m away survives; a pedestrian on top of the first survives
    # (other class).
    boxes = np.array(
        [[0, 0, 0, 4, 2, 1.5, 0], [1, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0], [0, 0, 0, 0.5, 0.5, 1.7, 0]],
        dtype=float,
    )
    keep = nms_bev(boxes, np.array([0.9, 0.8, 0.5, 0.4]), np.array([0, 0, 0, 1]), 0.2)
    np.testing.assert_array_equal(keep, [True, False, True, True])


def test_nms_chain_needs_rounds() -> None:
    # A suppresses B, B would suppress C, but B is gone so C survives (exact greedy, not one-shot).
    # A-B and B-C: offset 1.5 m of 4 m boxes -> IoU 2.5x2 / (16 - 5) = 0.45; A-C: offset 3 -> 1x2/(16-2) = 0.14.
    boxes = np.array([[0, 0, 0, 4, 2, 1, 0], [1.5, 0, 0, 4, 2, 1, 0], [3.0, 0, 0, 4, 2, 1, 0]], dtype=float)
    keep = nms_bev(boxes, np.array([0.9, 0.8, 0.7]), np.zeros(3, int), 0.2)
    np.testing.assert_array_equal(keep, [True, False, True])


def test_postprocess_threshold_is_inclusive() -> None:
    boxes = np.array([[0, 0, 0, 4, 2, 1, 0], [20, 0, 0, 4, 2, 1, 0], [40, 0, 0, 4, 2, 1, 0]], dtype=float)
    idx = postprocess(boxes, np.array([0.3, 0.29, 0.9]), np.zeros(3, int), PostprocessConfig())
    np.testing.assert_array_equal(idx, [0, 2])


def test_nms_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        nms_bev(np.zeros((3, 5)), np.zeros(3), np.zeros(3, int), 0.2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_bev_overlap_agrees_with_shapely(seed: int) -> None:
    rng = np.random.default_rng(seed)
    boxes, _, _, _ = _random_scene(rng, 30)
    bev = boxes[:, [0, 1, 3, 4, 6]]
    ii, jj = np.triu_indices(30, 1)
    got = bev_overlap(bev[ii], bev[jj])
    areas = np.array([_poly(boxes[i]).intersection(_poly(boxes[j])).area for i, j in zip(ii, jj, strict=True)])
    # Positive-area intersections must be found; disjoint ones (beyond a hair) must not.
    assert got[areas > 1e-9].all()
    dist = np.array([_poly(boxes[i]).distance(_poly(boxes[j])) for i, j in zip(ii, jj, strict=True)])
    assert not got[dist > 1e-9].any()
