"""The shortcuts of the metric kernels (issue 14, speed) give the values of the plain computation.

* ``_may_reach`` (the bound that drops KITTI near pairs before the exact intersection) never drops a pair
  whose BEV or 3D IoU exceeds the threshold, checked against shapely's intersection, and does drop pairs.
* ``_cummean_rows`` is ``cummean`` row by row, bit for bit.
* ``kitti_ap`` / ``nusc_ap_and_errors`` given the shared sort orders equal the calls that sort themselves.
* ``summarize`` of rows in any order of (slice, class) groups equals that of the rows grouped by a mask.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, Matches, match_episode, summarize
from loopgap.pipeline.metrics._kitti_matching import _may_reach
from loopgap.pipeline.metrics.kitti import kitti_ap
from loopgap.pipeline.metrics.matching import DetMatches, GtMatches
from loopgap.pipeline.metrics.nuscenes import _cummean_rows, cummean, devkit_order, nusc_ap_and_errors

from .conftest import bev_iou, iou3d

Scene = Callable[..., tuple[BoxSet, BoxSet]]


def _pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Box pairs from far apart to identical: random offsets, sizes (some zero), yaws (some 90 degrees off)."""
    a = np.c_[rng.uniform(-2, 2, (n, 3)), rng.uniform(0.3, 5, (n, 3)), rng.uniform(-np.pi, np.pi, n)]
    b = a.copy()
    b[:, :2] += rng.normal(0, 1.0, (n, 2)) * rng.choice([0.0, 0.05, 0.3, 1.0, 3.0], n)[:, None]
    b[:, 2] += rng.normal(0, 0.5, n) * rng.choice([0.0, 1.0], n)
    b[:, 3:6] *= rng.uniform(0.5, 1.5, (n, 3)) ** rng.choice([0.0, 1.0], n)[:, None]
    b[:, 6] += rng.choice([0.0, 1e-9, 0.1, np.pi / 2, np.pi, rng.uniform(-3, 3)], n)
    # Degenerate boxes (zero width or height) and swapped length/width (the same footprint, rotated).
    b[rng.random(n) < 0.05, 4] = 0.0
    a[rng.random(n) < 0.05, 5] = 0.0
    swap = rng.random(n) < 0.05
    b[swap, 3], b[swap, 4], b[swap, 6] = b[swap, 4], b[swap, 3], b[swap, 6] + np.pi / 2
    return a, b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bound_keeps_every_pair_that_can_match(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = _pairs(rng, 1500)
    bev = np.array([bev_iou(p, q) for p, q in zip(a, b, strict=True)])
    iou = np.array([iou3d(p, q) for p, q in zip(a, b, strict=True)])
    for thr in (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99):
        may = _may_reach(a, b, np.full(len(a), thr))
        needed = (bev > thr - 1e-9) | (iou > thr - 1e-9)
        assert may[needed].all(), f"threshold {thr}: pairs {np.flatnonzero(needed & ~may)[:5]} dropped"
        if thr >= 0.3:
            # The bound is worth its cost only if it drops pairs that cannot match.
            assert (~may).sum() > 0.2 * (~needed).sum()


def test_bound_is_tight_for_aligned_boxes() -> None:
    # Axis-aligned boxes: the bounding rectangles are the boxes, so the bound is the exact intersection.
    # a: 4 x 2 at the origin; b: 4 x 2 at x = 1.2 -> intersection 2.8 x 2 = 5.6, union 16 - 5.6 = 10.4,
    # BEV IoU 0.5385; same z and height 1 -> the 3D IoU is the same 0.5385.
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    b = np.array([[1.2, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    assert _may_reach(a, b, np.array([0.538]))[0]
    assert not _may_reach(a, b, np.array([0.54]))[0]
    # Rotated by 90 degrees (length along y), the same pair in b's frame: still exact.
    ra, rb = a.copy(), b.copy()
    ra[:, [0, 1]], rb[:, [0, 1]] = a[:, [1, 0]], b[:, [1, 0]]
    ra[:, 6] = rb[:, 6] = np.pi / 2
    assert _may_reach(ra, rb, np.array([0.538]))[0]
    assert not _may_reach(ra, rb, np.array([0.54]))[0]


def test_cummean_rows_equal_cummean_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    x = rng.exponential(1.0, (4, 500))
    x[0, rng.random(500) < 0.3] = np.nan
    x[1, :] = np.nan  # all NaN: ones, as the devkit
    x[2, :7] = np.nan  # NaN before the first value: 0 there
    w = rng.uniform(0.01, 1.0, 500)
    for weights in (None, w):
        rows = _cummean_rows(x, weights)
        for k in range(4):
            np.testing.assert_array_equal(rows[k], cummean(x[k], weights))


def test_shared_orders_give_the_same_curves(scene: Scene) -> None:
    cfg = MetricsConfig()
    gt, det = scene(seed=5, n_frames=40, n_objects=12, noise_m=0.4, miss_rate=0.2, n_fp=3, extent_m=45.0)
    m = match_episode(gt, det, cfg=cfg)
    d, g = m.det, m.gt
    sel, gsel = (d.slice_id == 0) & (d.class_id == 0), (g.slice_id == 0) & (g.class_id == 0)
    # Quantised scores: ties, where the devkit order is the stable one.
    score = np.round(d.score[sel], 1)
    order, by_score = devkit_order(score), np.argsort(score)
    args = (score, d.kitti_d_tp_w[sel], d.kitti_d_fp_w[sel], d.kitti_d_sim[sel], d.kitti_pass1_tp[sel],
            float(gsel.sum()))
    kw = {"gt_weight": g.weight[gsel], "pass1_weight": d.kitti_pass1_gt_weight[sel]}
    plain, shared = kitti_ap(*args, **kw), kitti_ap(*args, **kw, order=order, by_score=by_score)
    assert (plain.ap, plain.aos, plain.ap_r11) == (shared.ap, shared.aos, shared.ap_r11)
    np.testing.assert_array_equal(plain.thresholds, shared.thresholds)
    errors = np.stack([d.trans_err_m[sel], d.scale_err[sel], d.orient_err_rad[sel], d.vel_err_mps[sel]])
    nkw = {"gt_weight": g.weight[gsel], "tp_weight": d.nusc_gt_weight[sel], "fp_weight": d.weight[sel]}
    a = nusc_ap_and_errors(score, d.nusc_tp[sel], errors, float(gsel.sum()), **nkw)
    b = nusc_ap_and_errors(score, d.nusc_tp[sel], errors, float(gsel.sum()), **nkw, order=order)
    assert (a.ap, a.errors) == (b.ap, b.errors)


def test_summary_of_shuffled_groups_equals_grouped(scene: Scene) -> None:
    # summarize sorts the rows into (slice, class) groups, keeping each group's own order; a matches table
    # whose groups come interleaved in another order must give the very same values.
    cfg = MetricsConfig()
    gt, det = scene(seed=11, n_frames=30, n_objects=10, noise_m=0.5, miss_rate=0.2, n_fp=4, extent_m=45.0)
    m = match_episode(gt, det, cfg=cfg)
    # Quantised scores: with ties the order inside a group decides the curves (the devkit's tie order).
    m = Matches(det=dataclasses.replace(m.det, score=np.round(m.det.score, 1)), gt=m.gt, slices=m.slices,
                classes=m.classes)
    rng = np.random.default_rng(0)

    def interleave(slice_id: np.ndarray, class_id: np.ndarray) -> np.ndarray:
        # A random permutation that keeps the order inside every (slice, class) group.
        key = slice_id * 10 + class_id
        pos = np.argsort(rng.random(len(key)), kind="stable")
        out = np.empty(len(key), dtype=np.int64)
        for k in np.unique(key):
            slots = np.sort(pos[key == k])
            out[slots] = np.flatnonzero(key == k)
        return out

    def reordered(di: np.ndarray, gi: np.ndarray) -> Matches:
        inv = np.empty(len(gi), dtype=np.int64)
        inv[gi] = np.arange(len(gi))
        det_cols = {k: v[di] for k, v in m.det_columns().items()}
        for k in ("nusc_gt", "kitti_gt", "kitti_bev_gt"):
            det_cols[k] = np.where(det_cols[k] >= 0, inv[np.maximum(det_cols[k], 0)], -1)
        gt_cols = {k: v[gi] for k, v in m.gt_columns().items()}
        return Matches(det=DetMatches(**det_cols), gt=GtMatches(**gt_cols), slices=m.slices, classes=m.classes)

    di, gi = interleave(m.det.slice_id, m.det.class_id), interleave(m.gt.slice_id, m.gt.class_id)
    assert not np.array_equal(di, np.arange(len(di)))  # the rows are reordered
    # Grouped already (no sort needed), as match_episode gives them (classes interleaved), and shuffled.
    grouped = reordered(np.lexsort((m.det.class_id, m.det.slice_id)), np.lexsort((m.gt.class_id, m.gt.slice_id)))
    ref = summarize(m, cfg=cfg).as_dict()
    for other in (grouped, reordered(di, gi)):
        b = summarize(other, cfg=cfg).as_dict()
        assert ref.keys() == b.keys()
        assert all(ref[k] == b[k] or (np.isnan(ref[k]) and np.isnan(b[k])) for k in ref)
