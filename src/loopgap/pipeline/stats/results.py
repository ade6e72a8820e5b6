"""Result records of the correlation statistics: frozen, keyword-built, with ``to_row()`` for Arrow tables.

Each ``to_row()`` gives a dict with fixed keys (the fields in declaration order, then the derived values
named in ``_extra``), so a list of rows becomes a ``pyarrow.Table`` with one type per column.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

from loopgap.pipeline.metrics.names import Family, metric_family

__all__ = [
    "ComparisonResult",
    "CorrelationResult",
    "PredictionResult",
    "RouteAgreementResult",
    "UndefinedCorrelationWarning",
    "Level",
    "WilliamsResult",
    "to_rows",
]

Level = Literal["model", "route"]


class UndefinedCorrelationWarning(UserWarning):
    """A correlation is undefined (fewer than 3 models, or a constant metric or outcome); NaN is returned."""



class _Rowable:
    """Mixin: ``to_row()`` gives the dataclass fields, then the derived properties listed in ``_extra``."""

    _extra: tuple[str, ...] = ()

    def to_row(self) -> dict[str, Any]:
        """The result as a flat dict with fixed keys (fields in declaration order, then derived values)."""
        row = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        row.update({name: getattr(self, name) for name in self._extra})
        return row


def to_rows(results: Iterable[_Rowable]) -> list[dict[str, Any]]:
    """``[r.to_row() for r in results]``: rows with fixed keys, for ``pyarrow.Table.from_pylist``."""
    return [r.to_row() for r in results]


@dataclass(frozen=True, kw_only=True)
class CorrelationResult(_Rowable):
    """One correlation between an offline metric and an outcome.

    Attributes:
        metric: Offline metric name.
        outcome: Online outcome name.
        method: ``"pearson"``, ``"spearman"`` or ``"kendall"`` (tau-b).
        r: Signed coefficient; NaN when undefined.
        abs_r: ``|r|``, as the paper reports it.
        pvalue: Two-sided p-value from scipy.stats (at route level it assumes independent pairs).
        ci_low: Lower bound of the bootstrap percentile CI of the signed r.
        ci_high: Upper bound of that CI.
        n: Number of models (model level) or (model, route) pairs (route level) used.
        n_boot: Number of valid (non-degenerate) bootstrap resamples behind the CI.
        level: ``"model"`` (one point per model) or ``"route"`` (one point per model and route).
        confidence_level: Coverage of the CI, e.g. 0.95.
    """

    _extra = ("abs_ci_low", "abs_ci_high", "family")

    metric: str
    outcome: str
    method: str
    r: float
    abs_r: float
    pvalue: float
    ci_low: float
    ci_high: float
    n: int
    n_boot: int = 0
    level: str = "model"
    confidence_level: float = 0.95

    @property
    def abs_ci_low(self) -> float:
        """Lower CI bound on the |r| scale: the CI of sign(r) * rho (so it may dip below 0)."""
        return self.ci_low if self.r >= 0 else -self.ci_high

    @property
    def abs_ci_high(self) -> float:
        """Upper CI bound on the |r| scale (see :attr:`abs_ci_low`)."""
        return self.ci_high if self.r >= 0 else -self.ci_low

    @property
    def family(self) -> Family:
        """The metric's family (:func:`metric_family`)."""
        return metric_family(self.metric)


@dataclass(frozen=True, kw_only=True)
class WilliamsResult:
    """Williams' t-test of r12 = r13 for two correlations sharing variable 1 (Steiger 1980, eq. 3).

    Attributes:
        t: The statistic; positive when r12 > r13.
        df: Degrees of freedom, n - 3.
        pvalue: Two-sided p-value from Student's t with ``df``.
    """

    t: float
    df: int
    pvalue: float


@dataclass(frozen=True, kw_only=True)
class ComparisonResult(_Rowable):
    """Is metric A more predictive of the outcome than metric B?

    Attributes:
        metric_a: First metric.
        metric_b: Second metric.
        outcome: The shared outcome.
        method: Correlation used (Williams' test itself is for Pearson's r).
        abs_r_a: |r| of A with the outcome.
        abs_r_b: |r| of B with the outcome.
        diff_abs_r: ``abs_r_a - abs_r_b``.
        r_ab: Correlation between the sign-aligned metrics A and B.
        t: Williams' t (NaN unless method is Pearson or when undefined).
        df: n - 3.
        pvalue: Two-sided Williams' p-value.
        ci_low: Lower bound of the paired bootstrap percentile CI of ``diff_abs_r``.
        ci_high: Upper bound of that CI.
        n: Models with A, B and the outcome all finite.
        n_boot: Valid bootstrap resamples.
        confidence_level: Coverage of the CI.
    """

    metric_a: str
    metric_b: str
    outcome: str
    method: str
    abs_r_a: float
    abs_r_b: float
    diff_abs_r: float
    r_ab: float
    t: float
    df: int
    pvalue: float
    ci_low: float
    ci_high: float
    n: int
    n_boot: int
    confidence_level: float = 0.95


@dataclass(frozen=True, kw_only=True)
class PredictionResult(_Rowable):
    """Leave-one-model-out error of predicting the outcome from one metric with a straight line.

    Attributes:
        metric: Offline metric (the predictor).
        outcome: Predicted outcome.
        rmse: Root mean squared leave-one-out error of ``outcome ~ intercept + slope * metric``.
        mae: Mean absolute leave-one-out error of that line.
        rmse_baseline: The same for predicting the mean outcome of the other models (no metric).
        mae_baseline: MAE of that baseline.
        slope: Slope of the line fitted on all models (for the scatter plot).
        intercept: Intercept of that line.
        n: Models used.
    """

    _extra = ("rmse_skill",)

    metric: str
    outcome: str
    rmse: float
    mae: float
    rmse_baseline: float
    mae_baseline: float
    slope: float
    intercept: float
    n: int

    @property
    def rmse_skill(self) -> float:
        """``1 - rmse / rmse_baseline``: 0 means the metric does not help, 1 means perfect prediction."""
        if not self.rmse_baseline > 0:
            return math.nan
        return 1.0 - self.rmse / self.rmse_baseline


@dataclass(frozen=True, kw_only=True)
class RouteAgreementResult(_Rowable):
    """Within-route rank agreement: Kendall's tau-b between metric and outcome across models, per route.

    Attributes:
        metric: Offline metric.
        outcome: Outcome.
        mean_tau: Mean over routes of the per-route tau-b (signed).
        ci_low: Lower bound of the bootstrap percentile CI of the mean (routes resampled).
        ci_high: Upper bound of that CI.
        n_routes: Routes with at least ``min_models_per_route`` models and non-constant values.
        confidence_level: Coverage of the CI.
    """

    _extra = ("abs_mean_tau",)

    metric: str
    outcome: str
    mean_tau: float
    ci_low: float
    ci_high: float
    n_routes: int
    confidence_level: float = 0.95

    @property
    def abs_mean_tau(self) -> float:
        """``|mean_tau|``."""
        return abs(self.mean_tau)


