"""KITTI AP_R40 / AOS and AP_R11 / AOS_R11: hand-derived cases, the coincident-box case and a slow shapely reference."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, match_episode, summarize
from loopgap.pipeline.metrics.kitti import get_thresholds

Scene = Callable[..., tuple[BoxSet, BoxSet]]
_CFG = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6))


def _car(x: float, y: float, yaw: float = 0.0, length: float = 4.0, width: float = 2.0) -> list[float]:
    return [x, y, 0.0, length, width, 1.5, yaw]


def _boxes(frames: list[int], rows: list[list[float]], scores: list[float] | None = None) -> BoxSet:
    return BoxSet.create(np.array(frames), np.zeros(len(frames), np.int64), np.array(rows), score=scores)


def test_get_thresholds_hand_derived() -> None:
    # 4 ground truths, TP scores 0.9, 0.8: i=0: l=0.25, r=0.5, c=0 -> (0.5 - 0) < (0 - 0.25) is false -> keep
    # 0.9, c = 0.025; i=1 is the last score -> keep 0.8.
    np.testing.assert_array_equal(get_thresholds(np.array([0.9, 0.8]), np.array([0.25, 0.5])), [0.9, 0.8])
    # 80 ground truths, 80 TPs: keeps i = 0, 1, then every other one (3, 5, ..., 79): 2 + 39 = 41 thresholds.
    scores = np.linspace(1, 0.01, 80)
    kept = get_thresholds(scores, np.arange(1, 81) / 80)
    assert len(kept) == 41
    np.testing.assert_array_equal(kept, scores[[0, 1, *range(3, 80, 2)]])
    assert len(get_thresholds(np.zeros(0), np.zeros(0))) == 0


def test_hand_derived_ap_and_aos() -> None:
    # One frame, two square cars (2 x 2 m) and three detections:
    #   d0 score 0.9 on gt0 (IoU 1), d1 score 0.8 far away (FP), d2 score 0.7 on gt1 rotated by 90 deg
    #   (a square: IoU 1, similarity (1 + cos 90deg) / 2 = 0.5).
    # First pass TP scores [0.9, 0.7] -> thresholds [0.9, 0.7] (both kept, see the test above).
    # t=0.9: tp 1, fp 0 -> p = 1, aos = 1.  t=0.7: tp 2, fp 1 -> p = 2/3, aos = (1 + 0.5) / 3 = 0.5.
    # Slots 2..40 are 0; envelope unchanged. R40 = p[1..40] / 40: AP = (2/3)/40 = 1/60, AOS = 0.5/40 = 1/80.
    gt = _boxes([0, 0], [_car(0, 0, 0, 2, 2), _car(10, 0, 0, 2, 2)])
    det = _boxes([0, 0, 0], [_car(0, 0, 0, 2, 2), _car(30, 0, 0, 2, 2), _car(10, 0, np.pi / 2, 2, 2)], [0.9, 0.8, 0.7])
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert s.value("AP", "car") == pytest.approx(1 / 60, abs=1e-12)
    assert s.value("AOS", "car") == pytest.approx(1 / 80, abs=1e-12)


def test_perfect_with_few_ground_truths_cannot_reach_one() -> None:
    # KITTI's thresholds: with 4 ground truths every TP is one threshold, so only slots 0..3 are filled:
    # perfect detections give R40 = 3/40 (a property of the protocol, documented in docs/metrics.md).
    rows = [_car(10 * i, 0) for i in range(4)]
    gt = _boxes([0, 0, 1, 1], rows)
    det = _boxes([0, 0, 1, 1], rows, [0.9, 0.8, 0.7, 0.6])
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert s.value("AP", "car") == pytest.approx(3 / 40, abs=1e-12)


def test_perfect_with_many_ground_truths_is_one() -> None:
    # 80 ground truths -> 41 thresholds (see test_get_thresholds_hand_derived), all with precision 1.
    n = 80
    rows = [_car(10.0 * (i % 8), 10.0 * (i // 8)) for i in range(n)]
    frames = [i % 4 for i in range(n)]
    gt = _boxes(frames, rows)
    det = _boxes(frames, rows, list(np.linspace(1, 0.01, n)))
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert s.value("AP", "car") == pytest.approx(1.0, abs=1e-12)
    assert s.value("AOS", "car") == pytest.approx(1.0, abs=1e-12)
    assert s.value("ID-AP", "car") == pytest.approx(1.0, abs=1e-12)


def test_coincident_boxes_match() -> None:
    # Detections exactly on their ground truths (IoU 1 via the coincident-box path of the geometry,
    # which the classic KITTI kernel gets wrong), including a detection flipped by 180 degrees.
    n = 80
    rows = [_car(7.3 * (i % 8) - 20, 5.1 * (i // 8) - 20, yaw=0.37 * i) for i in range(n)]
    det_rows = [r.copy() for r in rows]
    det_rows[5][6] += np.pi
    gt = _boxes([0] * n, rows)
    det = _boxes([0] * n, det_rows, list(np.linspace(1, 0.01, n)))
    m = match_episode(gt, det, cfg=_CFG)
    full = m.det.slice_id == 0
    assert m.det.kitti_tp[full].all()
    np.testing.assert_allclose(m.det.kitti_iou[full], 1.0, atol=1e-12)
    s = summarize(m, cfg=_CFG)
    assert s.value("AP", "car") == pytest.approx(1.0, abs=1e-12)
    # The flipped one has similarity (1 + cos pi) / 2 = 0 -> AOS below 1.
    assert s.value("AOS", "car") < 1.0


def test_threshold_is_strict() -> None:
    # 3 x 2 x 1.5 boxes 1 m apart along the heading: intersection 2 x 2 x 1.5 = 6, union 9 + 9 - 6 = 12
    # -> IoU exactly 0.5 (also in floating point). At min_overlap 0.5 it is no match (overlap > min_overlap);
    # at 0.49 it is.
    gt = _boxes([0], [_car(0, 0, length=3.0)])
    det = _boxes([0], [_car(1, 0, length=3.0)], [0.5])
    for thr, expected in ((0.5, False), (0.49, True)):
        cfg = MetricsConfig(
            max_range_m=1e6, distance_bins_m=(0.0, 1e6), kitti_min_overlap={"car": thr, "pedestrian": 0.5}
        )
        m = match_episode(gt, det, cfg=cfg)
        full = m.det.slice_id == 0
        assert m.det.kitti_tp[full].tolist() == [expected]
        assert m.det.kitti_pass1_tp[full].tolist() == [expected]


@pytest.mark.parametrize(
    ("seed", "kwargs"),
    [
        (0, {"noise_m": 0.2, "extent_m": 10.0}),
        (1, {"noise_m": 0.3, "extent_m": 3.0, "n_fp": 6}),  # crowded: thresholds change the matching
        (2, {"noise_m": 0.1, "extent_m": 2.0, "n_objects": 12}),
        (3, {"noise_m": 0.4, "miss_rate": 0.5, "extent_m": 5.0}),
    ],
    ids=["sparse", "crowded", "very-crowded", "misses"],
)
def test_random_scenes_equal_slow_reference(
    scene: Scene, kitti_ref: Callable[..., Any], class_frames: Callable[..., Any], seed: int,
    kwargs: dict[str, float],
) -> None:
    cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), kitti_min_overlap={"car": 0.5, "pedestrian": 0.25})
    gt, det = scene(seed, n_frames=4, **kwargs)
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    for c, name in enumerate(cfg.classes):
        gt_frames, det_frames = class_frames(gt, det, c)
        ap, aos = kitti_ref(gt_frames, det_frames, cfg.kitti_min_overlap[name])
        assert s.value("AP", name) == pytest.approx(ap, abs=1e-9, rel=0)
        assert s.value("AOS", name) == pytest.approx(aos, abs=1e-9, rel=0)


def test_no_ground_truth_gives_zero() -> None:
    s = summarize(match_episode(BoxSet.empty(), _boxes([0], [_car(0, 0)], [0.5]), cfg=_CFG), cfg=_CFG)
    assert s.value("AP", "car") == 0.0
    assert s.value("AOS", "car") == 0.0


def test_hand_derived_r11() -> None:
    # One frame, ten 2 x 2 m cars 10 m apart, each detected exactly (IoU 1), scores 1.0, 0.9, ..., 0.1; the
    # car of score 0.6 is detected rotated by 90 degrees (a square: IoU 1, similarity (1 + cos 90deg)/2 = 0.5).
    # Three false positives far away, scores 0.95, 0.55, 0.52.
    # 10 ground truths: every TP score is a threshold (recall steps of 0.1 > 1/40), slots 0..9.
    # At the k-th TP (tp = k + 1): fp = 0, 1, 1, 1, 1, 3, 3, 3, 3, 3 ->
    #   p   = 1, 2/3, 3/4, 4/5, 5/6, 6/9, 7/10, 8/11, 9/12, 10/13
    #   aos = 1, 2/3, 3/4, 4/5, 4.5/6, 5.5/9, 6.5/10, 7.5/11, 8.5/12, 9.5/13 (one TP counts 0.5 from k = 4 on).
    # Envelope max(p[i:]): p = 1, 5/6 (x4), 10/13 (x5), then 0; aos = 1, 4/5 (x3), 3/4, 9.5/13 (x5), then 0.
    # R11 samples slots 0, 4, 8 (recall 0, 0.1, 0.2 of 0..1 in 40 steps; slots 12..40 are 0):
    #   AP-R11 = (1 + 5/6 + 10/13) / 11, AOS-R11 = (1 + 3/4 + 9.5/13) / 11;
    # R40 sums slots 1..40: AP = (4 * 5/6 + 5 * 10/13) / 40, AOS = (3 * 4/5 + 3/4 + 5 * 9.5/13) / 40.
    scores = [1.0 - 0.1 * k for k in range(10)]
    gt = _boxes([0] * 10, [_car(10.0 * k, 0, 0, 2, 2) for k in range(10)])
    det_rows = [_car(10.0 * k, 0, np.pi / 2 if k == 4 else 0.0, 2, 2) for k in range(10)]
    det_rows += [_car(10.0 * k, 50.0, 0, 2, 2) for k in range(3)]
    det = _boxes([0] * 13, det_rows, [*scores, 0.95, 0.55, 0.52])
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert s.value("AP-R11", "car") == pytest.approx((1 + 5 / 6 + 10 / 13) / 11, abs=1e-12)
    assert s.value("AOS-R11", "car") == pytest.approx((1 + 3 / 4 + 9.5 / 13) / 11, abs=1e-12)
    assert s.value("AP", "car") == pytest.approx((4 * 5 / 6 + 5 * 10 / 13) / 40, abs=1e-12)
    assert s.value("AOS", "car") == pytest.approx((3 * 4 / 5 + 3 / 4 + 5 * 9.5 / 13) / 40, abs=1e-12)
    # Class mean: no pedestrian ground truth -> 0 counted (absent_class = "devkit").
    assert s.value("AP-R11") == pytest.approx(s.value("AP-R11", "car") / 2, abs=1e-15)


def test_r11_of_perfect_detections() -> None:
    # 4 ground truths fill slots 0..3 only: R11 sees slot 0 alone -> 1/11 (R40: 3/40, the test above).
    # 80 ground truths fill all 41 slots with precision 1 -> R11 = 1.
    rows = [_car(10 * i, 0) for i in range(4)]
    few = summarize(match_episode(_boxes([0, 0, 1, 1], rows), _boxes([0, 0, 1, 1], rows, [0.9, 0.8, 0.7, 0.6]),
                                  cfg=_CFG), cfg=_CFG)  # fmt: skip
    assert few.value("AP-R11", "car") == pytest.approx(1 / 11, abs=1e-12)
    rows = [_car(10.0 * (i % 8), 10.0 * (i // 8)) for i in range(80)]
    frames = [i % 4 for i in range(80)]
    many = summarize(match_episode(_boxes(frames, rows), _boxes(frames, rows, list(np.linspace(1, 0.01, 80))),
                                   cfg=_CFG), cfg=_CFG)  # fmt: skip
    assert many.value("AP-R11", "car") == pytest.approx(1.0, abs=1e-12)
    assert many.value("AOS-R11", "car") == pytest.approx(1.0, abs=1e-12)


def _kitti_get_map(prec: np.ndarray, stride: int = 4) -> float:
    """KITTI's ``get_mAP`` (eval.py), as a plain loop: every ``stride``-th slot of the curve, summed, / 11."""
    sums = 0.0
    for i in range(0, len(prec), stride):
        sums = sums + prec[i]
    return sums / 11


@pytest.mark.parametrize(
    ("seed", "n_frames", "kwargs"),
    [
        (20, 4, {"noise_m": 0.2, "extent_m": 10.0}),
        (21, 4, {"noise_m": 0.3, "extent_m": 3.0, "n_fp": 6}),  # crowded: thresholds change the matching
        (22, 12, {"noise_m": 0.15, "n_objects": 10, "extent_m": 12.0}),  # > 40 cars: get_thresholds thins
        (23, 6, {"noise_m": 0.4, "miss_rate": 0.5, "extent_m": 5.0}),
    ],
    ids=["sparse", "crowded", "thinned", "misses"],
)
def test_r11_of_random_scenes_equals_kitti_sampling_of_reference_curve(
    scene: Scene, kitti_ref_curves: Callable[..., Any], class_frames: Callable[..., Any], seed: int, n_frames: int,
    kwargs: dict[str, float],
) -> None:
    cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), kitti_min_overlap={"car": 0.5, "pedestrian": 0.25})
    gt, det = scene(seed, n_frames=n_frames, **kwargs)
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    nonzero = 0
    for c, name in enumerate(cfg.classes):
        gt_frames, det_frames = class_frames(gt, det, c)
        prec, aos = kitti_ref_curves(gt_frames, det_frames, cfg.kitti_min_overlap[name])
        assert s.value("AP-R11", name) == pytest.approx(_kitti_get_map(prec), abs=1e-12, rel=0)
        assert s.value("AOS-R11", name) == pytest.approx(_kitti_get_map(aos), abs=1e-12, rel=0)
        nonzero += _kitti_get_map(prec) > 0 and np.count_nonzero(prec[4::4]) > 0
    assert nonzero  # the scenes reach past slot 0, so the sampling itself is exercised


def test_r11_with_other_sample_counts(scene: Scene, kitti_ref_curves: Callable[..., Any],
                                      class_frames: Callable[..., Any]) -> None:
    # 21 points: recall 0, 0.1, ..., 1 are slots 0, 2, ..., 20; 25 points have no slot at every tenth -> NaN.
    gt, det = scene(24, n_frames=6, noise_m=0.2, extent_m=10.0)
    gt_frames, det_frames = class_frames(gt, det, 0)
    base = {"max_range_m": 1e6, "distance_bins_m": (0.0, 1e6), "kitti_min_overlap": {"car": 0.5, "pedestrian": 0.25}}
    cfg = MetricsConfig(**base, kitti_num_sample_pts=21)  # type: ignore[arg-type]
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    prec, _ = kitti_ref_curves(gt_frames, det_frames, 0.5, 21)
    assert s.value("AP-R11", "car") == pytest.approx(_kitti_get_map(prec, stride=2), abs=1e-12, rel=0)
    cfg = MetricsConfig(**base, kitti_num_sample_pts=25)  # type: ignore[arg-type]
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    assert np.isnan(s.value("AP-R11", "car")) and np.isnan(s.value("AOS-R11", "car"))
    assert np.isfinite(s.value("AP", "car"))


def test_r11_without_ground_truth_is_zero() -> None:
    s = summarize(match_episode(BoxSet.empty(), _boxes([0], [_car(0, 0)], [0.5]), cfg=_CFG), cfg=_CFG)
    assert s.value("AP-R11", "car") == 0.0
    assert s.value("AOS-R11", "car") == 0.0
