"""Tests of loopgap.geometry against shapely polygons and hand-derived cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from shapely.geometry import Polygon

from loopgap.geometry import (
    bev_area_intersection_pairs,
    bev_corners,
    bev_iou_matrix,
    bev_iou_pairs,
    iou3d_matrix,
    iou3d_pairs,
)


def _shapely_bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Slow oracle: IoU of each aligned pair via shapely polygons."""
    ca, cb = bev_corners(a), bev_corners(b)
    out = []
    for pa, pb in zip(ca, cb, strict=True):
        poly_a, poly_b = Polygon(pa), Polygon(pb)
        inter = poly_a.intersection(poly_b).area
        union = poly_a.area + poly_b.area - inter
        out.append(inter / union if union > 0 else 0.0)
    return np.array(out)


def _shapely_iou3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Slow oracle for 3D IoU: shapely BEV intersection times z-overlap."""
    ca, cb = bev_corners(a[:, [0, 1, 3, 4, 6]]), bev_corners(b[:, [0, 1, 3, 4, 6]])
    out = []
    for i in range(len(a)):
        inter_bev = Polygon(ca[i]).intersection(Polygon(cb[i])).area
        top = min(a[i, 2] + a[i, 5] / 2, b[i, 2] + b[i, 5] / 2)
        bottom = max(a[i, 2] - a[i, 5] / 2, b[i, 2] - b[i, 5] / 2)
        z_ov = max(0.0, top - bottom)
        inter = inter_bev * z_ov
        union = a[i, 3] * a[i, 4] * a[i, 5] + b[i, 3] * b[i, 4] * b[i, 5] - inter
        out.append(inter / union if union > 0 else 0.0)
    return np.array(out)


_coord = st.floats(-4.0, 4.0, allow_nan=False)
_size = st.floats(0.05, 6.0, allow_nan=False)
_yaw = st.floats(-7.0, 7.0, allow_nan=False)
_bev_box = st.tuples(_coord, _coord, _size, _size, _yaw)
_bev_boxes = st.lists(_bev_box, min_size=1, max_size=12).map(lambda rows: np.array(rows, dtype=np.float64))


def test_bev_corners_hand_derived() -> None:
    # Box at (1, 2), l = 4 along heading 90 deg, w = 2: the front is at y = 2 + 2 = 4, the left side at
    # x = 1 - 1 = 0 (left of a +y heading is -x). Front-left = (0, 4), rear-left = (0, 0), ...
    corners = bev_corners(np.array([[1.0, 2.0, 4.0, 2.0, np.pi / 2]]))
    expected = np.array([[[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]]])
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_iou_hand_derived_axis_aligned() -> None:
    # a = [0,2]x[0,2], b = [1,3]x[1,2]: intersection [1,2]x[1,2] = 1, union 4 + 2 - 1 = 5 -> 0.2.
    a = np.array([[1.0, 1.0, 2.0, 2.0, 0.0]])
    b = np.array([[2.0, 1.5, 2.0, 1.0, 0.0]])
    assert bev_iou_pairs(a, b)[0] == pytest.approx(0.2, abs=1e-12)


def test_iou_hand_derived_rotated_square() -> None:
    # Unit square vs the same square rotated 45 deg about its centre: the intersection is a regular octagon
    # of area 2(sqrt2 - 1) = 0.828427...; union = 2 - 0.828427 -> IoU = 0.828427 / 1.171573 = 0.707107.
    a = np.array([[0.0, 0.0, 1.0, 1.0, 0.0]])
    b = np.array([[0.0, 0.0, 1.0, 1.0, np.pi / 4]])
    octagon = 2 * (np.sqrt(2) - 1)
    assert bev_area_intersection_pairs(a, b)[0] == pytest.approx(octagon, abs=1e-12)
    assert bev_iou_pairs(a, b)[0] == pytest.approx(octagon / (2 - octagon), abs=1e-12)


@pytest.mark.parametrize(
    "yaw_offset",
    [0.0, np.pi, -np.pi, 2 * np.pi, np.pi / 2],
    ids=["same", "flipped", "flipped-neg", "full-turn", "square-quarter-turn"],
)
def test_coincident_boxes_iou_one(yaw_offset: float) -> None:
    # Square boxes: a quarter turn maps the box onto itself, so every case is the coincident box.
    boxes = np.array([[1.3, -2.1, 2.5, 2.5, 0.7], [100.0, 50.0, 2.0, 2.0, -3.0], [0.0, 0.0, 1e-3, 1e-3, 0.0]])
    other = boxes + np.array([0, 0, 0, 0, yaw_offset])
    np.testing.assert_allclose(bev_iou_pairs(boxes, other), 1.0, atol=1e-12)


def test_coincident_rectangles_iou_one() -> None:
    boxes = np.array([[1.3, -2.1, 4.2, 1.8, 0.7], [-20.0, 35.0, 0.6, 0.8, 2.9]])
    np.testing.assert_allclose(bev_iou_pairs(boxes, boxes), 1.0, atol=1e-12)
    np.testing.assert_allclose(bev_iou_pairs(boxes, boxes + [0, 0, 0, 0, np.pi]), 1.0, atol=1e-12)
    b3 = np.c_[boxes[:, :2], np.zeros(2), boxes[:, 2:4], np.ones(2), boxes[:, 4]]
    np.testing.assert_allclose(iou3d_pairs(b3, b3), 1.0, atol=1e-12)


def test_touching_boxes_iou_zero() -> None:
    c, s = np.cos(0.3), np.sin(0.3)
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.3]])
    # Edge to edge, edge to half edge, and rotated edge to edge (shifted by l along the heading).
    b = np.array([[2.0, 0.0, 2.0, 2.0, 0.0], [2.0, 1.0, 2.0, 2.0, 0.0], [2 * c, 2 * s, 2.0, 2.0, 0.3]])
    np.testing.assert_allclose(bev_iou_pairs(a, b), 0.0, atol=1e-12)
    # Corner to corner.
    corner = bev_iou_pairs(np.array([[0.0, 0, 2, 2, 0]]), np.array([[2.0, 2, 2, 2, 0]]))
    assert corner[0] == pytest.approx(0.0)


def test_nested_boxes() -> None:
    # Inner 1x2 box inside a 2x2 box, sharing two edges: IoU = 2 / 4 = 0.5 both ways; strictly inside and
    # rotated: a 1x1 square rotated 45 deg at the centre of a 4x4 square -> 1 / 16.
    outer = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 4.0, 4.0, 0.0]])
    inner = np.array([[0.5, 0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 1.0, 1.0, np.pi / 4]])
    np.testing.assert_allclose(bev_iou_pairs(outer, inner), [0.5, 1 / 16], atol=1e-12)
    np.testing.assert_allclose(bev_iou_pairs(inner, outer), [0.5, 1 / 16], atol=1e-12)


def test_degenerate_boxes_iou_zero_no_nan() -> None:
    a = np.array([[0.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0]])
    b = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.0]])
    iou = bev_iou_pairs(a, b)
    assert np.isfinite(iou).all()
    np.testing.assert_array_equal(iou, 0.0)
    flat = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 0.0, 0.0]])
    assert iou3d_pairs(flat, flat)[0] == 0.0


def test_z_overlap_hand_derived() -> None:
    # Same 4x2 footprint, h = 1.5, centres 0.75 apart: overlap 0.75 -> inter 8 * 0.75 = 6,
    # union 12 + 12 - 6 = 18 -> 1/3; disjoint in z -> 0.
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    b = np.array([[0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.3], [0.0, 0.0, 1.5, 4.0, 2.0, 1.5, 0.3]])
    np.testing.assert_allclose(iou3d_matrix(a, b), [[1 / 3, 0.0]], atol=1e-12)


def test_malformed_input_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        bev_iou_matrix(np.zeros((3, 4)), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        bev_iou_pairs(np.full((1, 5), np.nan), np.zeros((1, 5)))
    with pytest.raises(ValueError, match=">= 0"):
        iou3d_pairs(np.array([[0, 0, 0, -1.0, 1, 1, 0]]), np.zeros((1, 7)))
    with pytest.raises(ValueError, match="same length"):
        bev_iou_pairs(np.zeros((2, 5)), np.zeros((1, 5)))


def test_empty_inputs() -> None:
    assert bev_iou_matrix(np.zeros((0, 5)), np.zeros((3, 5))).shape == (0, 3)
    assert iou3d_matrix(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    assert bev_iou_pairs(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0,)


def test_random_boxes_match_shapely_seeded() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    a = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(0.1, 5, (n, 2)), rng.uniform(-4, 4, n)]
    b = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(0.1, 5, (n, 2)), rng.uniform(-4, 4, n)]
    np.testing.assert_allclose(bev_iou_pairs(a, b), _shapely_bev_iou(a, b), atol=1e-9, rtol=0)


@pytest.mark.hypothesis
@settings(max_examples=60, deadline=None)
@given(a=_bev_boxes, b=_bev_boxes)
def test_bev_iou_matrix_matches_shapely(a: np.ndarray, b: np.ndarray) -> None:
    iou = bev_iou_matrix(a, b)
    ii, jj = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    ref = _shapely_bev_iou(a[ii.ravel()], b[jj.ravel()]).reshape(iou.shape)
    np.testing.assert_allclose(iou, ref, atol=1e-9, rtol=0)
    assert ((iou >= 0) & (iou <= 1)).all()
    # Symmetry.
    np.testing.assert_allclose(bev_iou_matrix(b, a), iou.T, atol=1e-12)


@pytest.mark.hypothesis
@settings(max_examples=60, deadline=None)
@given(
    box=_bev_box,
    eps=st.sampled_from([0.0, 1e-13, -1e-13, 1e-11, 1e-7]),
    quarter=st.integers(-4, 4),
)
def test_near_coincident_boxes_match_shapely(box: tuple[float, ...], eps: float, quarter: int) -> None:
    # Tiny perturbations of a coincident pair stress the collinear-edge decision.
    a = np.array([box])
    b = a + np.array([[eps, -eps, 0.0, eps, eps + quarter * np.pi]])
    np.testing.assert_allclose(bev_iou_pairs(a, b), _shapely_bev_iou(a, b), atol=1e-7, rtol=0)


@pytest.mark.hypothesis
@settings(max_examples=40, deadline=None)
@given(
    a=arrays(np.float64, (6, 7), elements=st.floats(0.05, 4.0)),
    b=arrays(np.float64, (6, 7), elements=st.floats(0.05, 4.0)),
)
def test_iou3d_matches_shapely(a: np.ndarray, b: np.ndarray) -> None:
    iou = iou3d_pairs(a, b)
    np.testing.assert_allclose(iou, _shapely_iou3d(a, b), atol=1e-9, rtol=0)
    assert ((iou >= 0) & (iou <= 1)).all()
    np.testing.assert_allclose(iou3d_pairs(b, a), iou, atol=1e-12)


def _exact_iou(ca: np.ndarray, cb: np.ndarray) -> float:
    """IoU of two convex quadrilaterals in exact rational arithmetic (Sutherland-Hodgman on Fractions)."""
    from fractions import Fraction

    def clip(subject: list[tuple[Fraction, Fraction]], clipper: list[tuple[Fraction, Fraction]]) -> list:
        out = subject
        for k in range(len(clipper)):
            (ax, ay), (bx, by) = clipper[k], clipper[(k + 1) % len(clipper)]
            inp, out = out, []
            for j in range(len(inp)):
                (px, py), (qx, qy) = inp[j - 1], inp[j]
                sp = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
                sq = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
                if sq >= 0:
                    if sp < 0:
                        t = sp / (sp - sq)
                        out.append((px + t * (qx - px), py + t * (qy - py)))
                    out.append((qx, qy))
                elif sp >= 0:
                    t = sp / (sp - sq)
                    out.append((px + t * (qx - px), py + t * (qy - py)))
        return out

    def area(poly: list[tuple[Fraction, Fraction]]) -> Fraction:
        return abs(sum(poly[j - 1][0] * poly[j][1] - poly[j][0] * poly[j - 1][1] for j in range(len(poly)))) / 2

    pa = [(Fraction(float(x)), Fraction(float(y))) for x, y in ca]
    pb = [(Fraction(float(x)), Fraction(float(y))) for x, y in cb]
    inter = area(clip(pa, pb)) if pa else Fraction(0)
    return float(inter / (area(pa) + area(pb) - inter))


def test_adversarial_pairs_match_exact_arithmetic() -> None:
    # Near-coincident, flipped, quarter-turned (squares), touching end to end and half-nested pairs, perturbed
    # by 1e-14 .. 1e-6: nearly parallel edges are where clipping is ill-conditioned.
    rng = np.random.default_rng(3)
    n = 300
    a = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(0.05, 6, (n, 2)), rng.uniform(-7, 7, n)]
    kind = np.arange(n) % 5
    a[kind == 2, 3] = a[kind == 2, 2]
    b = a + rng.choice([0, 1e-14, 1e-12, 1e-10, 1e-8, 1e-6], (n, 5)) * rng.choice([-1, 1], (n, 5))
    b[kind == 1, 4] += np.pi
    b[kind == 2, 4] += np.pi / 2
    for k, frac in ((3, 1.0), (4, 0.5)):
        sel = kind == k
        b[sel, 0] += np.cos(a[sel, 4]) * a[sel, 2] * frac
        b[sel, 1] += np.sin(a[sel, 4]) * a[sel, 2] * frac
    b[kind == 4, 3] *= 0.5
    iou = bev_iou_pairs(a, b)
    ca, cb = bev_corners(a), bev_corners(b)
    exact = np.array([_exact_iou(ca[i], cb[i]) for i in range(n)])
    np.testing.assert_allclose(iou, exact, atol=1e-9, rtol=0)
