"""Offline metrics of the study as pure, vectorised kernels (numpy/scipy only; no IO).

Definitions, formulas and references: docs/metrics.md. Every threshold is a field of
:class:`loopgap.config.MetricsConfig` (defaults = the study's values).

Input, per episode, plain arrays wrapped in a :class:`BoxSet` (ego frame of each box's frame)::

    gt  = BoxSet.create(frame_idx, class_id, boxes, velocity_mps)            # boxes (N, 7): x y z l w h yaw
    det = BoxSet.create(frame_idx, class_id, boxes, velocity_mps, score)     # velocity may be NaN

``class_id`` is the index into ``cfg.classes`` (default 0 = car, 1 = pedestrian; -1 = not evaluated);
:func:`encode_classes` maps names, CARLA's included (``vehicle`` -> car, ``walker`` -> pedestrian).

One call for one episode (what the ``episode_metrics`` stage needs)::

    result = evaluate_episode(gt, det, cfg=cfg, plan_m=plans, plan_gt_m=plans_gt, plan_valid=valid)
    result.rows            # tuple of MetricRow(metric, class_name, distance_bin, value)
    result.value("NDS")    # class mean over the whole range; value("AP", "car", "0-20m")

Metric names, registered in :mod:`~loopgap.pipeline.metrics.names` with direction, unit and family (a
correlation column is ``column_name(metric, class, bin)``, e.g. ``ATE[car]@0-20m``): ``AP``, ``AOS``,
``ID-AP`` (KITTI protocol, 3D IoU, R40), ``AP-R11``, ``AOS-R11``, and their BEV-IoU twins ``AP-BEV``,
``AOS-BEV``, ``AP-BEV-R11``, ``AOS-BEV-R11``; ``nuScenes-AP``, ``ATE``, ``ASE``, ``AOE``, ``AVE``, ``NDS``,
``NDS-noATE``, ``NDS-noASE``, ``NDS-noAOE``, ``NDS-noAVE``, ``NDS-noTP`` and ``ID-nuScenes-AP``, ``ID-ATE``
... ``ID-NDS`` (nuScenes protocol at ``nusc_dist_th_m``); ``ADE``, ``FDE`` (metres). ``class_name`` is a
class or ``"all"`` (class mean);
``distance_bin`` is ``"all"`` (d < the class's range, ``MetricsConfig.class_ranges_m``) or a bin, ``"0-20m"``,
``"20-40m"``, ``"40-50m"`` by default (the last bin ends at each class's range: ``matching.slice_ranges_m``).

Two levels (STYLE.md §2.3), for other groupings (pooled per model, per route, ...)::

    m = match_episode(gt, det, cfg=cfg)          # Matches: per-detection / per-ground-truth arrays
    pooled = concat_matches([m1, m2, m3])        # any grouping of episodes
    summary = summarize(pooled, cfg=cfg)         # DetectionSummary(rows=...)

Summarising a concatenation equals summarising everything at once. ``Matches.det`` holds, per detection and
slice, is_tp / matched ground truth / score / class / distance / weight / TP errors (nuScenes) and the KITTI
match plus its per-score-level count deltas; ``Matches.gt`` holds each ground truth's matched flags,
distance and weight. ``Matches.det_columns()`` / ``gt_columns()`` give plain column dicts for storage and
``Matches.from_columns(...)`` rebuilds them (with ``slices`` and ``classes``) for a later ``summarize``.

Planner metrics alone: :func:`displacement_errors` ``(F, K, 2) x2 -> (ADE, FDE)`` per frame as
:class:`MaskedResult`, and :func:`episode_mean` over the valid frames.
"""

from loopgap.pipeline.metrics.boxes import BoxSet, encode_classes
from loopgap.pipeline.metrics.evaluate import EpisodeMetrics, evaluate_episode, plan_rows
from loopgap.pipeline.metrics.matching import (
    DetMatches,
    GtMatches,
    Matches,
    concat_matches,
    id_weight,
    match_episode,
    slice_labels,
)
from loopgap.pipeline.metrics.names import MetricSpec, column_name, get_metric, parse_column
from loopgap.pipeline.metrics.planning import MaskedResult, displacement_errors, episode_mean
from loopgap.pipeline.metrics.summary import DETECTION_METRICS, DetectionSummary, MetricRow, summarize

__all__ = [
    "DETECTION_METRICS",
    "BoxSet",
    "DetMatches",
    "DetectionSummary",
    "EpisodeMetrics",
    "GtMatches",
    "MaskedResult",
    "Matches",
    "MetricRow",
    "MetricSpec",
    "column_name",
    "concat_matches",
    "displacement_errors",
    "encode_classes",
    "episode_mean",
    "evaluate_episode",
    "plan_rows",
    "get_metric",
    "id_weight",
    "match_episode",
    "parse_column",
    "slice_labels",
    "summarize",
]
