"""Summarise step: every detection metric, per class and distance slice, from (concatenated) matches.

For each slice (``"all"`` = whole range, then each distance bin) and each class, and for the class mean
(class ``"all"``):

KITTI family (``kitti.py``): ``AP`` (3D IoU, R40), ``AOS``, ``AP-R11``, ``AOS-R11`` (the same curves sampled
at KITTI's 11 recall points), ``AP-BEV``, ``AOS-BEV``, ``AP-BEV-R11``, ``AOS-BEV-R11`` (the same from the BEV
IoU matches), ``ID-AP``. Class mean: the plain mean of the per-class values (KITTI reports per
class; a class without ground truth scores 0, as in ``eval_class``).

nuScenes family (``nuscenes.py``, centre distance ``nusc_dist_th_m``): ``nuScenes-AP``, ``ATE`` (m),
``ASE``, ``AOE`` (rad), ``AVE`` (m/s), ``NDS`` and its ablations ``NDS-noATE`` ... ``NDS-noTP``; the
inverse-distance versions ``ID-nuScenes-AP``, ``ID-ATE``, ..., ``ID-NDS``. Class mean as the devkit's
``DetectionMetrics``: mean AP over classes, ``nanmean`` of each TP error over classes, NDS from those means.
A class without ground truth counts with AP 0 and errors 1 (devkit ``no_predictions``), unless
``absent_class = "skip"``.

NDS (study weighting, the default): ``NDS = AP / 2 + mean_{enabled TP terms} max(0, 1 - err) / 2``; with no
TP term enabled it is AP. Devkit weighting: ``(w * AP + sum max(0, 1 - err)) / (w + n)`` (w = 5,
nuscenes-devkit ``data_classes.py: nd_score``). ``NDS``, ``ID-NDS`` and the ablations use the weighting of
``nds_weighting``; the other weighting of the same AP and errors is emitted beside them as ``NDS-<other>`` and
``ID-NDS-<other>`` (``NDS-devkit``, ``ID-NDS-devkit`` by default), so one pass stores both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics.kitti import kitti_ap
from loopgap.pipeline.metrics.matching import Matches
from loopgap.pipeline.metrics.names import NDS_WEIGHTINGS, get_metric, registered
from loopgap.pipeline.metrics.nuscenes import TP_ERRORS, devkit_order, nusc_ap_and_errors

__all__ = ["DETECTION_METRICS", "DetectionSummary", "MetricRow", "nds_score", "summarize"]

#: Every detection metric :func:`summarize` can emit, in row order (the registry's detection and
#: inverse-distance families, :mod:`loopgap.pipeline.metrics.names`). A configuration emits all but the
#: ``NDS-<w>`` and ``ID-NDS-<w>`` of its own ``nds_weighting`` w (those are ``NDS`` and ``ID-NDS``) and the
#: ablations of TP terms it does not use.
DETECTION_METRICS: tuple[str, ...] = tuple(
    s.name for s in registered() if s.family in ("detection", "inverse-distance")
)


#: The KITTI metrics whose class mean is the plain mean.
_KITTI_MEANS = ("AP", "AOS", "AP-R11", "AOS-R11", "AP-BEV", "AOS-BEV", "AP-BEV-R11", "AOS-BEV-R11")


@dataclass(frozen=True, kw_only=True)
class MetricRow:
    """One value of the long-format metrics table.

    Attributes:
        metric: A registered metric name (:mod:`loopgap.pipeline.metrics.names`).
        class_name: Class name, or ``"all"`` for the class mean.
        distance_bin: ``"all"`` (whole range) or a bin label such as ``"0-20m"``.
        value: The value (NaN where undefined, e.g. a skipped absent class).

    Raises:
        UnknownMetricError: The metric is not registered.
    """

    metric: str
    class_name: str
    distance_bin: str
    value: float

    def __post_init__(self) -> None:
        get_metric(self.metric)


@dataclass(frozen=True)
class DetectionSummary:
    """All detection metrics of one grouping of matches.

    Attributes:
        rows: Long-format values, one per (metric, class, distance bin).
    """

    rows: tuple[MetricRow, ...]

    def as_dict(self) -> dict[tuple[str, str, str], float]:
        """``{(metric, class, distance_bin): value}``."""
        return {(r.metric, r.class_name, r.distance_bin): r.value for r in self.rows}

    def value(self, metric: str, class_name: str = "all", distance_bin: str = "all") -> float:
        """One value; raises ``KeyError`` if absent."""
        return self.as_dict()[(metric, class_name, distance_bin)]


def nds_score(ap: float, errors: dict[str, float], terms: tuple[str, ...], cfg: MetricsConfig,
              *, weighting: str | None = None) -> float:
    """NDS from an AP and TP errors.

    Args:
        ap: nuScenes AP.
        errors: TP errors by name.
        terms: The TP terms that count.
        cfg: ``nds_weighting`` ("study" or "devkit") and ``nds_mean_ap_weight``.
        weighting: "study" or "devkit" instead of ``cfg.nds_weighting``.

    Returns:
        The NDS; NaN if the AP or an included error is NaN.
    """
    tp_scores = [max(0.0, 1.0 - errors[t]) if np.isfinite(errors[t]) else np.nan for t in terms]
    if (weighting or cfg.nds_weighting) == "devkit":
        w = cfg.nds_mean_ap_weight
        return float((w * ap + sum(tp_scores)) / (w + len(tp_scores)))
    if not tp_scores:
        return float(ap)
    return float(0.5 * ap + 0.5 * np.mean(tp_scores))


def _nds_family(prefix: str, ap: float, errors: dict[str, float], cfg: MetricsConfig) -> dict[str, float]:
    """NDS (or ID-NDS) under the configured weighting and under the other one, and, for the unweighted one,
    the ablations (configured weighting)."""
    terms = tuple(cfg.nds_tp_metrics)
    out = {f"{prefix}NDS": nds_score(ap, errors, terms, cfg)}
    for other in NDS_WEIGHTINGS:
        if other != cfg.nds_weighting:
            out[f"{prefix}NDS-{other}"] = nds_score(ap, errors, terms, cfg, weighting=other)
    if not prefix:
        for t in TP_ERRORS:
            if t in terms:
                out[f"NDS-no{t}"] = nds_score(ap, errors, tuple(x for x in terms if x != t), cfg)
        out["NDS-noTP"] = nds_score(ap, errors, (), cfg)
    return out


#: The :class:`~loopgap.pipeline.metrics.matching.DetMatches` columns the summary reads.
_DET_COLUMNS = (
    "score", "weight", "nusc_tp", "nusc_gt_weight", "trans_err_m", "scale_err", "orient_err_rad", "vel_err_mps",
    "kitti_pass1_tp", "kitti_pass1_gt_weight", "kitti_d_tp", "kitti_d_fp", "kitti_d_sim", "kitti_d_tp_w",
    "kitti_d_fp_w", "kitti_bev_pass1_tp", "kitti_bev_d_tp", "kitti_bev_d_fp", "kitti_bev_d_sim",
)  # fmt: skip


def _grouped(slice_id: NDArrayInt, class_id: NDArrayInt, n_slices: int, n_classes: int
             ) -> tuple[NDArrayInt | None, NDArrayInt]:
    """The rows of every (slice, class) group, contiguous and in their own order.

    Returns:
        ``order`` (``None`` when the rows are grouped already) and ``(S * C + 1,)`` bounds: group
        ``s * C + c`` is ``rows[order][bounds[k]:bounds[k + 1]]``, the rows of ``slice_id == s & class_id == c``
        in their order in ``rows`` (a stable sort), so each group's arrays equal the masked ones.
    """
    known = (slice_id >= 0) & (slice_id < n_slices) & (class_id >= 0) & (class_id < n_classes)
    key = np.where(known, slice_id * n_classes + class_id, -1)
    if n_slices * n_classes < 2**15:
        key = key.astype(np.int16)  # a stable sort of 16-bit keys is a radix sort (2x faster than int64's)
    order = None if bool((key[1:] >= key[:-1]).all()) else np.argsort(key, kind="stable")
    keys = key if order is None else key[order]
    return order, np.searchsorted(keys, np.arange(n_slices * n_classes + 1), side="left")


def _class_values(d: dict[str, NDArrayAny], gt_weight: NDArrayFloat, cfg: MetricsConfig) -> dict[str, float]:
    """Every metric of one (slice, class) group, plus whether it has ground truth under key ``_has_gt``.

    Args:
        d: The group's detection rows, ``_DET_COLUMNS``.
        gt_weight: ``(M,)`` inverse-distance weights of the group's ground truths.
        cfg: Metrics configuration.
    """
    score = d["score"]
    n_gt = float(len(gt_weight))
    # One sort of the scores per group serves every curve (the devkit's order for the nuScenes curves and the
    # KITTI thresholds, an ascending one for KITTI's sums): the same permutations each call would compute.
    order, by_score = devkit_order(score), np.argsort(score)
    n_pts = cfg.kitti_num_sample_pts
    kit = kitti_ap(
        score, d["kitti_d_tp"], d["kitti_d_fp"], d["kitti_d_sim"], d["kitti_pass1_tp"], n_gt,
        num_sample_pts=n_pts, order=order, by_score=by_score,
    )  # fmt: skip
    bev = kitti_ap(
        score, d["kitti_bev_d_tp"], d["kitti_bev_d_fp"], d["kitti_bev_d_sim"], d["kitti_bev_pass1_tp"], n_gt,
        num_sample_pts=n_pts, order=order, by_score=by_score,
    )  # fmt: skip
    kit_w = kitti_ap(
        score, d["kitti_d_tp_w"], d["kitti_d_fp_w"], np.zeros(len(score)), d["kitti_pass1_tp"], n_gt,
        gt_weight=gt_weight, pass1_weight=d["kitti_pass1_gt_weight"], num_sample_pts=n_pts, order=order,
        by_score=by_score,
    )  # fmt: skip
    errors = np.stack([d["trans_err_m"], d["scale_err"], d["orient_err_rad"], d["vel_err_mps"]])
    tp = d["nusc_tp"]
    mr, mp = cfg.nusc_min_recall, cfg.nusc_min_precision
    nus = nusc_ap_and_errors(score, tp, errors, n_gt, min_recall=mr, min_precision=mp, order=order)
    nus_w = nusc_ap_and_errors(
        score, tp, errors, n_gt, gt_weight=gt_weight, tp_weight=d["nusc_gt_weight"], fp_weight=d["weight"],
        min_recall=mr, min_precision=mp, order=order,
    )  # fmt: skip
    out = {"AP": kit.ap, "AOS": kit.aos, "AP-R11": kit.ap_r11, "AOS-R11": kit.aos_r11,
           "AP-BEV": bev.ap, "AOS-BEV": bev.aos, "AP-BEV-R11": bev.ap_r11, "AOS-BEV-R11": bev.aos_r11,
           "ID-AP": kit_w.ap, "nuScenes-AP": nus.ap, "ID-nuScenes-AP": nus_w.ap}
    for t in TP_ERRORS:
        out[t] = nus.errors[t]
        out[f"ID-{t}"] = nus_w.errors[t]
    out.update(_nds_family("", nus.ap, nus.errors, cfg))
    out.update(_nds_family("ID-", nus_w.ap, nus_w.errors, cfg))
    out["_has_gt"] = float(n_gt > 0)
    return out


def _class_mean(per_class: list[dict[str, float]], cfg: MetricsConfig) -> dict[str, float]:
    """Class means following each family's convention (see module docstring)."""
    if cfg.absent_class == "skip":
        per_class = [v for v in per_class if v["_has_gt"] > 0]
    if not per_class:
        return {}

    def mean(key: str) -> float:
        return float(np.mean([v[key] for v in per_class]))

    def nanmean(key: str) -> float:
        vals = np.array([v[key] for v in per_class])
        return float(np.mean(vals[~np.isnan(vals)])) if (~np.isnan(vals)).any() else float("nan")

    out = {k: mean(k) for k in (*_KITTI_MEANS, "ID-AP", "nuScenes-AP", "ID-nuScenes-AP")}
    errors = {t: nanmean(t) for t in TP_ERRORS}
    errors_w = {t: nanmean(f"ID-{t}") for t in TP_ERRORS}
    out.update(errors)
    out.update({f"ID-{t}": v for t, v in errors_w.items()})
    out.update(_nds_family("", out["nuScenes-AP"], errors, cfg))
    out.update(_nds_family("ID-", out["ID-nuScenes-AP"], errors_w, cfg))
    return out


def summarize(matches: Matches, *, cfg: MetricsConfig) -> DetectionSummary:
    """Every detection metric of the given matches, per slice and class and as the class mean.

    Pass the matches of one episode for per-episode metrics, or :func:`concat_matches` of several for
    pooled ones: the result of summarising a concatenation does not depend on how it was split.

    Args:
        matches: Output of :func:`match_episode`, possibly concatenated.
        cfg: Metrics configuration (thresholds of the summary, NDS weighting, absent-class rule).

    Returns:
        The long-format values.
    """
    d, g = matches.det, matches.gt
    n_cls = len(matches.classes)
    # Each column is gathered once into (slice, class) groups; a group is then a view, not a masked copy.
    det_order, det_bounds = _grouped(d.slice_id, d.class_id, len(matches.slices), n_cls)
    gt_order, gt_bounds = _grouped(g.slice_id, g.class_id, len(matches.slices), n_cls)
    det_cols = {c: getattr(d, c) if det_order is None else getattr(d, c).take(det_order) for c in _DET_COLUMNS}
    gt_weight = g.weight if gt_order is None else g.weight.take(gt_order)
    rows: list[MetricRow] = []
    for sid, label in enumerate(matches.slices):
        per_class = []
        for cid, cname in enumerate(matches.classes):
            k = sid * n_cls + cid
            lo, hi = det_bounds[k], det_bounds[k + 1]
            values = _class_values({c: v[lo:hi] for c, v in det_cols.items()},
                                   gt_weight[gt_bounds[k] : gt_bounds[k + 1]], cfg)
            per_class.append(values)
            absent = cfg.absent_class == "skip" and values["_has_gt"] == 0
            for name in DETECTION_METRICS:
                if name in values:
                    rows.append(MetricRow(metric=name, class_name=cname, distance_bin=label,
                                          value=float("nan") if absent else values[name]))
        means = _class_mean(per_class, cfg)
        for name in DETECTION_METRICS:
            if name in per_class[0]:
                rows.append(MetricRow(metric=name, class_name="all", distance_bin=label,
                                      value=means.get(name, float("nan"))))
    return DetectionSummary(rows=tuple(rows))
