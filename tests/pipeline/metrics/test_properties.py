"""Hypothesis properties of the detection metrics (both protocols)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, concat_matches, get_metric, match_episode, summarize

pytestmark = pytest.mark.hypothesis

Scene = Callable[..., tuple[BoxSet, BoxSet]]
_CFG = MetricsConfig()
_scene_args = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 10_000),
        "n_frames": st.integers(1, 6),
        "n_objects": st.integers(0, 12),
        "noise_m": st.floats(0.0, 1.5),
        "miss_rate": st.floats(0.0, 0.6),
        "n_fp": st.integers(0, 5),
        "extent_m": st.sampled_from([3.0, 15.0, 45.0]),
    }
)


def _values(gt: BoxSet, det: BoxSet, cfg: MetricsConfig = _CFG) -> dict[tuple[str, str, str], float]:
    return summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).as_dict()


def _assert_same(a: dict[tuple[str, str, str], float], b: dict[tuple[str, str, str], float], tol: float) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=tol, rtol=0, err_msg=str(key))


@settings(max_examples=25, deadline=None)
@given(args=_scene_args, perm_seed=st.integers(0, 1000))
def test_permutation_invariance(scene: Scene, args: dict[str, float], perm_seed: int) -> None:
    # Detections in any order; ground truth in any frame order (KITTI's ground-truth-driven greedy depends,
    # as KITTI itself, on the order of the ground truths inside a frame, so that order is kept).
    gt, det = scene(**args)
    rng = np.random.default_rng(perm_seed)
    det_p = det.take(rng.permutation(len(det)))
    frames = rng.permutation(np.unique(gt.frame_idx)) if len(gt) else np.zeros(0, np.int64)
    rank = {int(f): i for i, f in enumerate(frames)}
    gt_order = np.argsort([rank[int(f)] for f in gt.frame_idx], kind="stable") if len(gt) else np.zeros(0, int)
    _assert_same(_values(gt, det), _values(gt.take(gt_order), det_p), 1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n_frames=st.integers(10, 14))
def test_perfect_detections(scene: Scene, seed: int, n_frames: int) -> None:
    # Enough ground truth per class (>= 80 cars, all within range) for KITTI's 41 thresholds; see
    # test_kitti.py for fewer.
    gt, _ = scene(seed, n_frames=n_frames, n_objects=10, classes=(0,), extent_m=30.0)
    scores = np.random.default_rng(seed).random(len(gt))
    det = BoxSet.create(gt.frame_idx, gt.class_id, gt.boxes, gt.velocity_mps, scores)
    v = _values(gt, det)
    # Not ID-AP: KITTI's get_thresholds on a weighted recall can leave trailing slots empty when one near
    # object's weight jumps the recall by more than 1/40 (docs/metrics.md); uniform weights give AP exactly.
    assert v[("ID-AP", "car", "all")] <= 1.0
    for metric in ("AP", "AOS", "AP-R11", "AOS-R11", "nuScenes-AP", "ID-nuScenes-AP", "NDS", "ID-NDS", "NDS-devkit",
                   "ID-NDS-devkit"):
        assert v[(metric, "car", "all")] == pytest.approx(1.0, abs=1e-12), metric
    for metric in ("ATE", "ASE", "AOE", "AVE", "ID-ATE", "ID-ASE", "ID-AOE", "ID-AVE"):
        assert v[(metric, "car", "all")] == pytest.approx(0.0, abs=1e-12), metric


@settings(max_examples=25, deadline=None)
@given(args=_scene_args)
def test_bounds(scene: Scene, args: dict[str, float]) -> None:
    v = _values(*scene(**args))
    for (metric, cls, dbin), value in v.items():
        assert np.isfinite(value), (metric, cls, dbin)
        if get_metric(metric).higher_is_better:
            assert 0.0 <= value <= 1.0 + 1e-12, (metric, cls, dbin, value)
        else:
            assert value >= 0.0, (metric, cls, dbin, value)
        if metric in ("AOS", "AOS-R11"):
            assert value <= v[(metric.replace("AOS", "AP"), cls, dbin)] + 1e-12


@settings(max_examples=25, deadline=None)
@given(args=_scene_args)
def test_ap_does_not_decrease_when_threshold_loosens(scene: Scene, args: dict[str, float]) -> None:
    # nuScenes: AP at a looser centre distance is never lower.
    gt, det = scene(**args)
    nusc = []
    for thr in (0.25, 0.5, 1.0, 2.0, 4.0):
        cfg = dataclasses.replace(_CFG, nusc_dist_th_m=thr)
        nusc.append(_values(gt, det, cfg)[("nuScenes-AP", "all", "all")])
    assert all(b >= a - 1e-12 for a, b in zip(nusc, nusc[1:], strict=False)), nusc


@settings(max_examples=25, deadline=None)
@given(args=_scene_args)
def test_kitti_counts_do_not_decrease_when_overlap_loosens(scene: Scene, args: dict[str, float]) -> None:
    # KITTI: at every score threshold the true-positive count at a looser IoU is never lower. (The R40 value
    # itself is not monotone in small samples: its 41 thresholds are re-chosen from the first-pass scores,
    # e.g. [0.0727, 0.0727, 0.0727, 0.0719] at IoU 0.7, 0.5, 0.3, 0.1 on a 12-object scene.)
    gt, det = scene(**args)
    counts = []
    for thr in (0.7, 0.5, 0.3, 0.1):
        cfg = dataclasses.replace(_CFG, kitti_min_overlap={"car": thr, "pedestrian": thr})
        d = match_episode(gt, det, cfg=cfg).det
        full = d.slice_id == 0
        levels = np.unique(d.score[full])
        counts.append(np.array([d.kitti_d_tp[full & (d.score >= t)].sum() for t in levels]))
    for a, b in zip(counts, counts[1:], strict=False):
        assert (b >= a - 1e-9).all()


@settings(max_examples=25, deadline=None)
@given(args=_scene_args, d_min=st.sampled_from([1e4, 1e6]))
def test_uniform_weights_equal_unweighted(scene: Scene, args: dict[str, float], d_min: float) -> None:
    # A minimum distance beyond every box makes every weight 1 / d_min: the ID metrics must equal the plain ones.
    cfg = dataclasses.replace(_CFG, id_min_distance_m=d_min)
    v = _values(*scene(**args), cfg)
    pairs = [("ID-AP", "AP"), ("ID-nuScenes-AP", "nuScenes-AP"), ("ID-NDS", "NDS"), ("ID-NDS-devkit", "NDS-devkit")]
    pairs += [(f"ID-{t}", t) for t in ("ATE", "ASE", "AOE", "AVE")]
    for (metric, cls, dbin), value in v.items():
        for weighted, plain in pairs:
            if metric == weighted:
                assert value == pytest.approx(v[(plain, cls, dbin)], abs=1e-9), (metric, cls, dbin)


@settings(max_examples=25, deadline=None)
@given(args=_scene_args, split=st.integers(0, 6))
def test_merge_then_summarise_equals_all_at_once(scene: Scene, args: dict[str, float], split: int) -> None:
    # Two "episodes" (frames < split and >= split): matching each and concatenating equals matching the union.
    gt, det = scene(**args)
    parts = []
    for first in (True, False):
        g_sel, d_sel = (gt.frame_idx < split) == first, (det.frame_idx < split) == first
        parts.append(match_episode(gt.take(g_sel), det.take(d_sel), cfg=_CFG))
    merged = summarize(concat_matches(parts), cfg=_CFG).as_dict()
    _assert_same(merged, _values(gt, det), 1e-12)


def test_id_weighting_hand_derived() -> None:
    # nuScenes protocol, one class: a TP at 2 m (weight 1/2), an FP at 10 m (weight 1/10), score of the FP higher,
    # and a missed ground truth at 4 m (weight 1/4). Weighted: npos = 1/2 + 1/4 = 3/4.
    # Sorted: FP (0.9) then TP (0.8): tp = [0, 1/2], fp = [1/10, 1/10] -> precision [0, 5/6], recall [0, 2/3].
    # Interpolated precision at recall r in (0, 2/3]: 5r/(4 * 2/3)... np.interp between (0, 0) and (2/3, 5/6):
    # p(r) = 1.25 r; 0 above 2/3. AP = mean over r = 0.11..1.00 of max(0, p - 0.1) / 0.9.
    cfg = dataclasses.replace(_CFG, classes=("car", "pedestrian"))
    gt_boxes = np.array([[2.0, 0, 0, 4, 2, 1.5, 0], [0, 4.0, 0, 4, 2, 1.5, 0]])
    gt = BoxSet.create(np.array([0, 0]), np.array([0, 0]), gt_boxes)
    det = BoxSet.create(
        np.array([0, 0]), np.array([0, 0]), np.array([[10.0, 0, 0, 4, 2, 1.5, 0], [2.0, 0, 0, 4, 2, 1.5, 0]]),
        score=np.array([0.9, 0.8]),
    )  # fmt: skip
    r = np.linspace(0, 1, 101)[11:]
    p = np.where(r <= 2 / 3, 1.25 * r, 0.0)
    expected = np.mean(np.maximum(p - 0.1, 0)) / 0.9
    got = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).value("ID-nuScenes-AP", "car")
    assert got == pytest.approx(expected, abs=1e-12)


@settings(max_examples=15, deadline=None)
@given(args=_scene_args)
def test_distance_bin_equals_evaluating_only_its_boxes(scene: Scene, args: dict[str, float]) -> None:
    # Bin 20-40 of the full evaluation == the whole-range evaluation of just the boxes with 20 <= d < 40.
    gt, det = scene(**args)
    full = _values(gt, det)
    g = gt.take((gt.dist_m >= 20) & (gt.dist_m < 40))
    d = det.take((det.dist_m >= 20) & (det.dist_m < 40))
    alone = _values(g, d)
    for (metric, cls, dbin), value in full.items():
        if dbin == "20-40m":
            np.testing.assert_allclose(value, alone[(metric, cls, "all")], atol=1e-12, err_msg=metric)
