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

from dataclasses import dataclass
from typing import Any

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, Matches, match_episode, summarize
from loopgap.pipeline.metrics._greedy import frame_class_keys
from loopgap.pipeline.metrics._nusc_matching import (
    _nusc_candidates_dense,
    _nusc_pair_errors,
    _nusc_resolve_subsets,
)
from loopgap.pipeline.metrics.matching import GT_INDEX_COLUMNS, DetMatches, GtMatches, slice_labels, slice_masks
from loopgap.pipeline.metrics.nuscenes import ap_of_curve, devkit_order, tp_errors_of_curve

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


def _tp_errors(g: BoxSet, d: BoxSet, gi: NDArrayInt, di: NDArrayInt, prep: Prepared, gt_rows: NDArrayInt,
               det_rows: NDArrayInt, has_attr: bool) -> NDArrayFloat:
    """``(4, P)`` ATE, ASE, AOE, AVE of the matched pairs ``(gi, di)`` of ``g`` and ``d`` (plus ``1 - attr_acc``
    as a fifth row with attributes), with the devkit's barrier rule: ``yaw_diff(..., period=pi)``.

    ``gt_rows``/``det_rows`` map ``g``/``d`` to the rows of ``prep``'s attributes.
    """
    e = _nusc_pair_errors(g, d, gi, di)
    if "barrier" in prep.classes:
        m = np.flatnonzero(d.class_id.take(di) == prep.classes.index("barrier"))
        diff = (g.boxes[gi[m], 6] - d.boxes[di[m], 6] + np.pi / 2) % np.pi - np.pi / 2
        e[2, m] = np.abs(diff)
    if not has_attr:
        return e
    # NaN where the ground truth has no attribute.
    ga = prep.gt_attribute[gt_rows[gi]]
    acc = np.where(ga == "", np.nan, (ga == prep.det_attribute[det_rows[di]]).astype(np.float64))
    return np.vstack([e, 1.0 - acc])


def _layers(g_masks: list[NDArrayBool], d_masks: list[NDArrayBool]) -> list[list[int]]:
    """The slices in layers of disjoint ones (normally the whole range, then every distance bin): one matching
    serves a layer, since no pair of boxes of two of its slices can match."""
    layers: list[list[int]] = []
    for s in range(len(g_masks)):
        for layer in layers:
            if not any((g_masks[s] & g_masks[o]).any() or (d_masks[s] & d_masks[o]).any() for o in layer):
                layer.append(s)
                break
        else:
            layers.append([s])
    return layers


def _segments(key: NDArrayInt, order: NDArrayInt, n_keys: int) -> list[NDArrayInt]:
    """Per key ``0..n_keys-1``, the positions in ``order`` of the rows holding it, ascending (key -1: none)."""
    k = key.take(order)
    # Few keys: as int16 the stable sort is a radix sort.
    perm = np.argsort(k.astype(np.int16) if n_keys < 2**15 else k, kind="stable")
    bounds = np.searchsorted(k.take(perm), np.arange(-1, n_keys + 1) - 0.5)
    return [perm[bounds[i + 1]:bounds[i + 2]] for i in range(n_keys)]


def devkit_metrics(
    prep: Prepared, cfg: MetricsConfig, *, dist_ths: tuple[float, ...], dist_th_tp: float
) -> dict[tuple[str, str], dict[str, dict[str, dict[Any, float]]]]:
    """``label_aps`` and ``label_tp_errors`` of every (group, distance bin).

    One candidate search at the largest threshold serves every slice and threshold; each (slice, threshold) is
    matched afresh (``_nusc_resolve_subsets``, one call); the detections are sorted once in the devkit's order
    (descending score, ties: the later first), and each (slice, class, group) takes its rows in that order, so
    the curves of all thresholds come from one gather.

    Args:
        prep: The boxes.
        cfg: Classes, ranges and bins (``slice_masks``), ``nusc_min_recall`` and ``nusc_min_precision``.
        dist_ths: The AP thresholds (m).
        dist_th_tp: The threshold of the TP errors; one of ``dist_ths``.

    Returns:
        ``{(group, bin): {"label_aps": {class: {th: ap}}, "label_tp_errors": {class: {metric: err}}}}`` with
        group ``"all"`` for every frame and bin ``"all"`` for the whole range.
    """
    labels = slice_labels(cfg)
    n_cls = len(prep.classes)
    groups = (ALL_GROUPS, *prep.groups)
    has_attr = bool((prep.gt_attribute != "").any())
    mr, mp = cfg.nusc_min_recall, cfg.nusc_min_precision
    out: dict[tuple[str, str], dict[str, dict[str, dict[Any, float]]]] = {
        (grp, lab): {"label_aps": {c: {} for c in prep.classes}, "label_tp_errors": {c: {} for c in prep.classes}}
        for grp in groups for lab in labels
    }
    g_masks = slice_masks(prep.gt.dist_m, prep.gt.class_id, cfg)
    d_masks = slice_masks(prep.det.dist_m, prep.det.class_id, cfg)
    layers = _layers(g_masks, d_masks)
    gi = np.flatnonzero(np.logical_or.reduce(g_masks))
    di = np.flatnonzero(np.logical_or.reduce(d_masks))
    # Every box in range (the usual case): no gathers.
    g = prep.gt if len(gi) == len(prep.gt) else prep.gt.take(gi)
    d = prep.det if len(di) == len(prep.det) else prep.det.take(di)
    # Per layer, the slice of each box (-1: in none of the layer's slices).
    g_slice = np.full((len(layers), len(g)), -1, dtype=np.int16 if len(g_masks) < 2**15 else np.int64)
    d_slice = np.full((len(layers), len(d)), -1, dtype=g_slice.dtype)
    for k, layer in enumerate(layers):
        for s in layer:
            g_slice[k, g_masks[s] if g is prep.gt else g_masks[s].take(gi)] = s
            d_slice[k, d_masks[s] if d is prep.det else d_masks[s].take(di)] = s
    keys_g, keys_d = frame_class_keys(g.frame_idx, g.class_id, d.frame_idx, d.class_id, n_cls)
    cgi, cdi, cdist = _nusc_candidates_dense(g, d, keys_g, keys_d, max(dist_ths))
    ths = tuple(dict.fromkeys(dist_ths))
    order = devkit_order(d.score)
    same = [(g_slice[k].take(cgi) == d_slice[k].take(cdi)) & (d_slice[k].take(cdi) >= 0) for k in range(len(layers))]
    # Subset (threshold, layer); each layer's like the first layer's at its threshold.
    matched = _nusc_resolve_subsets(len(g), d.score, cgi, cdi, cdist, [(cdist < th) & sm for th in ths for sm in same],
                                    [None if k == 0 else t * len(layers) for t in range(len(ths))
                                     for k in range(len(layers))], order)
    matched = matched.reshape(len(ths), len(layers), len(d))
    tp = matched >= 0
    t_tp = ths.index(dist_th_tp)
    n_grp = len(groups)
    score_o = d.score.take(order)
    # Group 0 is every frame; group k + 1 the frames of prep.groups[k].
    d_grp = prep.frame_group.take(d.frame_idx) + 1 if prep.groups else np.zeros(len(d), dtype=np.int64)
    g_grp = prep.frame_group.take(g.frame_idx) + 1 if prep.groups else np.zeros(len(g), dtype=np.int64)
    n_err = 5 if has_attr else 4
    errors = np.full((n_err, len(d)), np.nan)
    prev = np.full(len(d), -1, dtype=np.int64)
    for k, layer in enumerate(layers):
        # A layer's matches at the TP threshold are mostly the previous layer's: only the others are computed.
        m_tp = matched[t_tp, k]
        changed = np.flatnonzero(m_tp != prev)
        if k:  # the first layer starts from NaN everywhere
            errors[:, changed] = np.nan
        new = changed[m_tp.take(changed) >= 0]
        # Row by row: a 1-D scatter is faster than one into columns of the (K, D) array.
        for row, value in zip(errors, _tp_errors(g, d, m_tp.take(new), new, prep, gi, di, has_attr), strict=True):
            row[new] = value
        prev = m_tp
        # Bit t of each detection: matched at ths[t].
        bits: NDArrayInt = np.zeros(len(d), dtype=np.uint8 if len(ths) <= 8 else np.int64)
        for t in range(len(ths)):
            bits = bits | (tp[t, k].astype(bits.dtype) << t)
        # Segment key of each box: (slice, class, group), -1 outside the layer; the whole-frame group 0 apart
        # from the others so that every box is in one segment of each.
        in_d, in_g = d_slice[k] >= 0, g_slice[k] >= 0
        base_d = (d_slice[k] * n_cls + d.class_id) * n_grp
        base_g = (g_slice[k] * n_cls + g.class_id) * n_grp
        n_slices = int(max(layer)) + 1
        n_keys = n_slices * n_cls * n_grp
        # Everything in the devkit's order once, so that each group's gathers run forwards.
        bits_o = bits.take(order)
        errors_o = np.stack([e.take(order) for e in errors])
        seg_all = _segments(np.where(in_d, base_d, -1), order, n_keys)
        npos_all = np.bincount(base_g[in_g], minlength=n_keys)
        if prep.groups:
            seg_grp = _segments(np.where(in_d, base_d + d_grp, -1), order, n_keys)
            npos_grp = np.bincount((base_g + g_grp)[in_g], minlength=n_keys)
        for s in layer:
            for c, cname in enumerate(prep.classes):
                for j, grp in enumerate(groups):
                    key = (s * n_cls + c) * n_grp + j
                    rows_d = seg_all[key] if j == 0 else seg_grp[key]
                    npos = float(npos_all[key] if j == 0 else npos_grp[key])
                    block = out[(grp, labels[s])]
                    aps, tp_err = _class_values(score_o, bits_o, len(ths), errors_o, rows_d, npos, t_tp, mr, mp)
                    for th in dist_ths:
                        block["label_aps"][cname][th] = aps[ths.index(th)]
                    if not has_attr:
                        tp_err["attr_err"] = 1.0  # every attribute NaN: the devkit's cummean gives ones
                    for name in _NAN_TP.get(cname, ()):
                        tp_err[name] = float("nan")
                    block["label_tp_errors"][cname] = {m: tp_err[m] for m in TP_METRICS}
    return out


def _class_values(score: NDArrayFloat, bits: NDArrayInt, n_th: int, errors: NDArrayFloat, rows: NDArrayInt,
                  npos: float, t_tp: int, min_recall: float,
                  min_precision: float) -> tuple[list[float], dict[str, float]]:
    """AP at every threshold and the TP errors at ``t_tp`` of one (slice, class, group), as
    :func:`~loopgap.pipeline.metrics.nuscenes.nusc_ap_and_errors` computes them.

    Args:
        score: ``(D,)`` detection scores, in the devkit's order (as ``bits`` and ``errors``).
        bits: ``(D,)`` bit ``t`` set where the detection is matched at threshold ``t``.
        n_th: Number of thresholds.
        errors: ``(4 or 5, D)`` ATE, ASE, AOE, AVE (and the attribute error) at ``t_tp``.
        rows: Positions of the group's detections in that order, ascending.
        npos: Its ground truths.
        t_tp: The threshold of the TP errors.
        min_recall: Recall below which nothing is averaged.
        min_precision: Precision subtracted before averaging.

    Returns:
        The AP per threshold and the TP errors by the devkit's names (``attr_err`` only with its row).
    """
    no_tp = dict.fromkeys(TP_METRICS, 1.0)
    if npos == 0:
        return [0.0] * n_th, no_tp
    b = bits.take(rows)
    # Counts are exact in float64, so tp + fp is the position (1-based) and the devkit's tp / (fp + tp) is
    # tp / position, bit for bit.
    position = np.arange(1, len(rows) + 1, dtype=np.float64)
    aps, curves = [], []
    for t in range(n_th):
        flags = (b >> t) & 1
        tps = np.cumsum(flags, dtype=np.float64)
        if len(tps) == 0 or tps[-1] == 0:
            aps.append(0.0)
            curves.append((flags, tps))
            continue
        rec = tps / float(npos)
        aps.append(ap_of_curve(rec, tps / position, min_recall=min_recall, min_precision=min_precision))
        curves.append((flags, rec))
    flags, rec = curves[t_tp]
    if len(rows) == 0 or not flags.any():
        return aps, no_tp
    hits = np.flatnonzero(flags)
    at = rows.take(hits)
    # Row by row: a 1-D take is several times faster than one along axis 1 of the (K, D) array.
    means = tp_errors_of_curve(rec, score.take(rows), hits, np.stack([e.take(at) for e in errors]), None,
                               min_recall=min_recall)
    return aps, dict(zip(TP_METRICS, means.tolist(), strict=False))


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
