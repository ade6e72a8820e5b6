"""Per-class evaluation ranges and distance bins (``[metrics] max_range_m``, ``distance_bins_m``).

Oracles: nuscenes-devkit's own ``filter_eval_boxes`` with its own ``detection_cvpr_2019`` class ranges, then its
``accumulate`` / ``calc_ap`` / ``calc_tp`` (the ``devkit`` preset); the slow shapely KITTI reference of conftest.py
on every box (the ``kitti`` preset: KITTI's eval has no range filter).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from loopgap.config import MetricsConfig, load_config
from loopgap.errors import ConfigError
from loopgap.pipeline.metrics import BoxSet, match_episode, summarize
from loopgap.pipeline.metrics.matching import slice_labels, slice_ranges_m

Scene = Callable[..., tuple[BoxSet, BoxSet]]

nuscenes = pytest.importorskip("nuscenes")
pyquaternion = pytest.importorskip("pyquaternion")

from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.loaders import filter_eval_boxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance  # noqa: E402
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402

_NAMES = {0: "car", 1: "pedestrian"}
_TP = {"ATE": "trans_err", "ASE": "scale_err", "AOE": "orient_err", "AVE": "vel_err"}


class _NoBikeRacks:
    """The one thing ``filter_eval_boxes`` asks a NuScenes instance: a sample's annotations, for its bike-rack
    filter (which only concerns bicycles and motorcycles); these samples have none."""

    def get(self, table: str, token: str) -> dict[str, list[str]]:
        assert table == "sample", table
        return {"anns": []}


def _eval_boxes(boxes: BoxSet, frames: list[int], is_gt: bool) -> EvalBoxes:
    """Our boxes as devkit EvalBoxes (ego frame, so the ego translation is the box's own)."""
    out = EvalBoxes()
    for f in frames:
        items = []
        for i in np.flatnonzero(boxes.frame_idx == f):
            x, y, z, length, width, height, yaw = boxes.boxes[i]
            items.append(DetectionBox(
                sample_token=str(f), translation=(x, y, z), size=(width, length, height),
                rotation=tuple(pyquaternion.Quaternion(axis=[0, 0, 1], angle=yaw).elements),
                velocity=tuple(boxes.velocity_mps[i]), ego_translation=(x, y, z),
                detection_name=_NAMES[int(boxes.class_id[i])],
                detection_score=-1.0 if is_gt else float(boxes.score[i])))
        out.add_boxes(str(f), items)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_devkit_preset_equals_the_devkit_with_its_own_class_ranges(scene: Scene, seed: int) -> None:
    # Boxes out to 60 m on each axis: beyond the pedestrian range (40 m) and the car range (50 m).
    gt, det = scene(seed, n_frames=8, n_objects=14, extent_m=60.0, noise_m=0.4)
    class_range = config_factory("detection_cvpr_2019").class_range
    assert {k: class_range[k] for k in _NAMES.values()} == {"car": 50, "pedestrian": 40}
    frames = sorted(set(gt.frame_idx.tolist()) | set(det.frame_idx.tolist()))
    egt = filter_eval_boxes(_NoBikeRacks(), _eval_boxes(gt, frames, True), class_range)  # type: ignore[arg-type]
    edet = filter_eval_boxes(_NoBikeRacks(), _eval_boxes(det, frames, False), class_range)  # type: ignore[arg-type]
    cfg = MetricsConfig(max_range_m="devkit")
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    for name in _NAMES.values():
        md = accumulate(egt, edet, name, center_distance, 1.0)
        assert s.value("nuScenes-AP", name) == pytest.approx(calc_ap(md, 0.1, 0.1), abs=1e-9, rel=0), name
        for ours, theirs in _TP.items():
            assert s.value(ours, name) == pytest.approx(calc_tp(md, 0.1, theirs), abs=1e-9, rel=0), (name, ours)


def test_the_devkit_preset_changes_what_the_study_preset_gives(scene: Scene) -> None:
    """The pedestrian range matters on such a set (else the oracle test above could not tell the presets apart)."""
    gt, det = scene(0, n_frames=8, n_objects=14, extent_m=60.0, noise_m=0.4)
    values = {}
    for preset in ("study", "devkit"):
        cfg = MetricsConfig(max_range_m=preset)
        values[preset] = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).value("nuScenes-AP", "pedestrian")
    assert values["study"] != values["devkit"]
    cfg = MetricsConfig(max_range_m="study")
    car = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).value("nuScenes-AP", "car")
    cfg = MetricsConfig(max_range_m="devkit")
    assert summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).value("nuScenes-AP", "car") == car, "car: 50 m both"


@pytest.mark.parametrize("seed", [0, 1])
def test_kitti_preset_is_an_unfiltered_evaluation(scene: Scene, kitti_ref: Callable[..., Any],
                                                  class_frames: Callable[..., Any], seed: int) -> None:
    cfg = MetricsConfig(max_range_m="kitti", kitti_min_overlap={"car": 0.5, "pedestrian": 0.25})
    # Spread to 80 m and crowded enough that thresholds change the matching.
    gt, det = scene(seed, n_frames=4, n_objects=10, extent_m=80.0, noise_m=0.3)
    assert (gt.dist_m > 60).any()
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    for c, name in enumerate(cfg.classes):
        gt_frames, det_frames = class_frames(gt, det, c)
        ap, aos = kitti_ref(gt_frames, det_frames, cfg.kitti_min_overlap[name])
        assert s.value("AP", name) == pytest.approx(ap, abs=1e-9, rel=0)
        assert s.value("AOS", name) == pytest.approx(aos, abs=1e-9, rel=0)


def test_default_slices_are_the_studys() -> None:
    # 50 m for both classes; bins 0-20, 20-40, 40-50 m: what every store so far was computed with.
    cfg = MetricsConfig()
    assert slice_labels(cfg) == ("all", "0-20m", "20-40m", "40-50m")
    expected = [[0, 50], [0, 20], [20, 40], [40, 50]]
    assert slice_ranges_m(cfg).tolist() == [[e, e] for e in expected]


@pytest.mark.parametrize(
    ("max_range_m", "labels", "car", "pedestrian"),
    [
        # The last bin ends at the class's range: a raised range keeps every box in range in one bin.
        (60.0, ("all", "0-20m", "20-40m", "40-60m"), [[0, 60], [0, 20], [20, 40], [40, 60]],
         [[0, 60], [0, 20], [20, 40], [40, 60]]),
        # Pedestrians stop at 40 m: their last bin is empty, the car's runs to 50.
        ("devkit", ("all", "0-20m", "20-40m", "40-50m"), [[0, 50], [0, 20], [20, 40], [40, 50]],
         [[0, 40], [0, 20], [20, 40], [40, 40]]),
        # No limit: the last bin has no upper edge.
        ("kitti", ("all", "0-20m", "20-40m", "40m+"), [[0, math.inf], [0, 20], [20, 40], [40, math.inf]],
         [[0, math.inf], [0, 20], [20, 40], [40, math.inf]]),
        # A range below the last edge: the 40-50 m bin starts beyond every range and is left out; 20-40 ends at 30.
        (30.0, ("all", "0-20m", "20-30m"), [[0, 30], [0, 20], [20, 30]], [[0, 30], [0, 20], [20, 30]]),
    ],
)
def test_bins_end_at_each_class_range(max_range_m: object, labels: tuple[str, ...], car: list[list[float]],
                                      pedestrian: list[list[float]]) -> None:
    cfg = MetricsConfig(max_range_m=max_range_m)  # type: ignore[arg-type]
    assert slice_labels(cfg) == labels
    ranges = slice_ranges_m(cfg)
    assert ranges[:, 0].tolist() == car and ranges[:, 1].tolist() == pedestrian


@pytest.mark.parametrize("max_range_m", [60.0, "devkit", "kitti", {"car": 45.0, "pedestrian": 25.0}])
def test_bins_partition_the_whole_range(scene: Scene, max_range_m: object) -> None:
    """Every evaluated box in range is in exactly one bin, per class (no box counts in "all" and no bin)."""
    gt, det = scene(3, n_frames=6, n_objects=16, extent_m=70.0)
    cfg = MetricsConfig(max_range_m=max_range_m)  # type: ignore[arg-type]
    m = match_episode(gt, det, cfg=cfg)
    for rows in (m.gt, m.det):
        for c in range(len(cfg.classes)):
            per_slice = [int(((rows.slice_id == s) & (rows.class_id == c)).sum()) for s in range(len(m.slices))]
            assert per_slice[0] == sum(per_slice[1:]) > 0, (c, per_slice)
            r = cfg.class_ranges_m[c]
            in_range = rows.dist_m[(rows.slice_id == 0) & (rows.class_id == c)]
            assert (in_range < r).all()


def test_class_table_and_presets_from_toml(tmp_path: Path) -> None:
    def load(text: str) -> MetricsConfig:
        (tmp_path / "loopgap.toml").write_text(text)
        return load_config(tmp_path / "loopgap.toml").config.metrics

    assert load('[metrics]\nmax_range_m = "devkit"\n').class_ranges_m == (50.0, 40.0)
    assert load('[metrics]\nmax_range_m = "kitti"\n').class_ranges_m == (math.inf, math.inf)
    assert load("[metrics.max_range_m]\ncar = 30.0\npedestrian = 20\n").class_ranges_m == (30.0, 20.0)
    assert load("[metrics]\nmax_range_m = 45\n").class_ranges_m == (45.0, 45.0)
    for text, message in [
        ('[metrics]\nmax_range_m = "nuscenes"\n', "unknown preset 'nuscenes' (known: study, devkit, kitti)"),
        ("[metrics.max_range_m]\ncar = 30.0\n", "max_range_m has no range for class 'pedestrian'"),
        ("[metrics.max_range_m]\ncar = 30.0\npedestrian = 20.0\nbus = 50.0\n",
         "max_range_m names class 'bus', which is not evaluated (classes: car, pedestrian)"),
        ("[metrics.max_range_m]\ncar = 30.0\npedestrian = -1.0\n",
         "max_range_m must be > 0 (inf for no limit), got -1.0 for 'pedestrian'"),
        ('[metrics.max_range_m]\ncar = 30.0\npedestrian = "far"\n', "metrics.max_range_m.pedestrian"),
    ]:
        with pytest.raises(ConfigError) as err:
            load(text)
        assert message in str(err.value) and "\n" not in str(err.value), str(err.value)
