"""``loopgap.evaluate`` against nuscenes-devkit's ``DetectionEval`` on nuScenes-format results JSON.

The oracle is the devkit itself: its ``EvalBoxes.deserialize`` reads the same JSON, its ``filter_eval_boxes``
applies its own ``class_range`` (and the ``num_pts == 0`` filter), and ``DetectionEval.evaluate`` (built
without a dataset: it only needs ``cfg``, ``gt_boxes`` and ``pred_boxes``) runs ``accumulate`` / ``calc_ap`` /
``calc_tp`` per class and threshold, with its cone and barrier rules, into ``DetectionMetrics``. Every field of
its ``serialize()`` is compared within 1e-9. The scenes are global (each sample's ego somewhere else, boxes
rotated by arbitrary yaw quaternions), reach 60 m, hold every nuScenes class, tied scores, NaN velocities,
attributes and boxes with zero LiDAR points.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from loopgap.pipeline.eval import NUSCENES_CLASSES, EvalInputError, evaluate

nuscenes = pytest.importorskip("nuscenes")
pyquaternion = pytest.importorskip("pyquaternion")

from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.loaders import filter_eval_boxes  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig, DetectionMetrics  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402

_ATTRS = {"car": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
          "pedestrian": ["pedestrian.moving", "pedestrian.standing"],
          "bicycle": ["cycle.with_rider", "cycle.without_rider"]}
_SIZES = {"car": (1.9, 4.5, 1.6), "truck": (2.5, 7.0, 3.0), "bus": (2.9, 11.0, 3.5), "trailer": (2.5, 10.0, 3.8),
          "construction_vehicle": (2.8, 6.5, 3.2), "pedestrian": (0.7, 0.7, 1.8), "motorcycle": (0.8, 2.1, 1.5),
          "bicycle": (0.6, 1.7, 1.3), "traffic_cone": (0.4, 0.4, 1.0), "barrier": (2.5, 0.5, 1.0)}


class _NoBikeRacks:
    """The one thing ``filter_eval_boxes`` asks a NuScenes instance: a sample's annotations (for its bike-rack
    filter); these samples have none."""

    def get(self, table: str, token: str) -> dict[str, list[str]]:
        assert table == "sample", table
        return {"anns": []}


def _quat(yaw: float, rng: np.random.Generator) -> list[float]:
    # A little roll and pitch too: quaternion_yaw must read the heading of any rotation.
    q = (pyquaternion.Quaternion(axis=[0, 0, 1], angle=yaw)
         * pyquaternion.Quaternion(axis=[1, 0, 0], angle=float(rng.normal(0, 0.05))))
    return [float(v) for v in q.elements]


def make_scene(seed: int, n_samples: int = 12, per_sample: int = 30) -> tuple[dict[str, Any], dict[str, Any],
                                                                              dict[str, np.ndarray]]:
    """GT and results files (JSON dicts) and each sample's ego position."""
    rng = np.random.default_rng(seed)
    gt: dict[str, list[dict[str, Any]]] = {}
    det: dict[str, list[dict[str, Any]]] = {}
    ego = {}
    for s in range(n_samples):
        token = f"sample-{seed}-{s:03d}"
        e = np.array([rng.uniform(-2000, 2000), rng.uniform(-2000, 2000), rng.uniform(0, 5)])
        ego[token] = e
        gt[token], det[token] = [], []
        for _ in range(per_sample):
            name = str(rng.choice(NUSCENES_CLASSES))
            r, a = rng.uniform(0, 60), rng.uniform(-np.pi, np.pi)
            t = e + np.array([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.3)])
            size = np.array(_SIZES[name]) * rng.uniform(0.9, 1.1, 3)
            yaw = float(rng.uniform(-np.pi, np.pi))
            vel = [float("nan")] * 2 if rng.random() < 0.1 else [float(v) for v in rng.normal(0, 3, 2)]
            attr = str(rng.choice(_ATTRS[name])) if name in _ATTRS and rng.random() < 0.9 else ""
            gt[token].append({
                "sample_token": token, "translation": [float(v) for v in t], "size": [float(v) for v in size],
                "rotation": _quat(yaw, rng), "velocity": vel, "ego_translation": [float(v) for v in t - e],
                "num_pts": int(rng.choice([0, 3, 40], p=[0.08, 0.2, 0.72])), "detection_name": name,
                "detection_score": -1.0, "attribute_name": attr,
            })
            if rng.random() < 0.85:
                noise = rng.normal(0, 0.8 if rng.random() < 0.5 else 0.25, 2)
                pred_attr = attr if rng.random() < 0.7 else str(rng.choice(_ATTRS.get(name, [""])))
                # Barriers are symmetric: a detector often gets them backwards (the devkit's period-pi rule).
                flip = np.pi if name == "barrier" and rng.random() < 0.4 else 0.0
                det[token].append({
                    "sample_token": token, "translation": [float(t[0] + noise[0]), float(t[1] + noise[1]), float(t[2])],
                    "size": [float(v) for v in size * rng.uniform(0.85, 1.15, 3)],
                    "rotation": _quat(yaw + flip + float(rng.normal(0, 0.3 if rng.random() < 0.8 else 2.5)), rng),
                    "velocity": [float(v) for v in rng.normal(0, 3, 2)], "detection_name": name,
                    # Scores on a coarse grid: ties, whose order the devkit fixes (later box first).
                    "detection_score": float(np.round(rng.random(), 2)), "attribute_name": pred_attr,
                })
        for _ in range(int(rng.integers(2, 8))):  # false positives, some beyond the ranges
            name = str(rng.choice(NUSCENES_CLASSES))
            r, a = rng.uniform(0, 60), rng.uniform(-np.pi, np.pi)
            det[token].append({
                "sample_token": token, "translation": [float(e[0] + r * np.cos(a)), float(e[1] + r * np.sin(a)), 0.0],
                "size": list(_SIZES[name]), "rotation": _quat(float(rng.uniform(-3, 3)), rng),
                "velocity": [0.0, 0.0], "detection_name": name, "detection_score": float(np.round(rng.random(), 2)),
                "attribute_name": "",
            })
    return {"results": gt, "meta": {}}, {"results": det, "meta": {"use_lidar": True}}, ego


def devkit(gt: dict[str, Any], det: dict[str, Any], ego: dict[str, np.ndarray], cfg: DetectionConfig,
           keep: Any = None) -> dict[str, Any]:
    """``DetectionEval.evaluate`` on the two files, as its ``__init__`` would prepare them."""
    gt_boxes = EvalBoxes.deserialize(gt["results"], DetectionBox)
    pred_boxes = EvalBoxes.deserialize(det["results"], DetectionBox)
    for boxes in (gt_boxes, pred_boxes):  # add_center_dist: the box centre minus the sample's ego position
        for token in boxes.sample_tokens:
            for b in boxes[token]:
                b.ego_translation = tuple(float(v) for v in np.asarray(b.translation) - ego[token])
    ranges = dict(cfg.class_range)
    if keep is not None:  # a distance bin lo <= d < hi: the devkit run on only that bin's boxes
        for boxes in (gt_boxes, pred_boxes):
            for token in boxes.sample_tokens:
                boxes.boxes[token] = [b for b in boxes[token] if keep(b.ego_dist)]
    ev = DetectionEval.__new__(DetectionEval)
    ev.cfg, ev.verbose = cfg, False
    ev.gt_boxes = filter_eval_boxes(_NoBikeRacks(), gt_boxes, ranges)  # type: ignore[arg-type]
    ev.pred_boxes = filter_eval_boxes(_NoBikeRacks(), pred_boxes, ranges)  # type: ignore[arg-type]
    metrics, _ = ev.evaluate()
    return json.loads(json.dumps(metrics.serialize()))


def assert_same(ours: dict[str, Any], ref: dict[str, Any], where: str = "") -> None:
    """Every devkit field within 1e-9 (NaN where the devkit has NaN)."""
    def close(a: Any, b: Any, path: str) -> None:
        if isinstance(b, dict):
            assert set(a) == set(b), path
            for k in b:
                close(a[k], b[k], f"{path}.{k}")
        else:
            if math.isnan(b):
                assert math.isnan(a), path
            else:
                assert a == pytest.approx(b, abs=1e-9, rel=0), path
    for key in ("label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores", "nd_score"):
        close(json.loads(json.dumps(ours[key])), ref[key], f"{where}{key}")


def _cfg(**kw: Any) -> DetectionConfig:
    return DetectionConfig.deserialize({**config_factory("detection_cvpr_2019").serialize(), **kw})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equals_devkit_detection_eval_at_the_standard_thresholds(tmp_path: Path, seed: int) -> None:
    gt, det, ego = make_scene(seed)
    # A real submission carries no ego_translation: eval takes each sample's ego position from the ground truth.
    for boxes in det["results"].values():
        for b in boxes:
            assert "ego_translation" not in b
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "det.json").write_text(json.dumps(det))
    res = evaluate(tmp_path / "gt.json", tmp_path / "det.json")
    ref = devkit(gt, det, ego, _cfg())
    assert ref["mean_ap"] > 0.05 and ref["nd_score"] > 0.1, "the scene must exercise the metrics"
    assert_same(res.summary, ref)
    assert set(res.summary["label_aps"]["car"]) == {"0.5", "1.0", "2.0", "4.0"} or set(
        json.loads(json.dumps(res.summary))["label_aps"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}
    # The written file is the devkit's: DetectionMetrics reads it back with the same NDS.
    path = res.write(tmp_path / "out")
    back = json.loads(path.read_text())
    assert {"label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores", "nd_score",
            "eval_time", "cfg"} <= set(back)
    back["cfg"]["max_boxes_per_sample"] = 500
    again = DetectionMetrics.deserialize(back)
    assert again.nd_score == pytest.approx(ref["nd_score"], abs=1e-9, rel=0)
    assert again.mean_ap == pytest.approx(ref["mean_ap"], abs=1e-9, rel=0)


@pytest.mark.parametrize("seed", [3, 4])
def test_equals_devkit_at_one_metre(seed: int) -> None:
    gt, det, ego = make_scene(seed)
    res = evaluate(gt, det, dist_ths=[1.0], dist_th_tp=1.0)
    assert_same(res.summary, devkit(gt, det, ego, _cfg(dist_ths=[1.0], dist_th_tp=1.0)))


def test_each_distance_bin_equals_the_devkit_on_that_bins_boxes() -> None:
    gt, det, ego = make_scene(5, n_samples=10)
    res = evaluate(gt, det)
    by_bin = res.summary["loopgap"]["devkit"]["all"]
    assert list(by_bin) == ["all", "0-20m", "20-40m", "40-50m"]
    for label, lo, hi in (("0-20m", 0, 20), ("20-40m", 20, 40), ("40-50m", 40, 50)):
        ref = devkit(gt, det, ego, _cfg(), keep=lambda d, lo=lo, hi=hi: lo <= d < hi)
        assert_same(by_bin[label], ref, f"{label}: ")


def test_each_group_equals_the_devkit_on_that_groups_samples() -> None:
    gt, det, ego = make_scene(6, n_samples=9)
    tokens = list(gt["results"])
    scene_of = {t: f"scene-{i % 3}" for i, t in enumerate(tokens)}
    for f in (gt, det):
        for t, boxes in f["results"].items():
            for b in boxes:
                b["scene_token"] = scene_of[t]
    res = evaluate(gt, det, group_by="scene_token")
    assert res.summary["loopgap"]["groups"] == ["all", "scene-0", "scene-1", "scene-2"]
    assert_same(res.summary, devkit(gt, det, ego, _cfg()))
    for scene in ("scene-0", "scene-1", "scene-2"):
        sub_gt = {"results": {t: b for t, b in gt["results"].items() if scene_of[t] == scene}}
        sub_det = {"results": {t: b for t, b in det["results"].items() if scene_of[t] == scene}}
        assert_same(res.summary["loopgap"]["devkit"][scene]["all"], devkit(sub_gt, sub_det, ego, _cfg()), scene)
    # loopgap's rows per group too: a group's KITTI AP is the evaluation of its frames alone.
    alone = evaluate({"results": {t: b for t, b in gt["results"].items() if scene_of[t] == "scene-1"}},
                     {"results": {t: b for t, b in det["results"].items() if scene_of[t] == "scene-1"}})
    for metric in ("AP", "AOS", "NDS", "ID-AP"):
        assert res.value(metric, "car", group="scene-1") == pytest.approx(alone.value(metric, "car"), abs=1e-12)


def test_chosen_classes_and_range_preset() -> None:
    gt, det, ego = make_scene(7)
    res = evaluate(gt, det, classes=["car", "pedestrian"], max_range_m="kitti")
    cfg = _cfg(class_range=dict.fromkeys(NUSCENES_CLASSES, math.inf))
    ref = devkit(gt, det, ego, cfg)
    for c in ("car", "pedestrian"):
        for th in ("0.5", "1.0", "2.0", "4.0"):
            assert json.loads(json.dumps(res.summary))["label_aps"][c][th] == pytest.approx(ref["label_aps"][c][th],
                                                                                           abs=1e-9, rel=0)
        for m, v in ref["label_tp_errors"][c].items():
            assert res.summary["label_tp_errors"][c][m] == pytest.approx(v, abs=1e-9, rel=0)
    assert set(res.summary["label_aps"]) == {"car", "pedestrian"}
    assert {r["class"] for r in res.rows} == {"car", "pedestrian", "all"}
    assert res.summary["loopgap"]["distance_bins"][-1] == "40m+"


def test_tables_equal_json(tmp_path: Path) -> None:
    """The same boxes as Parquet tables in the ego frame give the same devkit fields as the JSON."""
    gt, det, ego = make_scene(8, n_samples=6)
    res_json = evaluate(gt, det, classes=["car", "pedestrian", "bicycle"])

    def table(f: dict[str, Any], is_gt: bool) -> pa.Table:
        rows = []
        for t, boxes in f["results"].items():
            for b in boxes:
                if b.get("num_pts", -1) == 0:
                    continue
                p = np.asarray(b["translation"]) - ego[t]
                q = pyquaternion.Quaternion(b["rotation"])
                v = np.dot(q.rotation_matrix, [1, 0, 0])
                rows.append({"frame_idx": t, "class": b["detection_name"], "x_m": p[0], "y_m": p[1], "z_m": p[2],
                             "length_m": b["size"][1], "width_m": b["size"][0], "height_m": b["size"][2],
                             "yaw_rad": float(np.arctan2(v[1], v[0])), "vx_mps": b["velocity"][0],
                             "vy_mps": b["velocity"][1], "score": b["detection_score"],
                             "attribute": b["attribute_name"]})
        return pa.Table.from_pylist(rows)

    import pyarrow.parquet as pq

    pq.write_table(table(gt, True), tmp_path / "gt.parquet")
    pq.write_table(table(det, False), tmp_path / "det.parquet")
    res_tab = evaluate(tmp_path / "gt.parquet", tmp_path / "det.parquet", classes=["car", "pedestrian", "bicycle"],
                       max_range_m="devkit")
    assert_same(res_tab.summary, json.loads(json.dumps(res_json.summary)))


def _write(tmp_path: Path, name: str, data: Any) -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_bad_input_names_the_file(tmp_path: Path) -> None:
    gt, det, _ = make_scene(9, n_samples=2, per_sample=4)
    g = _write(tmp_path, "gt.json", gt)
    with pytest.raises(EvalInputError, match=r"det\.json: not valid JSON"):
        evaluate(g, _write(tmp_path, "det.json", '{"results": {'))
    with pytest.raises(EvalInputError, match=r"det2\.json: no 'results' object"):
        evaluate(g, _write(tmp_path, "det2.json", {"meta": {}}))
    broken = copy.deepcopy(det)
    del next(iter(broken["results"].values()))[0]["translation"]
    with pytest.raises(EvalInputError, match=r"det3\.json: results\['sample-9-000'\]\[0\]: missing 'translation'"):
        evaluate(g, _write(tmp_path, "det3.json", broken))
    odd = copy.deepcopy(det)
    next(iter(odd["results"].values()))[0]["detection_name"] = "unicorn"
    with pytest.raises(EvalInputError, match=r"det4\.json: unknown class 'unicorn'"):
        evaluate(g, _write(tmp_path, "det4.json", odd))
    with pytest.raises(EvalInputError, match=r"unknown class 'unicorn'"):
        evaluate(pa.table({"frame_idx": [0], "class": ["car"], **{c: [1.0] for c in (
            "x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")}}),
            pa.table({"frame_idx": [0], "class": ["car"], "score": [0.5], **{c: [1.0] for c in (
                "x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")}}), classes=["unicorn"])
    no_ego = copy.deepcopy(gt)
    for boxes in no_ego["results"].values():
        for b in boxes:
            del b["ego_translation"]
    with pytest.raises(EvalInputError, match=r"gt5\.json: sample 'sample-9-000': no box of the sample has "
                                             r"'ego_translation'"):
        evaluate(_write(tmp_path, "gt5.json", no_ego), det)
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"frame_idx": [0], "class": ["car"]}), tmp_path / "t.parquet")
    with pytest.raises(EvalInputError, match=r"t\.parquet: missing column 'x_m'"):
        evaluate(tmp_path / "t.parquet", tmp_path / "t.parquet")
    with pytest.raises(EvalInputError, match=r"nope\.json: no such file"):
        evaluate(tmp_path / "nope.json", g)
