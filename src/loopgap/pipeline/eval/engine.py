"""The arithmetic of ``loopgap eval``: the devkit's ``DetectionEval`` quantities and loopgap's own rows (pure).

Devkit family (nuscenes-devkit ``eval/detection/evaluate.py: DetectionEval.evaluate`` and
``data_classes.py: DetectionMetrics``): per class, the nuScenes AP at every distance threshold of ``dist_ths``
(``label_aps``) and the TP errors at ``dist_th_tp`` (``label_tp_errors``: ``trans_err``, ``scale_err``,
``orient_err``, ``vel_err``, ``attr_err``, with the devkit's special cases: barrier yaw has period pi, cones have
no orientation, velocity or attribute error and barriers no velocity or attribute error, NaN). Then
``mean_dist_aps`` (mean over thresholds), ``mean_ap`` (mean over classes of those), ``tp_errors`` (nanmean
over classes), ``tp_scores`` (``max(0, 1 - err)``) and ``nd_score`` (``(w * mAP + sum(tp_scores)) / (w + 5)``),
each computed as the devkit's properties compute it.

One matching per threshold, as the devkit's ``accumulate``, but with the candidates found once at the largest
threshold (a pair closer than a smaller threshold is among them) and the loopgap kernels' greedy assignment.
The whole range and every distance bin are each matched afresh (docs/metrics.md), and a frame group's values
are the rows of its frames: the matching of a frame does not depend on the other frames.

loopgap's own rows (both protocols, ID variants, NDS ablations, at ``MetricsConfig.nusc_dist_th_m``) are
:func:`loopgap.pipeline.metrics.summarize` of one :func:`~loopgap.pipeline.metrics.match_episode`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, Matches, match_episode, summarize
from loopgap.pipeline.metrics._greedy import frame_class_keys
from loopgap.pipeline.metrics._nusc_matching import _nusc_candidates, _nusc_errors, _nusc_resolve
from loopgap.pipeline.metrics.matching import GT_INDEX_COLUMNS, DetMatches, GtMatches, slice_labels, slice_masks
from loopgap.pipeline.metrics.nuscenes import nusc_ap_and_errors

__all__ = ["ALL_GROUPS", "NUSCENES_CLASSES", "TP_METRICS", "Prepared", "devkit_fields", "devkit_metrics",
           "loopgap_rows"]

#: The devkit's ``DETECTION_NAMES`` (``eval/detection/constants.py``), in its order.
NUSCENES_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle",
                    "bicycle", "traffic_cone", "barrier")
#: The devkit's ``TP_METRICS``, in its order.
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
#: The devkit's TP errors that are NaN by class (``DetectionEval.evaluate``).
_NAN_TP = {"traffic_cone": ("attr_err", "vel_err", "orient_err"), "barrier": ("attr_err", "vel_err")}
#: Label of the group of every frame.
ALL_GROUPS = "all"


@dataclass(frozen=True, kw_only=True)
class Prepared:
    """Kernel input: both box sets sorted by frame, classes encoded, plus what the kernels do not carry.

    Attributes:
        gt: Ground truth (class codes index ``classes``; frames in the devkit's sample order).
        det: Detections.
        gt_attribute: ``(M,)`` attribute names of the ground truth (``""`` = none).
        det_attribute: ``(N,)`` attribute names of the detections.
        frame_group: ``(F,)`` group code of each frame (index into ``groups``).
        groups: Group labels (empty: no grouping).
        classes: Class names, in code order.
    """

    gt: BoxSet
    det: BoxSet
    gt_attribute: NDArrayAny
    det_attribute: NDArrayAny
    frame_group: NDArrayInt
    groups: tuple[str, ...]
    classes: tuple[str, ...]


def _orient_period_pi(g: BoxSet, d: BoxSet, matched: NDArrayInt, sel: NDArrayBool) -> tuple[NDArrayInt, NDArrayFloat]:
    """The devkit's ``yaw_diff(..., period=pi)`` of the matched detections in ``sel`` (its barrier rule):
    their rows and errors."""
    m = np.flatnonzero(sel & (matched >= 0))
    diff = (g.boxes[matched[m], 6] - d.boxes[m, 6] + np.pi / 2) % np.pi - np.pi / 2
    return m, np.abs(diff)


def _attr_err(gt_attr: NDArrayAny, det_attr: NDArrayAny, matched: NDArrayInt) -> NDArrayFloat:
    """``1 - attr_acc`` of each matched detection (NaN where the ground truth has no attribute, and elsewhere)."""
    out = np.full(len(matched), np.nan)
    m = np.flatnonzero(matched >= 0)
    ga = gt_attr[matched[m]]
    acc = np.where(ga == "", np.nan, (ga == det_attr[m]).astype(np.float64))
    out[m] = 1.0 - acc
    return out


def devkit_metrics(
    prep: Prepared, cfg: MetricsConfig, *, dist_ths: tuple[float, ...], dist_th_tp: float
) -> dict[tuple[str, str], dict[str, dict[str, dict[Any, float]]]]:
    """``label_aps`` and ``label_tp_errors`` of every (group, distance bin).

    Args:
        prep: The boxes.
        cfg: Classes, ranges and bins (``slice_masks``), ``nusc_min_recall`` and ``nusc_min_precision``.
        dist_ths: The AP thresholds (m).
        dist_th_tp: The threshold of the TP errors; one of ``dist_ths``.

    Returns:
        ``{(group, bin): {"label_aps": {class: {th: ap}}, "label_tp_errors": {class: {metric: err}}}}`` with
        group ``"all"`` for every frame and bin ``"all"`` for the whole range.
    """
    gt, det = prep.gt, prep.det
    labels = slice_labels(cfg)
    n_cls = len(prep.classes)
    groups = (ALL_GROUPS, *prep.groups)
    has_attr = bool((prep.gt_attribute != "").any())
    mr, mp = cfg.nusc_min_recall, cfg.nusc_min_precision
    cfg_max = replace(cfg, nusc_dist_th_m=max(dist_ths))
    out: dict[tuple[str, str], dict[str, dict[str, dict[Any, float]]]] = {
        (grp, lab): {"label_aps": {c: {} for c in prep.classes}, "label_tp_errors": {c: {} for c in prep.classes}}
        for grp in groups for lab in labels
    }
    for sid, (in_g, in_d) in enumerate(zip(slice_masks(gt.dist_m, gt.class_id, cfg),
                                            slice_masks(det.dist_m, det.class_id, cfg), strict=True)):
        gi, di = np.flatnonzero(in_g), np.flatnonzero(in_d)
        g, d = gt.take(gi), det.take(di)
        keys_g, keys_d = frame_class_keys(g.frame_idx, g.class_id, d.frame_idx, d.class_id, n_cls)
        cgi, cdi, cdist = _nusc_candidates(g, d, keys_g, keys_d, cfg_max)
        # Per class (and group), the rows in canonical order: the devkit's tie order depends on it.
        d_sel = [[d.class_id == c] for c in range(n_cls)]
        g_sel = [[g.class_id == c] for c in range(n_cls)]
        if prep.groups:
            d_grp, g_grp = prep.frame_group[d.frame_idx], prep.frame_group[g.frame_idx]
            for c in range(n_cls):
                d_sel[c] += [d_sel[c][0] & (d_grp == k) for k in range(len(prep.groups))]
                g_sel[c] += [g_sel[c][0] & (g_grp == k) for k in range(len(prep.groups))]
        for th in dist_ths:
            near = cdist < th
            matched = _nusc_resolve(len(g), d.score, cgi[near], cdi[near], cdist[near])
            tp = matched >= 0
            if th == dist_th_tp:
                e = _nusc_errors(g, d, matched)
                errors = np.stack([e["trans_err_m"], e["scale_err"], e["orient_err_rad"], e["vel_err_mps"]])
                if "barrier" in prep.classes:
                    rows, value = _orient_period_pi(g, d, matched, d.class_id == prep.classes.index("barrier"))
                    errors[2, rows] = value
                attr = _attr_err(prep.gt_attribute[gi], prep.det_attribute[di], matched) if has_attr else None
            else:
                errors = np.zeros((4, len(d)))
            for c, cname in enumerate(prep.classes):
                for k, grp in enumerate(groups):
                    ds, gs = d_sel[c][k], g_sel[c][k]
                    npos = float(gs.sum())
                    r = nusc_ap_and_errors(d.score[ds], tp[ds], errors[:, ds], npos, min_recall=mr, min_precision=mp)
                    block = out[(grp, labels[sid])]
                    block["label_aps"][cname][th] = r.ap
                    if th != dist_th_tp:
                        continue
                    tp_err = dict(zip(TP_METRICS[:4], (r.errors[t] for t in ("ATE", "ASE", "AOE", "AVE")),
                                      strict=True))
                    if attr is None:
                        tp_err["attr_err"] = 1.0  # every attribute NaN: the devkit's cummean gives ones
                    else:
                        a = nusc_ap_and_errors(d.score[ds], tp[ds], np.broadcast_to(attr[ds], (4, int(ds.sum()))),
                                               npos, min_recall=mr, min_precision=mp)
                        tp_err["attr_err"] = a.errors["ATE"]
                    for name in _NAN_TP.get(cname, ()):
                        tp_err[name] = float("nan")
                    block["label_tp_errors"][cname] = {m: tp_err[m] for m in TP_METRICS}
    return out


def devkit_fields(label_aps: dict[str, dict[Any, float]], label_tp_errors: dict[str, dict[str, float]],
                  *, mean_ap_weight: float) -> dict[str, Any]:
    """The derived fields of ``DetectionMetrics.serialize``, computed as its properties do.

    Args:
        label_aps: Class -> threshold -> AP.
        label_tp_errors: Class -> TP metric -> error.
        mean_ap_weight: The devkit's ``mean_ap_weight`` (5).

    Returns:
        ``label_aps``, ``mean_dist_aps``, ``mean_ap``, ``label_tp_errors``, ``tp_errors``, ``tp_scores`` and
        ``nd_score``, in the devkit's key order.
    """
    mean_dist_aps = {c: float(np.mean(list(d.values()))) for c, d in label_aps.items()}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {}
    for m in TP_METRICS:
        vals = np.array([label_tp_errors[c][m] for c in label_tp_errors], dtype=np.float64)
        # np.nanmean of all-NaN warns and gives NaN; the value is the same without the warning.
        tp_errors[m] = float(np.mean(vals[~np.isnan(vals)])) if (~np.isnan(vals)).any() else float("nan")
    # max(0.0, nan) is 0.0 in Python, as in the devkit's tp_scores.
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TP_METRICS}
    total = float(mean_ap_weight * mean_ap + np.sum(list(tp_scores.values())))
    nd_score = total / float(mean_ap_weight + len(tp_scores))
    return {"label_aps": label_aps, "mean_dist_aps": mean_dist_aps, "mean_ap": mean_ap,
            "label_tp_errors": label_tp_errors, "tp_errors": tp_errors, "tp_scores": tp_scores, "nd_score": nd_score}


def _subset(m: Matches, det_keep: NDArrayBool, gt_keep: NDArrayBool) -> Matches:
    """The rows of some frames; matched ground-truth indices renumbered (a match never leaves its frame)."""
    new_index = np.cumsum(gt_keep) - 1
    det_cols = {k: v[det_keep] for k, v in m.det_columns().items()}
    for key in GT_INDEX_COLUMNS:
        col = det_cols[key]
        det_cols[key] = np.where(col >= 0, new_index[np.maximum(col, 0)], -1)
    gt_cols = {k: v[gt_keep] for k, v in m.gt_columns().items()}
    return Matches(det=DetMatches(**det_cols), gt=GtMatches(**gt_cols), slices=m.slices, classes=m.classes)


def loopgap_rows(prep: Prepared, cfg: MetricsConfig) -> list[dict[str, Any]]:
    """Every loopgap detection metric (both protocols), per group, class and distance bin.

    Returns:
        Rows ``{"group", "class", "distance_bin", "metric", "value"}``; group ``"all"`` is every frame.
    """
    matches = match_episode(prep.gt, prep.det, cfg=cfg)
    parts: list[tuple[str, Matches]] = [(ALL_GROUPS, matches)]
    if prep.groups:
        d_grp, g_grp = prep.frame_group[matches.det.frame_idx], prep.frame_group[matches.gt.frame_idx]
        parts += [(grp, _subset(matches, d_grp == k, g_grp == k)) for k, grp in enumerate(prep.groups)]
    rows = []
    for grp, m in parts:
        rows += [{"group": grp, "class": r.class_name, "distance_bin": r.distance_bin, "metric": r.metric,
                  "value": r.value} for r in summarize(m, cfg=cfg).rows]
    return rows
