"""Summarise step: NDS weighting and ablations, class means, distance slices, the episode entry point."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import DETECTION_METRICS, BoxSet, evaluate_episode, match_episode, summarize
from loopgap.pipeline.metrics.summary import nds_score

_CFG = MetricsConfig()
_ERRORS = {"ATE": 0.2, "ASE": 0.1, "AOE": 0.5, "AVE": 1.4}
_TERMS = ("ATE", "ASE", "AOE", "AVE")


def test_nds_study_weighting_hand_derived() -> None:
    # TP scores max(0, 1 - err): 0.8, 0.9, 0.5, 0 (AVE clipped) -> mean 0.55; NDS = 0.6/2 + 0.55/2 = 0.575.
    assert nds_score(0.6, _ERRORS, _TERMS, _CFG) == pytest.approx(0.575)
    # Without ATE: mean(0.9, 0.5, 0) = 0.4667 -> 0.3 + 0.2333 = 0.5333; without any TP term: AP.
    assert nds_score(0.6, _ERRORS, ("ASE", "AOE", "AVE"), _CFG) == pytest.approx(0.3 + 1.4 / 6)
    assert nds_score(0.6, _ERRORS, (), _CFG) == pytest.approx(0.6)


def test_nds_devkit_weighting_hand_derived() -> None:
    # (5 * 0.6 + 0.8 + 0.9 + 0.5 + 0) / (5 + 4) = 5.2 / 9.
    cfg = dataclasses.replace(_CFG, nds_weighting="devkit")
    assert nds_score(0.6, _ERRORS, _TERMS, cfg) == pytest.approx(5.2 / 9)
    assert nds_score(0.6, _ERRORS, (), cfg) == pytest.approx(0.6)


def _one_car_scene() -> tuple[BoxSet, BoxSet]:
    # Two frames, one car each at 10 m, detected 0.5 m off (ATE 0.5), no pedestrian at all.
    gt = BoxSet.create(
        np.array([0, 1]), np.array([0, 0]), np.array([[10.0, 0, 0, 4, 2, 1.5, 0], [0, 10.0, 0, 4, 2, 1.5, 0]]),
        np.zeros((2, 2)),
    )  # fmt: skip
    det = BoxSet.create(
        np.array([0, 1]), np.array([0, 0]), np.array([[10.5, 0, 0, 4, 2, 1.5, 0], [0, 10.5, 0, 4, 2, 1.5, 0]]),
        np.zeros((2, 2)), np.array([0.9, 0.8]),
    )  # fmt: skip
    return gt, det


def test_absent_class_devkit_rule() -> None:
    # Pedestrians have no ground truth: AP 0 and errors 1, counted in the class means.
    gt, det = _one_car_scene()
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert s.value("nuScenes-AP", "pedestrian") == 0.0
    assert s.value("ATE", "pedestrian") == 1.0
    assert s.value("nuScenes-AP") == pytest.approx(s.value("nuScenes-AP", "car") / 2)
    assert s.value("ATE") == pytest.approx((s.value("ATE", "car") + 1.0) / 2)
    assert s.value("AP") == pytest.approx(s.value("AP", "car") / 2)
    # Two perfect recalls with precision 1: nuScenes AP 1, ATE 0.5.
    assert s.value("nuScenes-AP", "car") == pytest.approx(1.0)
    assert s.value("ATE", "car") == pytest.approx(0.5)


def test_absent_class_skip_rule() -> None:
    cfg = dataclasses.replace(_CFG, absent_class="skip")
    gt, det = _one_car_scene()
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    assert np.isnan(s.value("nuScenes-AP", "pedestrian"))
    assert s.value("nuScenes-AP") == pytest.approx(s.value("nuScenes-AP", "car"))
    assert s.value("NDS") == pytest.approx(s.value("NDS", "car"))
    # A slice with no ground truth of any class has no defined class mean.
    assert np.isnan(s.value("NDS", "all", "40-50m"))


def test_distance_slices_filter_both_sides() -> None:
    # Ground truths at exactly 20 m (-> bin 20-40: lo <= d < hi), 49.9 m (-> 40-50) and 50 m (beyond range:
    # d < 50 is kept). A detection at 19.99 m belongs to 0-20 even though its ground truth is at 20 m.
    boxes = np.array([[20.0, 0, 0, 4, 2, 1.5, 0], [0, 49.9, 0, 4, 2, 1.5, 0], [0, -50.0, 0, 4, 2, 1.5, 0]])
    gt = BoxSet.create(np.zeros(3, np.int64), np.zeros(3, np.int64), boxes)
    det_boxes = np.array([[19.99, 0, 0, 4, 2, 1.5, 0]])
    det = BoxSet.create(np.zeros(1, np.int64), np.zeros(1, np.int64), det_boxes, score=np.array([0.5]))
    m = match_episode(gt, det, cfg=_CFG)
    labels = [m.slices[i] for i in m.gt.slice_id]
    assert labels == ["all", "all", "20-40m", "40-50m"]
    assert [m.slices[i] for i in m.det.slice_id] == ["all", "0-20m"]
    # Whole range: matched (0.01 m); bin 0-20: a false positive; bin 20-40: a miss.
    assert m.det.nusc_tp.tolist() == [True, False]
    s = summarize(m, cfg=_CFG)
    assert s.value("nuScenes-AP", "car", "0-20m") == 0.0
    assert s.value("nuScenes-AP", "car", "20-40m") == 0.0


def test_evaluate_episode_rows_and_perfect_plans() -> None:
    gt, det = _one_car_scene()
    plan = np.random.default_rng(0).normal(size=(2, 4, 2))
    result = evaluate_episode(gt, det, cfg=_CFG, plan_m=plan, plan_gt_m=plan.copy())
    assert result.value("ADE") == 0.0
    assert result.value("FDE") == 0.0
    keys = result.as_dict().keys()
    # The study weighting is NDS itself; only the other weighting has its own name.
    emitted = [m for m in DETECTION_METRICS if m not in ("NDS-study", "ID-NDS-study")]
    for metric in emitted:
        for cls in ("car", "pedestrian", "all"):
            for dbin in ("all", "0-20m", "20-40m", "40-50m"):
                assert (metric, cls, dbin) in keys
    assert len(result.rows) == len(emitted) * 3 * 4 + 2
    with pytest.raises(ValueError, match="both"):
        evaluate_episode(gt, det, cfg=_CFG, plan_m=plan)


def test_unknown_class_codes_are_rejected_and_minus_one_ignored() -> None:
    gt, det = _one_car_scene()
    bad = BoxSet.create(det.frame_idx, np.array([0, 5]), det.boxes, det.velocity_mps, det.score)
    with pytest.raises(ValueError, match="class code 5"):
        match_episode(gt, bad, cfg=_CFG)
    ignored = BoxSet.create(det.frame_idx, np.array([0, -1]), det.boxes, det.velocity_mps, det.score)
    assert len(match_episode(gt, ignored, cfg=_CFG).det) == 2  # one detection, in slices "all" and "0-20m"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("nds_weighting", "x", "nds_weighting"),
        ("absent_class", "y", "absent_class"),
        ("nds_tp_metrics", ("AAE",), "AAE"),
        ("distance_bins_m", (10.0, 5.0), "distance_bins_m"),
        ("kitti_min_overlap", {"car": 0.7}, "pedestrian"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(_CFG, **{field: value})


def test_matches_round_trip_through_columns() -> None:
    gt, det = _one_car_scene()
    m = match_episode(gt, det, cfg=_CFG)
    back = type(m).from_columns(m.det_columns(), m.gt_columns(), m.slices, m.classes)
    assert summarize(back, cfg=_CFG).as_dict() == summarize(m, cfg=_CFG).as_dict()
    with pytest.raises(ValueError, match="missing"):
        type(m).from_columns({}, m.gt_columns(), m.slices, m.classes)


def test_empty_and_degenerate_episodes_are_defined() -> None:
    # No boxes at all: AP 0 / errors 1 (devkit rule, both classes absent); no plan frame: ADE NaN (invalid).
    empty = BoxSet.empty()
    r = evaluate_episode(empty, empty, cfg=_CFG, plan_m=np.zeros((0, 4, 2)), plan_gt_m=np.zeros((0, 4, 2)))
    assert r.value("NDS") == 0.0
    assert r.value("ATE") == 1.0
    assert np.isnan(r.value("ADE"))
    # A zero-size ground truth and its identical detection: IoU 0 (no KITTI match), ASE term 1, no NaN.
    boxes = np.array([[1.0, 0, 0, 0, 0, 0, 0], [5.0, 0, 0, 4, 2, 1.5, 0]])
    z = BoxSet.create(np.array([0, 0]), np.array([0, 0]), boxes, np.zeros((2, 2)), np.array([0.5, 0.4]))
    m = match_episode(z, z, cfg=_CFG)
    full = m.det.slice_id == 0
    assert m.det.kitti_tp[full].tolist() == [False, True]
    assert m.det.scale_err[full].tolist() == [1.0, 0.0]
    assert all(np.isfinite(v) for v in summarize(m, cfg=_CFG).as_dict().values())
