"""One call for everything the study measures on one episode: detection metrics and ADE/FDE."""

from __future__ import annotations

from dataclasses import dataclass

from loopgap._typing import NDArrayBool, NDArrayFloat
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics.boxes import BoxSet
from loopgap.pipeline.metrics.matching import Matches, match_episode
from loopgap.pipeline.metrics.planning import displacement_errors, episode_mean
from loopgap.pipeline.metrics.summary import MetricRow, summarize

__all__ = ["EpisodeMetrics", "evaluate_episode", "plan_rows"]


@dataclass(frozen=True)
class EpisodeMetrics:
    """The metrics of one episode.

    Attributes:
        rows: Long-format values ``(metric, class_name, distance_bin, value)``; ``ADE`` and ``FDE`` (metres)
            appear with class and bin ``"all"`` when plans were given (NaN if no frame had both plans).
        matches: The matches they were computed from (store them to re-summarise over other groupings).
    """

    rows: tuple[MetricRow, ...]
    matches: Matches

    def as_dict(self) -> dict[tuple[str, str, str], float]:
        """``{(metric, class, distance_bin): value}``."""
        return {(r.metric, r.class_name, r.distance_bin): r.value for r in self.rows}

    def value(self, metric: str, class_name: str = "all", distance_bin: str = "all") -> float:
        """One value; raises ``KeyError`` if absent."""
        return self.as_dict()[(metric, class_name, distance_bin)]


def evaluate_episode(
    gt: BoxSet,
    det: BoxSet,
    *,
    cfg: MetricsConfig,
    plan_m: NDArrayFloat | None = None,
    plan_gt_m: NDArrayFloat | None = None,
    plan_valid: NDArrayBool | None = None,
) -> EpisodeMetrics:
    """Every offline metric of one episode.

    Args:
        gt: Ground-truth boxes of all frames.
        det: Detections of all frames.
        cfg: Metrics configuration.
        plan_m: ``(F, K, 2)`` waypoints planned from perception (``/planner/waypoints``), or ``None``.
        plan_gt_m: ``(F, K, 2)`` waypoints planned from ground truth (``/planner/waypoints_gt``).
        plan_valid: ``(F,)`` frames where both plans exist; ``None`` = all.

    Returns:
        The long-format rows and the matches.

    Raises:
        ValueError: Malformed input, or only one of the two plans given.
    """
    matches = match_episode(gt, det, cfg=cfg)
    rows = list(summarize(matches, cfg=cfg).rows)
    if (plan_m is None) != (plan_gt_m is None):
        raise ValueError("give both plan_m and plan_gt_m, or neither")
    if plan_m is not None and plan_gt_m is not None:
        rows.extend(plan_rows(plan_m, plan_gt_m, plan_valid))
    return EpisodeMetrics(rows=tuple(rows), matches=matches)


def plan_rows(plan_m: NDArrayFloat, plan_gt_m: NDArrayFloat, plan_valid: NDArrayBool | None = None
              ) -> list[MetricRow]:
    """The episode's ``ADE`` and ``FDE`` rows: the per-frame errors (:func:`displacement_errors`), averaged over
    the valid frames (NaN when none is).

    Args:
        plan_m: ``(F, K, 2)`` waypoints planned from perception.
        plan_gt_m: ``(F, K, 2)`` waypoints planned from ground truth.
        plan_valid: ``(F,)`` frames where both plans exist; ``None`` = all.

    Returns:
        ``[ADE row, FDE row]``.
    """
    ade, fde = displacement_errors(plan_m, plan_gt_m, plan_valid)
    return [MetricRow(metric=name, class_name="all", distance_bin="all", value=float(episode_mean(per_frame).value))
            for name, per_frame in (("ADE", ade), ("FDE", fde))]
