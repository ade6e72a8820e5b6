"""nuScenes family against nuscenes-devkit's own accumulate / calc_ap / calc_tp (within 1e-9)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, match_episode, summarize

Scene = Callable[..., tuple[BoxSet, BoxSet]]

nuscenes = pytest.importorskip("nuscenes")
pyquaternion = pytest.importorskip("pyquaternion")

from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance  # noqa: E402
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402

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
