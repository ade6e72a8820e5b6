"""nuScenes family against nuscenes-devkit's own accumulate / calc_ap / calc_tp, and both NDS weightings against
its DetectionMetrics (within 1e-9)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, match_episode, summarize

Scene = Callable[..., tuple[BoxSet, BoxSet]]

nuscenes = pytest.importorskip("nuscenes")
pyquaternion = pytest.importorskip("pyquaternion")

import nuscenes.eval.detection.data_classes as devkit_data_classes  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance  # noqa: E402
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp  # noqa: E402
from nuscenes.eval.detection.constants import DETECTION_NAMES  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig, DetectionMetrics  # noqa: E402

_NAMES = {0: "car", 1: "pedestrian"}
_TP = {"ATE": "trans_err", "ASE": "scale_err", "AOE": "orient_err", "AVE": "vel_err"}
# No range filter and one bin: the devkit is given exactly the boxes we evaluate.
_CFG = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6))


def _eval_boxes(boxes: BoxSet, frames: list[int], is_gt: bool) -> EvalBoxes:
    """Our boxes as devkit EvalBoxes, samples in frame order and boxes in input order."""
    out = EvalBoxes()
    for f in frames:
        sel = np.flatnonzero(boxes.frame_idx == f)
        items = []
        for i in sel:
            x, y, z, length, width, height, yaw = boxes.boxes[i]
            items.append(
                DetectionBox(
                    sample_token=str(f),
                    translation=(x, y, z),
                    size=(width, length, height),
                    rotation=tuple(pyquaternion.Quaternion(axis=[0, 0, 1], angle=yaw).elements),
                    velocity=tuple(boxes.velocity_mps[i]),
                    detection_name=_NAMES[int(boxes.class_id[i])],
                    detection_score=-1.0 if is_gt else float(boxes.score[i]),
                )
            )
        out.add_boxes(str(f), items)
    return out


def _assert_matches_devkit(gt: BoxSet, det: BoxSet, dist_th: float = 1.0) -> None:
    cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), nusc_dist_th_m=dist_th)
    frames = sorted(set(gt.frame_idx.tolist()) | set(det.frame_idx.tolist()))
    egt, edet = _eval_boxes(gt, frames, True), _eval_boxes(det, frames, False)
    summary = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    for name in _NAMES.values():
        md = accumulate(egt, edet, name, center_distance, dist_th)
        assert summary.value("nuScenes-AP", name) == pytest.approx(calc_ap(md, 0.1, 0.1), abs=1e-9, rel=0)
        for ours, theirs in _TP.items():
            expected = calc_tp(md, 0.1, theirs)
            assert summary.value(ours, name) == pytest.approx(expected, abs=1e-9, rel=0), (name, ours)


@pytest.mark.parametrize(
    ("seed", "kwargs"),
    [
        (0, {"noise_m": 0.3}),
        (1, {"noise_m": 0.6, "miss_rate": 0.4}),
        (2, {"noise_m": 0.9, "n_fp": 8}),
        (3, {"noise_m": 0.4, "extent_m": 3.0}),  # crowded: many competing candidates
        (4, {"noise_m": 0.2, "nan_velocity_rate": 1.0}),  # no velocities: AVE = 1
        (5, {"noise_m": 0.5, "extent_m": 6.0, "n_objects": 14}),
    ],
    ids=["good", "misses", "noisy-fp", "crowded", "no-velocity", "dense"],
)
def test_random_scenes_equal_devkit(scene: Scene, seed: int, kwargs: dict[str, float]) -> None:
    gt, det = scene(seed, n_frames=6, **kwargs)
    _assert_matches_devkit(gt, det)


def test_tied_scores_follow_devkit_order(scene: Scene) -> None:
    # Scores rounded to one decimal: many ties, so the devkit's "later detection first" order decides.
    gt, det = scene(7, n_frames=6, noise_m=0.5, extent_m=3.0)
    det = BoxSet.create(det.frame_idx, det.class_id, det.boxes, det.velocity_mps, np.round(det.score, 1))
    _assert_matches_devkit(gt, det)


def test_other_distance_threshold_equals_devkit(scene: Scene) -> None:
    gt, det = scene(8, n_frames=5, noise_m=1.0)
    _assert_matches_devkit(gt, det, dist_th=2.0)


def test_perfect_detections_equal_devkit_and_are_perfect(scene: Scene) -> None:
    gt, _ = scene(9, n_frames=5)
    det = BoxSet.create(gt.frame_idx, gt.class_id, gt.boxes, gt.velocity_mps, np.linspace(0.1, 1, len(gt)))
    _assert_matches_devkit(gt, det)
    summary = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    assert summary.value("nuScenes-AP") == pytest.approx(1.0)
    for t in _TP:
        assert summary.value(t) == pytest.approx(0.0, abs=1e-12)
    assert summary.value("NDS") == pytest.approx(1.0)


def test_no_detections_equal_devkit(scene: Scene) -> None:
    gt, _ = scene(10, n_frames=4)
    _assert_matches_devkit(gt, BoxSet.empty())


def test_noise_only_equal_devkit(scene: Scene) -> None:
    # Detections nowhere near any ground truth: no match, AP 0 and every error 1 (no_predictions).
    gt, det = scene(11, n_frames=4)
    far = det.boxes.copy()
    far[:, 0] += 500.0
    noise = BoxSet.create(det.frame_idx, det.class_id, far, det.velocity_mps, det.score)
    _assert_matches_devkit(gt, noise)
    summary = summarize(match_episode(gt, noise, cfg=_CFG), cfg=_CFG)
    assert summary.value("nuScenes-AP") == 0.0
    assert summary.value("ATE") == 1.0


def test_class_without_ground_truth_equals_devkit(scene: Scene) -> None:
    # Only cars in the ground truth; pedestrian detections exist: devkit gives AP 0 and errors 1.
    gt, det = scene(12, n_frames=4, classes=(0,))
    ped = BoxSet.create(det.frame_idx, np.ones(len(det), np.int64), det.boxes, det.velocity_mps, det.score)
    both = BoxSet.create(
        np.r_[det.frame_idx, ped.frame_idx], np.r_[det.class_id, ped.class_id], np.r_[det.boxes, ped.boxes],
        np.r_[det.velocity_mps, ped.velocity_mps], np.r_[det.score, ped.score],
    )  # fmt: skip
    _assert_matches_devkit(gt, both)


def _devkit_metrics(gt: BoxSet, det: BoxSet, class_names: tuple[str, ...], weight: float) -> DetectionMetrics:
    """The devkit's DetectionMetrics as DetectionEval.evaluate fills it, for the given classes at one 1 m
    threshold (TP_METRICS is narrowed to the study's four terms by the caller: no AAE)."""
    cfg = DetectionConfig(
        class_range=dict.fromkeys(DETECTION_NAMES, 1e6), dist_fcn="center_distance", dist_ths=[1.0], dist_th_tp=1.0,
        min_recall=0.1, min_precision=0.1, max_boxes_per_sample=500, mean_ap_weight=weight,  # type: ignore[arg-type]
    )  # fmt: skip
    cfg.class_names = class_names  # type: ignore[assignment]  # the devkit averages over cfg.class_names
    frames = sorted(set(gt.frame_idx.tolist()) | set(det.frame_idx.tolist()))
    egt, edet = _eval_boxes(gt, frames, True), _eval_boxes(det, frames, False)
    metrics = DetectionMetrics(cfg)
    for name in class_names:
        md = accumulate(egt, edet, name, center_distance, 1.0)
        metrics.add_label_ap(name, 1.0, calc_ap(md, 0.1, 0.1))
        for theirs in _TP.values():
            metrics.add_label_tp(name, theirs, calc_tp(md, 0.1, theirs))
    return metrics


@pytest.mark.parametrize(
    ("seed", "kwargs"),
    [
        (30, {"noise_m": 0.3}),
        (31, {"noise_m": 0.8, "miss_rate": 0.4, "n_fp": 6}),
        (32, {"noise_m": 0.2, "nan_velocity_rate": 1.0}),  # AVE = 1: a zero TP score
        (33, {"noise_m": 0.4, "classes": (0,)}),  # no pedestrian: AP 0, errors 1 in the mean
    ],
    ids=["good", "noisy", "no-velocity", "absent-class"],
)
def test_both_nds_weightings_equal_devkit_detection_metrics(
    scene: Scene, monkeypatch: pytest.MonkeyPatch, seed: int, kwargs: dict[str, object]
) -> None:
    # The study drops AAE (no attributes in CARLA): the devkit's NDS over the same four TP terms.
    monkeypatch.setattr(devkit_data_classes, "TP_METRICS", list(_TP.values()))
    gt, det = scene(seed, n_frames=6, **kwargs)
    study = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    devkit_cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), nds_weighting="devkit")
    devkit = summarize(match_episode(gt, det, cfg=devkit_cfg), cfg=devkit_cfg)
    for classes, ours in [((n,), n) for n in _NAMES.values()] + [(tuple(_NAMES.values()), "all")]:
        m = _devkit_metrics(gt, det, classes, 5.0)
        expected = m.nd_score
        # The study's weighting from the devkit's own class-mean AP and TP scores.
        expected_study = 0.5 * m.mean_ap + 0.5 * float(np.mean(list(m.tp_scores.values())))
        assert study.value("NDS-devkit", ours) == pytest.approx(expected, abs=1e-9, rel=0), ours
        assert study.value("NDS", ours) == pytest.approx(expected_study, abs=1e-9, rel=0), ours
        # nds_weighting = "devkit": NDS is the devkit's, and the study's is stored beside it.
        assert devkit.value("NDS", ours) == pytest.approx(expected, abs=1e-9, rel=0), ours
        assert devkit.value("NDS-study", ours) == pytest.approx(expected_study, abs=1e-9, rel=0), ours
    assert ("NDS-study", "all", "all") not in study.as_dict()
    assert ("NDS-devkit", "all", "all") not in devkit.as_dict()
    # The two weightings differ here (else the test could not tell them apart).
    assert abs(study.value("NDS") - study.value("NDS-devkit")) > 1e-3


def test_nds_devkit_uses_the_configured_mean_ap_weight(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(devkit_data_classes, "TP_METRICS", list(_TP.values()))
    gt, det = scene(34, n_frames=6, noise_m=0.5)
    cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), nds_mean_ap_weight=2.0)
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    expected = _devkit_metrics(gt, det, tuple(_NAMES.values()), 2.0).nd_score
    assert s.value("NDS-devkit") == pytest.approx(expected, abs=1e-9, rel=0)


def test_id_nds_devkit_combines_the_id_values_as_the_devkit(scene: Scene) -> None:
    # ID-NDS-devkit = (5 ID-nuScenes-AP + sum max(0, 1 - ID-err)) / 9 on the stored ID values, per class and mean.
    gt, det = scene(35, n_frames=6, noise_m=0.4)
    s = summarize(match_episode(gt, det, cfg=_CFG), cfg=_CFG)
    for cls in (*_NAMES.values(), "all"):
        tp_scores = [max(0.0, 1.0 - s.value(f"ID-{t}", cls)) for t in _TP]
        expected = (5 * s.value("ID-nuScenes-AP", cls) + sum(tp_scores)) / (5 + 4)
        assert s.value("ID-NDS-devkit", cls) == pytest.approx(expected, abs=1e-12, rel=0), cls
        assert s.value("ID-NDS-devkit", cls) != s.value("NDS-devkit", cls)
