"""Planner-centric metrics: ADE and FDE between the plan given perception and the plan given ground truth.

Per frame (the paper, §3.3; the shape of av2 ``motion_forecasting/eval/metrics.py: compute_ade/compute_fde``
and nuPlan's ``planner_expert_average_l2_error``): with ``p_k`` the k-th waypoint planned from perception and
``q_k`` the one planned from ground truth,

* ``ADE = mean_k ||p_k - q_k||_2`` over the K waypoints,
* ``FDE = ||p_K - q_K||_2`` at the last waypoint.

Per episode each is the mean over the frames where both plans exist (``valid``); other frames are masked,
never zero, and an episode without a valid frame has ``valid = False`` (waymax ``MetricResult`` style).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat

__all__ = ["MaskedResult", "displacement_errors", "episode_mean"]


@dataclass(frozen=True, kw_only=True)
class MaskedResult:
    """A metric value with a validity mask (waymax ``MetricResult``).

    Attributes:
        value: ``(...)`` values; entries where ``valid`` is False are NaN.
        valid: ``(...)`` same shape; whether each value is defined.
    """

    value: NDArrayFloat
    valid: NDArrayBool

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` if the shapes differ, ``valid`` is not boolean or a valid value is NaN."""
        value, valid = np.asarray(self.value), np.asarray(self.valid)
        if value.shape != valid.shape:
            raise ValueError(f"value shape {value.shape} != valid shape {valid.shape}")
        if valid.dtype != np.bool_:
            raise ValueError(f"valid must be boolean, got {valid.dtype}")
        if np.isnan(value[valid]).any():
            raise ValueError("a valid entry is NaN")


def displacement_errors(
    plan_m: NDArrayFloat, plan_gt_m: NDArrayFloat, valid: NDArrayBool | None = None
) -> tuple[MaskedResult, MaskedResult]:
    """Per-frame ADE and FDE.

    Args:
        plan_m: ``(F, K, 2)`` waypoints planned from perception, metres.
        plan_gt_m: ``(F, K, 2)`` waypoints planned from ground truth, metres.
        valid: ``(F,)`` frames where both plans exist; ``None`` = all. A frame with a non-finite waypoint
            is invalid as well.

    Returns:
        ``(ADE, FDE)``, each a ``(F,)`` masked result in metres.

    Raises:
        ValueError: Shapes that are not ``(F, K, 2)`` alike, ``K = 0``, or a ``valid`` of another length.
    """
    p = np.asarray(plan_m, dtype=np.float64)
    q = np.asarray(plan_gt_m, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 2 or p.shape != q.shape:
        raise ValueError(f"plans must both have shape (F, K, 2), got {p.shape} and {q.shape}")
    if p.shape[1] == 0:
        raise ValueError("plans need at least one waypoint (K >= 1)")
    n_frames = p.shape[0]
    mask = np.ones(n_frames, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if mask.shape != (n_frames,):
        raise ValueError(f"valid: expected shape ({n_frames},), got {mask.shape}")
    mask = mask & np.isfinite(p).all(axis=(1, 2)) & np.isfinite(q).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(p - q, axis=2)
    ade = np.where(mask, err.mean(axis=1), np.nan)
    fde = np.where(mask, err[:, -1], np.nan)
    return MaskedResult(value=ade, valid=mask), MaskedResult(value=fde, valid=mask.copy())


def episode_mean(per_frame: MaskedResult) -> MaskedResult:
    """Mean over the valid frames; a 0-d masked result, invalid (NaN) when no frame is valid.

    Args:
        per_frame: ``(F,)`` masked per-frame values.

    Returns:
        A 0-d masked result.
    """
    valid = bool(per_frame.valid.any())
    value = float(per_frame.value[per_frame.valid].mean()) if valid else float("nan")
    return MaskedResult(value=np.asarray(value), valid=np.asarray(valid))
