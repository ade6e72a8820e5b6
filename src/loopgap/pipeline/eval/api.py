"""``loopgap.evaluate``: read the two inputs, choose classes and ranges, run the engine, assemble the summary."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from loopgap._typing import NDArrayAny, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.eval.engine import (
    ALL_GROUPS,
    NUSCENES_CLASSES,
    Prepared,
    devkit_fields,
    devkit_metrics,
    loopgap_rows,
)
from loopgap.pipeline.eval.inputs import EvalInputError, RawBoxes, centre_on_ego, read_boxes
from loopgap.pipeline.metrics import BoxSet

__all__ = ["DEVKIT_DIST_THS", "EvalResult", "evaluate"]

#: The devkit's ``detection_cvpr_2019`` thresholds (m) and the one of its TP errors.
DEVKIT_DIST_THS = (0.5, 1.0, 2.0, 4.0)
DEVKIT_DIST_TH_TP = 2.0
#: KITTI's 3D IoU for classes the configuration gives none: vehicles as KITTI's Car, the rest as its
#: Pedestrian and Cyclist.
_VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle", "van", "vehicle"}
Source: TypeAlias = str | Path | pa.Table | Mapping[str, Any]


@dataclass(frozen=True, kw_only=True)
class EvalResult:
    """What ``loopgap eval`` computes.

    Attributes:
        summary: The ``metrics_summary.json`` content: the devkit's fields for every frame and the whole
            range, and loopgap's under ``"loopgap"`` (docs/eval.md).
        rows: loopgap's metrics, ``{"group", "class", "distance_bin", "metric", "value"}`` each.
    """

    summary: dict[str, Any]
    rows: tuple[dict[str, Any], ...]

    def value(self, metric: str, class_name: str = "all", distance_bin: str = "all", group: str = ALL_GROUPS) -> float:
        """One loopgap value (e.g. ``value("AP", "car")``); raises ``KeyError`` if absent."""
        for r in self.rows:
            if (r["metric"], r["class"], r["distance_bin"], r["group"]) == (metric, class_name, distance_bin, group):
                return float(r["value"])
        raise KeyError((metric, class_name, distance_bin, group))

    def table(self) -> pa.Table:
        """The rows as a table (columns group, class, distance_bin, metric, value)."""
        cols = ("group", "class", "distance_bin", "metric", "value")
        return pa.table({c: [r[c] for r in self.rows] for c in cols},
                        schema=pa.schema([(c, pa.float64() if c == "value" else pa.string()) for c in cols]))

    def write(self, out_dir: str | Path) -> Path:
        """Write ``metrics_summary.json`` into ``out_dir`` (created); returns its path.

        NaN and infinite values are written as Python's ``json`` writes them (``NaN``, ``Infinity``), as the
        devkit's own file holds NaN for the cone and barrier errors.
        """
        path = Path(out_dir) / "metrics_summary.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.summary, indent=2) + "\n", encoding="utf-8")
        return path


def _metrics_config(base: MetricsConfig, classes: tuple[str, ...], max_range_m: Any) -> MetricsConfig:
    overlap = {c: base.kitti_min_overlap.get(c, 0.7 if c in _VEHICLES else 0.5) for c in classes}
    aliases = {k: v for k, v in base.class_aliases.items() if v in classes} | {c: c for c in classes}
    try:
        return replace(base, classes=classes, class_aliases=aliases, kitti_min_overlap=overlap,
                       max_range_m=max_range_m)
    except ValueError as exc:
        raise EvalInputError("eval", str(exc)) from None


def _frame_codes(gt: RawBoxes, det: RawBoxes) -> tuple[NDArrayInt, NDArrayInt, pa.Array]:
    """Frame codes of both inputs in the devkit's sample order (the detections' samples first, then those only
    the ground truth has) and the frame keys by code."""
    parts = [a for a in (det.frames, gt.frames, det.frame_key, gt.frame_key) if a is not None]
    if len({a.type for a in parts}) > 1:  # an integer frame_idx in one table, a string in the other
        parts = [a.cast(pa.string()) for a in parts]
    enc = pa.concat_arrays(parts).dictionary_encode()
    codes = enc.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    n_gt, n_det = len(gt), len(det)
    end = len(codes)
    return codes[end - n_gt:], codes[end - n_gt - n_det:end - n_gt], enc.dictionary


def _class_codes(enc: pa.DictionaryArray, code_of: dict[str, int]) -> NDArrayInt:
    # Lower-cased per distinct name, not per box (the same utf8_lower, so the same codes).
    names = pc.utf8_lower(enc.dictionary).to_pylist()
    lookup = np.array([code_of.get(c, -1) for c in names] + [-1], dtype=np.int64)
    return lookup.take(enc.indices.to_numpy(zero_copy_only=False))


def _encode(raw: RawBoxes, enc: pa.DictionaryArray, frames: NDArrayInt,
            code_of: dict[str, int]) -> tuple[BoxSet, NDArrayAny]:
    cls = _class_codes(enc, code_of)
    keep = (cls >= 0) & (raw.num_pts != 0)  # the devkit drops boxes without LiDAR points (num_pts == 0)
    idx = np.flatnonzero(keep)
    f = frames.take(idx)
    if len(f) > 1 and (f[1:] < f[:-1]).any():
        perm = np.argsort(f, kind="stable")
        idx, f = idx.take(perm), f.take(perm)
    # Every box kept, already in frame order (a table written frame by frame): no gathers (create copies).
    every = len(idx) == len(cls)
    try:
        boxes = BoxSet.create(f, cls if every else cls.take(idx),
                              raw.boxes if every else raw.boxes.take(idx, axis=0),
                              raw.velocity_mps if every else raw.velocity_mps.take(idx, axis=0),
                              raw.score if every else raw.score.take(idx))
    except ValueError as exc:
        raise EvalInputError(raw.source, str(exc)) from None
    return boxes, raw.attribute if every else raw.attribute[idx]


def _names(enc: pa.DictionaryArray) -> list[str]:
    return [str(c) for c in enc.dictionary.to_pylist()]


def _check_classes(gt: RawBoxes, det: RawBoxes, encoded: tuple[pa.DictionaryArray, pa.DictionaryArray],
                   classes: tuple[str, ...], chosen: bool, fmt: str) -> None:
    wanted = {c.lower() for c in classes}
    if not chosen:
        for raw, enc in zip((gt, det), encoded, strict=True):
            unknown = sorted(c for c in _names(enc) if c.lower() not in wanted)
            if unknown:
                known = "nuScenes detection classes" if fmt == "nuscenes-json" else "classes"
                raise EvalInputError(raw.source, f"unknown class {unknown[0]!r} (evaluated {known}: "
                                                 f"{', '.join(classes)}; choose others with --classes)")
        return
    seen = {c.lower() for enc in encoded for c in _names(enc)}
    absent = [c for c in classes if c.lower() not in seen]
    if absent and not (fmt == "nuscenes-json" and absent[0] in NUSCENES_CLASSES):
        raise EvalInputError(f"{gt.source}, {det.source}", f"unknown class {absent[0]!r}: no box of it in "
                             f"either file (classes there: {', '.join(sorted(seen)) or 'none'})")


def _groups(gt: RawBoxes, det: RawBoxes, gt_frames: NDArrayInt, det_frames: NDArrayInt, keys: pa.Array,
            group_by: str) -> tuple[NDArrayInt, tuple[str, ...]]:
    """Group code of every frame (-1: a frame without boxes) and the group labels, in order of appearance."""
    label = np.full(len(keys), None, dtype=object)
    for raw, frames in ((det, det_frames), (gt, gt_frames)):
        assert raw.group is not None
        row_label = np.asarray(raw.group.to_pylist(), dtype=object)
        if (row_label == None).any():  # noqa: E711 - elementwise
            k = keys[int(frames[np.flatnonzero(row_label == None)[0]])].as_py()  # noqa: E711
            raise EvalInputError(raw.source, f"frame {k!r}: no box of it has '{group_by}'")
        unset = label[frames] == None  # noqa: E711
        label[frames[unset]] = row_label[unset]
        clash = np.flatnonzero(label[frames] != row_label)
        if len(clash):
            i = int(clash[0])
            raise EvalInputError(raw.source, f"frame {keys[int(frames[i])].as_py()!r}: '{group_by}' is "
                                             f"{row_label[i]!r} here, {label[frames[i]]!r} elsewhere")
    used = label[label != None]  # noqa: E711
    labels = tuple(dict.fromkeys(used.tolist()))
    code = {g: i for i, g in enumerate(labels)}
    return np.array([code.get(v, -1) for v in label.tolist()], dtype=np.int64), labels


def evaluate(
    ground_truth: Source,
    detections: Source,
    *,
    classes: Sequence[str] | None = None,
    max_range_m: float | str | Mapping[str, float] | None = None,
    dist_ths: Sequence[float] = DEVKIT_DIST_THS,
    dist_th_tp: float = DEVKIT_DIST_TH_TP,
    group_by: str | None = None,
    ego_frame: bool = False,
    kitti: bool = True,
    config: MetricsConfig | None = None,
) -> EvalResult:
    """Evaluate detections against ground truth without the closed loop: nuscenes-devkit's ``DetectionEval``
    quantities and every loopgap metric, per frame group, class and distance bin (docs/eval.md).

    Args:
        ground_truth: A nuScenes results-layout JSON file (or its loaded dict), or a Parquet/Arrow table file or
            ``pyarrow.Table`` with one row per box (columns in docs/eval.md).
        detections: The same, with scores.
        classes: Classes to evaluate; default the 10 nuScenes detection classes for JSON input, else
            ``config.classes``. With a choice, boxes of other classes are left out; without, they are an error.
        max_range_m: Evaluation range: a number, a class -> metres table, or a preset (``"devkit"``, ``"kitti"``,
            ``"study"``); default ``"devkit"`` for JSON input, else ``config.max_range_m``.
        dist_ths: Centre-distance thresholds of the mean AP (the devkit's 0.5, 1, 2, 4 m).
        dist_th_tp: Threshold of the TP errors, one of ``dist_ths`` (the devkit's 2 m).
        group_by: Column (tables) or box key (JSON) naming each frame's group (scene, episode, route, ...).
        ego_frame: JSON only: translations are relative to the ego, so ``ego_translation`` is not needed.
        kitti: Also compute loopgap's rows (KITTI AP/AOS, ID variants, NDS variants) at
            ``config.nusc_dist_th_m``; off, only the devkit's quantities.
        config: Base metrics configuration (bins, KITTI overlaps, recall/precision limits); default the
            study's.

    Returns:
        The summary (``metrics_summary.json`` content) and loopgap's rows.

    Raises:
        EvalInputError: A file that cannot be read, a missing column or key, an unknown class, a bad option.
    """
    base = config or MetricsConfig()
    ths = tuple(float(t) for t in dist_ths)
    if not ths or any(not (t > 0 and math.isfinite(t)) for t in ths) or float(dist_th_tp) not in ths:
        raise EvalInputError("eval", f"dist_ths must be positive numbers including dist_th_tp ({dist_th_tp}), "
                                     f"got {ths}")
    fmt_gt, gt_raw, ego_gt = read_boxes(ground_truth, is_gt=True, group_by=group_by, ego_frame=ego_frame)
    fmt_det, det_raw, ego_det = read_boxes(detections, is_gt=False, group_by=group_by, ego_frame=ego_frame)
    if fmt_gt != fmt_det:
        raise EvalInputError(det_raw.source, f"is {fmt_det}, the ground truth {gt_raw.source} is {fmt_gt}; give both "
                                             "in one layout")
    if fmt_gt == "nuscenes-json" and not ego_frame:
        ego = {**ego_det, **ego_gt}
        gt_raw = centre_on_ego(gt_raw, ego, what="ground truth")
        det_raw = centre_on_ego(det_raw, ego, what="detections")
    chosen = classes is not None
    cls = tuple(classes) if classes is not None else (NUSCENES_CLASSES if fmt_gt == "nuscenes-json" else base.classes)
    if not cls or len(set(cls)) != len(cls):
        raise EvalInputError("eval", f"classes must be distinct names, got {list(cls)}")
    # Class names encoded once per input: the check and the codes read the same dictionary.
    encoded = (gt_raw.class_name.dictionary_encode(), det_raw.class_name.dictionary_encode())
    _check_classes(gt_raw, det_raw, encoded, cls, chosen, fmt_gt)
    rng = max_range_m if max_range_m is not None else ("devkit" if fmt_gt == "nuscenes-json" else base.max_range_m)
    cfg = _metrics_config(base, cls, dict(rng) if isinstance(rng, Mapping) else rng)
    gt_frames, det_frames, frames = _frame_codes(gt_raw, det_raw)
    code_of = {c.lower(): i for i, c in enumerate(cls)}
    gt, gt_attr = _encode(gt_raw, encoded[0], gt_frames, code_of)
    det, det_attr = _encode(det_raw, encoded[1], det_frames, code_of)
    frame_group, groups = (_groups(gt_raw, det_raw, gt_frames, det_frames, frames, group_by) if group_by is not None
                           else (np.zeros(len(frames), dtype=np.int64), ()))
    prep = Prepared(gt=gt, det=det, gt_attribute=gt_attr, det_attribute=det_attr, frame_group=frame_group,
                    groups=groups, classes=cls)
    t0 = time.perf_counter()
    blocks = devkit_metrics(prep, cfg, dist_ths=ths, dist_th_tp=float(dist_th_tp))
    rows = loopgap_rows(prep, cfg) if kitti else []
    eval_time = time.perf_counter() - t0
    w = cfg.nds_mean_ap_weight
    fields = {key: devkit_fields(b["label_aps"], b["label_tp_errors"], mean_ap_weight=w) for key, b in blocks.items()}
    ranges = dict(zip(cls, cfg.class_ranges_m, strict=True))
    summary: dict[str, Any] = {
        **fields[(ALL_GROUPS, "all")],
        "eval_time": eval_time,
        "cfg": {"class_range": ranges, "dist_fcn": "center_distance", "dist_ths": list(ths),
                "dist_th_tp": float(dist_th_tp), "min_recall": cfg.nusc_min_recall,
                "min_precision": cfg.nusc_min_precision, "max_boxes_per_sample": None, "mean_ap_weight": w},
        "loopgap": {
            "input": {"format": fmt_gt, "ground_truth": gt_raw.source, "detections": det_raw.source,
                      "frames": len(frames), "ground_truth_boxes": len(gt), "detection_boxes": len(det),
                      "ground_truth_boxes_read": len(gt_raw), "detection_boxes_read": len(det_raw),
                      "ego_frame": ego_frame, "group_by": group_by},
            "classes": list(cls),
            "distance_bins": list(dict.fromkeys(lab for _, lab in blocks)),
            "groups": [ALL_GROUPS, *groups],
            "nusc_dist_th_m": cfg.nusc_dist_th_m,
            "devkit": {grp: {lab: f for (g2, lab), f in fields.items() if g2 == grp} for grp in (ALL_GROUPS, *groups)},
            "metrics": rows,
        },
    }
    return EvalResult(summary=summary, rows=tuple(rows))
