"""The correlation study over a store's models: per-model and per-route tables in, a :class:`CorrelationStudy` out.

The study's protocol (Schreier et al., ICCV 2023 workshops, Sec. 4): every metric is averaged over a model's
routes, giving one point per model (the ``aggregate`` stage, :func:`loopgap.pipeline.stages.aggregate`,
computes those means once); each offline metric is correlated with each online outcome over the models and
reported as |r|. :func:`run_study` adds, per outcome, comparisons of the best metric with every other one,
leave-one-model-out prediction errors, and the route-level view: correlations over (model, route) pairs
with a bootstrap that resamples whole models, and the within-route rank agreement (Kendall's tau-b across the
models of one route, averaged over routes, with a bootstrap CI over routes).

The statistics themselves are pure kernels in :mod:`loopgap.pipeline.stats`; the names of metrics and
outcomes, and the ``metric[class]@bin`` spelling of a column, come from
:mod:`loopgap.pipeline.metrics.names`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from loopgap._typing import NDArrayFloat
from loopgap.config import CorrelateConfig
from loopgap.pipeline.metrics.names import ALL, parse_column
from loopgap.pipeline.stats import (
    ComparisonResult,
    CorrelationResult,
    PredictionResult,
    RouteAgreementResult,
    UndefinedCorrelationWarning,
    compare_correlations,
    correlation,
    loo_prediction_error,
    percentile_ci,
    resample_counts,
    rowwise_kendall,
    warn_undefined,
)

__all__ = [
    "CorrelationStudy",
    "ExcludedEpisode",
    "ModelTable",
    "RouteTable",
    "correlate_table",
    "run_study",
    "within_route_agreement",
]

# --- inputs -------------------------------------------------------------------------------------------------


def _columns(values: Mapping[str, Any], n: int, what: str) -> dict[str, NDArrayFloat]:
    """Every column as :func:`_as_vector`; a name that is not a registered column raises UnknownMetricError."""
    for name in values:
        parse_column(name)
    return {k: _as_vector(v, n, f"{what}[{k!r}]") for k, v in values.items()}


def _as_vector(values: Any, n: int, what: str) -> NDArrayFloat:
    """A read-only float64 copy of ``values``; ValueError unless its shape is (n,)."""
    arr = np.array(values, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{what}: expected shape ({n},), got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ModelTable:
    """One row per model: the offline metrics and online outcomes the correlations run over.

    Attributes:
        models: Model names, (n,), unique.
        offline: Offline metric column (``names.column_name``) -> values, each (n,); NaN where undefined.
        online: Outcome name (DS, collisions, RC, IS) -> values, each (n,).

    Raises:
        ValueError: Duplicate models or a column of the wrong shape.
        UnknownMetricError: A column name that is not registered.
    """

    models: tuple[str, ...]
    offline: Mapping[str, NDArrayFloat]
    online: Mapping[str, NDArrayFloat]

    def __post_init__(self) -> None:
        models = tuple(str(m) for m in self.models)
        if len(set(models)) != len(models):
            raise ValueError(f"model names must be unique, got {models}")
        n = len(models)
        object.__setattr__(self, "models", models)
        object.__setattr__(self, "offline", _columns(self.offline, n, "offline"))
        object.__setattr__(self, "online", _columns(self.online, n, "online"))

    @property
    def n_models(self) -> int:
        """Number of models (rows)."""
        return len(self.models)

    def to_rows(self) -> list[dict[str, Any]]:
        """One dict per model: ``model`` then every offline metric, then every outcome (fixed keys)."""
        rows = []
        for i, model in enumerate(self.models):
            row: dict[str, Any] = {"model": model}
            row.update({k: float(v[i]) for k, v in self.offline.items()})
            row.update({k: float(v[i]) for k, v in self.online.items()})
            rows.append(row)
        return rows


@dataclass(frozen=True, eq=False)
class RouteTable:
    """One row per (model, route) pair, repetitions already averaged: the input of the route-level view.

    Attributes:
        models: Model of each row, (N,).
        routes: Route of each row, (N,).
        offline: Offline metric name -> values, each (N,).
        online: Outcome name -> values, each (N,) (collisions as a count on that route).
    """

    models: tuple[str, ...]
    routes: tuple[str, ...]
    offline: Mapping[str, NDArrayFloat]
    online: Mapping[str, NDArrayFloat]

    def __post_init__(self) -> None:
        models = tuple(str(m) for m in self.models)
        routes = tuple(str(r) for r in self.routes)
        n = len(models)
        if len(routes) != n:
            raise ValueError(f"routes: expected {n} entries like models, got {len(routes)}")
        if len(set(zip(models, routes, strict=True))) != n:
            raise ValueError("each (model, route) pair must appear once; average repetitions first")
        object.__setattr__(self, "models", models)
        object.__setattr__(self, "routes", routes)
        object.__setattr__(self, "offline", _columns(self.offline, n, "offline"))
        object.__setattr__(self, "online", _columns(self.online, n, "online"))


@dataclass(frozen=True, kw_only=True)
class ExcludedEpisode:
    """An episode left out of the correlations, for the report's note.

    Attributes:
        episode_id: The episode's content hash.
        model: Its model.
        route: Its route.
        reason: Why, e.g. ``"incomplete"`` (truncated log) or ``"no outcome"``.
    """

    episode_id: str
    model: str
    route: str
    reason: str


# --- correlations -------------------------------------------------------------------------------------------


def correlate_table(table: ModelTable | RouteTable, cfg: CorrelateConfig | None = None) -> list[CorrelationResult]:
    """Every (offline metric, outcome, method) correlation over the rows of a table.

    Over a :class:`ModelTable` the points are models (``level="model"``). Over a :class:`RouteTable` they are
    (model, route) pairs and the bootstrap resamples whole models (``level="route"``); the p-values there
    treat the pairs as independent and are optimistic.

    Args:
        table: The per-model or per-(model, route) table.
        cfg: Methods, outcomes, resamples, seed and confidence level; defaults if None.

    Returns:
        Results ordered by metric (table order), outcome (``cfg.outcomes`` order, those present), method.
    """
    cfg = cfg or CorrelateConfig()
    clusters = table.models if isinstance(table, RouteTable) else None
    out = [
        correlation(
            x,
            table.online[outcome],
            method,  # type: ignore[arg-type]
            metric=metric,
            outcome=outcome,
            n_resamples=cfg.n_resamples,
            confidence_level=cfg.confidence_level,
            seed=cfg.seed,
            clusters=clusters,
            warn=False,
        )
        for metric, x in table.offline.items()
        for outcome in _present_outcomes(table.online, cfg)
        for method in cfg.methods
    ]
    warn_undefined(out, "" if clusters is None else "route-level ")
    return out


def _present_outcomes(online: Mapping[str, Any], cfg: CorrelateConfig) -> list[str]:
    """The configured outcomes that the table has, in configured order."""
    return [o for o in cfg.outcomes if o in online]


# --- route level --------------------------------------------------------------------------------------------


def _pivot(routes: RouteTable, values: NDArrayFloat) -> NDArrayFloat:
    """(n_routes, n_models) matrix of one column, NaN where a pair is missing."""
    _, mi = np.unique(np.array(routes.models, dtype=object), return_inverse=True)
    _, ri = np.unique(np.array(routes.routes, dtype=object), return_inverse=True)
    mat = np.full((int(ri.max()) + 1, int(mi.max()) + 1), np.nan)
    mat[ri, mi] = values
    return mat


def within_route_agreement(routes: RouteTable, cfg: CorrelateConfig | None = None) -> list[RouteAgreementResult]:
    """Mean over routes of Kendall's tau-b between the metric and outcome rankings of the models.

    Args:
        routes: One row per (model, route).
        cfg: Outcomes, resamples, seed, level and ``min_models_per_route``.

    Returns:
        One result per (metric, outcome); NaN mean when no route qualifies.
    """
    cfg = cfg or CorrelateConfig()
    out = []
    outcomes = {o: _pivot(routes, routes.online[o]) for o in _present_outcomes(routes.online, cfg)}
    for metric, values in routes.offline.items():
        mx = _pivot(routes, values)
        for outcome, my in outcomes.items():
            tau = rowwise_kendall(mx, my, cfg.min_models_per_route)
            tau = tau[np.isfinite(tau)]
            if tau.size == 0:
                out.append(RouteAgreementResult(metric=metric, outcome=outcome, mean_tau=math.nan, ci_low=math.nan,
                                                ci_high=math.nan, n_routes=0, confidence_level=cfg.confidence_level))
                continue
            lo = hi = math.nan
            if cfg.n_resamples > 0:
                w = resample_counts(tau.size, cfg.n_resamples, cfg.seed)
                lo, hi, _ = percentile_ci(w @ tau / tau.size, cfg.confidence_level)
            out.append(RouteAgreementResult(metric=metric, outcome=outcome, mean_tau=float(tau.mean()), ci_low=lo,
                                            ci_high=hi, n_routes=int(tau.size), confidence_level=cfg.confidence_level))
    return out


# --- the whole study ----------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class CorrelationStudy:
    """Everything :func:`run_study` computes.

    Attributes:
        correlations: Model-level correlations (:func:`correlate_table`).
        comparisons: Metric-vs-metric comparisons (:func:`compare_correlations`).
        predictions: Leave-one-model-out errors, one per (metric, outcome).
        route_correlations: Correlations over (model, route) pairs; empty without a route table.
        route_agreement: Within-route rank agreement; empty without a route table.
        primary_method: The method Table 1 and the comparisons use.
    """

    correlations: tuple[CorrelationResult, ...]
    comparisons: tuple[ComparisonResult, ...]
    predictions: tuple[PredictionResult, ...]
    route_correlations: tuple[CorrelationResult, ...] = ()
    route_agreement: tuple[RouteAgreementResult, ...] = ()
    primary_method: str = "pearson"
    _index: dict[tuple[str, str, str, str], CorrelationResult] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        for r in (*self.correlations, *self.route_correlations):
            self._index[(r.level, r.metric, r.outcome, r.method)] = r

    def get(
        self, metric: str, outcome: str, method: str | None = None, level: str = "model"
    ) -> CorrelationResult | None:
        """The correlation of ``metric`` with ``outcome`` (primary method unless named), or None."""
        return self._index.get((level, metric, outcome, method or self.primary_method))

    def metrics(self) -> list[str]:
        """Metric names in first-seen order."""
        return list(dict.fromkeys(r.metric for r in self.correlations))

    def outcomes(self) -> list[str]:
        """Outcome names in first-seen order."""
        return list(dict.fromkeys(r.outcome for r in self.correlations))

    def ranking(self, outcome: str, method: str | None = None) -> list[CorrelationResult]:
        """Defined correlations with ``outcome``, most predictive (largest |r|) first."""
        m = method or self.primary_method
        rows = [r for r in self.correlations if r.outcome == outcome and r.method == m and np.isfinite(r.abs_r)]
        return sorted(rows, key=lambda r: (-r.abs_r, r.metric))

    def comparison(self, metric_a: str, metric_b: str, outcome: str) -> ComparisonResult | None:
        """The comparison of A with B on ``outcome``, or None if it was not computed."""
        for c in self.comparisons:
            if (c.metric_a, c.metric_b, c.outcome) == (metric_a, metric_b, outcome):
                return c
        return None

    def prediction(self, metric: str, outcome: str) -> PredictionResult | None:
        """The leave-one-out result of ``metric`` for ``outcome``, or None."""
        for p in self.predictions:
            if (p.metric, p.outcome) == (metric, outcome):
                return p
        return None


def _comparison_pairs(study: CorrelationStudy, table: ModelTable, cfg: CorrelateConfig) -> list[tuple[str, str, str]]:
    """(A, B, outcome): the configured pairs, plus the best metric of each outcome against every other."""
    pairs: list[tuple[str, str, str]] = []
    for outcome in _present_outcomes(table.online, cfg):
        for a, b in cfg.comparisons:
            if a in table.offline and b in table.offline:
                pairs.append((a, b, outcome))
        # Distance-bin variants are left out of the automatic pairs: they are breakdowns, not candidates.
        ranked = [r for r in study.ranking(outcome) if parse_column(r.metric).distance_bin == ALL]
        if ranked:
            best = ranked[0].metric
            pairs.extend((best, r.metric, outcome) for r in ranked[1:])
    return list(dict.fromkeys(pairs))


def run_study(
    table: ModelTable, cfg: CorrelateConfig | None = None, routes: RouteTable | None = None
) -> CorrelationStudy:
    """Correlations, comparisons, leave-one-out errors and (with ``routes``) the route-level view.

    Comparisons: every pair in ``cfg.comparisons`` and, per outcome, the metric with the largest |r|
    (primary method) against every other metric, distance-bin variants (``AP@0-20m``) excepted. Their
    p-values are not corrected for multiplicity, and the best metric is chosen on the same data, so read
    them as screening, not confirmation (docs/report.md).

    Args:
        table: The per-model table.
        cfg: The correlate configuration; defaults if None.
        routes: The per-(model, route) table for the route-level view, or None.

    Returns:
        The study's numbers.
    """
    cfg = cfg or CorrelateConfig()
    correlations = tuple(correlate_table(table, cfg))
    draft = CorrelationStudy(correlations=correlations, comparisons=(), predictions=(),
                             primary_method=cfg.primary_method)
    comparisons = tuple(
        compare_correlations(
            table.offline[a],
            table.offline[b],
            table.online[o],
            names=(a, b, o),
            method=cfg.primary_method,  # type: ignore[arg-type]
            n_resamples=cfg.n_resamples,
            confidence_level=cfg.confidence_level,
            seed=cfg.seed,
            warn=False,
        )
        for a, b, o in _comparison_pairs(draft, table, cfg)
    )
    undefined = [c for c in comparisons if not math.isfinite(c.diff_abs_r)]
    if undefined:
        warnings.warn(
            f"{len(undefined)} of {len(comparisons)} metric comparisons are undefined (a constant input or "
            f"fewer than 4 models) and are NaN, e.g. {undefined[0].metric_a} vs {undefined[0].metric_b} on "
            f"{undefined[0].outcome}",
            UndefinedCorrelationWarning,
            stacklevel=2,
        )
    predictions = tuple(
        loo_prediction_error(x, table.online[o], metric=m, outcome=o)
        for m, x in table.offline.items()
        for o in _present_outcomes(table.online, cfg)
    )
    route_corr: tuple[CorrelationResult, ...] = ()
    agreement: tuple[RouteAgreementResult, ...] = ()
    if routes is not None:
        route_corr = tuple(correlate_table(routes, cfg))
        agreement = tuple(within_route_agreement(routes, cfg))
    return CorrelationStudy(correlations=correlations, comparisons=comparisons, predictions=predictions,
                            route_correlations=route_corr, route_agreement=agreement, primary_method=cfg.primary_method)
