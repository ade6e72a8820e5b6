"""Which offline metric predicts driving: correlations over models, with their uncertainty.

The study's protocol (Schreier et al., ICCV 2023 workshops, Sec. 4): every metric is averaged over a model's
routes, giving one point per model; Pearson's r between each offline metric and each online outcome is
computed over the models and reported as |r|. This module adds what the paper leaves out:

* **Three coefficients.** Pearson, Spearman and Kendall (tau-b), with their scipy.stats p-values
  (``pearsonr``, ``spearmanr``, ``kendalltau``; two-sided). ``r`` keeps its sign; ``abs_r = |r|`` is what
  Table 1 shows. TP errors (ATE, ASE, AOE, AVE) and ADE/FDE are lower-is-better, so when they predict DS
  their r is negative, and #collisions is lower-is-better too; |r| makes them comparable.
* **Bootstrap confidence intervals**, percentile method, resampling *models* with replacement (the model is
  the unit of observation). All ``B`` resamples are drawn at once as an index array ``(B, n)`` from
  ``numpy.random.default_rng(seed)`` and turned into integer weights ``(B, n)`` (how often each model was
  drawn); every statistic is then computed on the whole batch with numpy. With integer weights the weighted
  Pearson, the Spearman of weighted average ranks and the weighted tau-b equal exactly what scipy gives on
  the expanded resample (the tests check this). The same seed gives the same resamples for every metric, so
  the resamples of two metrics over the same models are paired.
* **Degenerate resamples.** A resample in which the metric or the outcome takes a single distinct value
  (e.g. one model drawn 16 times, or only tied models drawn) has no correlation. It is marked NaN and left
  out of the percentiles; ``n_boot`` in every result says how many resamples were valid. With 16 models
  and continuous metrics this practically never happens; with very few models or heavily tied outcomes
  (integer collision counts) it can, and ``n_boot`` shows it.
* **Comparing two metrics** that share the outcome: Williams' t-test for dependent correlations (Steiger
  1980, Psychological Bulletin 87(2), eq. 3), df = n - 3, two-sided, plus a paired bootstrap CI of the
  difference in |r|. Both compare the *sign-aligned* correlations: each metric is multiplied by the sign of
  its full-sample r with the outcome, so that |r_A| - |r_B| is compared, which is what Table 1 ranks.
* **Leave-one-model-out prediction error** of a least-squares line outcome ~ a + b * metric: RMSE and MAE,
  beside the same errors of the mean-only model (no metric), so a metric's value is its error reduction.
* **Route level.** Correlations over every (model, route) pair (the p-values there treat pairs as
  independent and are optimistic; the bootstrap resamples whole models, so its CI is the honest one), and the
  within-route rank agreement: Kendall's tau-b between metric and outcome across the models of one route,
  averaged over routes, with a bootstrap CI over routes.

NaN handling: a model whose metric or outcome is NaN (not finite) is dropped *for that pair only*; ``n`` in
each result is the number of models used. Fewer than 3 models, or a constant metric or outcome, make the
correlation undefined: the result has NaN r, p and CI, and :class:`UndefinedCorrelationWarning` is emitted
(scikit-learn's convention for undefined metrics).

Metric names are free-form; :func:`metric_family` classifies them by prefix for the report's markers (see
its docstring). Everything here is pure (numpy/scipy) and returns frozen dataclasses whose ``to_row()``
gives a dict with fixed keys, ready for an Arrow table.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
from scipy import stats

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import CorrelateConfig

Method = Literal["pearson", "spearman", "kendall"]
Family = Literal["detection", "inverse-distance", "planner"]
Level = Literal["model", "route"]

#: Every correlation method, in the order the report lists them.
METHODS: tuple[Method, ...] = get_args(Method)
#: The online outcomes of the study: driving score, #collisions, route completion, infraction score.
OUTCOMES: tuple[str, ...] = ("DS", "collisions", "RC", "IS")
#: Base metric names (before any ``@bin`` suffix) for which lower is better.
LOWER_IS_BETTER: frozenset[str] = frozenset({"ATE", "ASE", "AOE", "AVE", "AAE", "ADE", "FDE", "collisions"})
#: Prefixes of planner-centric metrics (:func:`metric_family`).
PLANNER_PREFIXES: tuple[str, ...] = ("ADE", "FDE", "PKL")
#: Prefix of inverse-distance-weighted metrics (:func:`metric_family`).
INVERSE_DISTANCE_PREFIX = "ID-"


class UndefinedCorrelationWarning(UserWarning):
    """A correlation is undefined (fewer than 3 models, or a constant metric or outcome); NaN is returned."""


# --- names --------------------------------------------------------------------------------------------------


def base_metric(name: str) -> str:
    """The metric without its distance-bin suffix: ``"AP@0-20m"`` -> ``"AP"``."""
    return name.split("@", 1)[0]


def distance_bin(name: str) -> str | None:
    """The distance-bin suffix of a metric name, or None: ``"AP@0-20m"`` -> ``"0-20m"``."""
    parts = name.split("@", 1)
    return parts[1] if len(parts) == 2 else None


def metric_family(name: str) -> Family:
    """Classify a metric by its name, for the report's markers and groupings.

    Rules, applied to the name without its ``@bin`` suffix: a name starting with ``ID-`` is
    ``"inverse-distance"`` (ID-AP, ID-NDS, ...); a name starting with ``ADE``, ``FDE`` or ``PKL`` is
    ``"planner"``; everything else (AP, AOS, NDS and its ablations, the TP errors) is ``"detection"``.

    Args:
        name: A metric name such as ``"NDS-noATE"`` or ``"ID-AP@0-20m"``.

    Returns:
        The family.
    """
    base = base_metric(name)
    if base.startswith(INVERSE_DISTANCE_PREFIX):
        return "inverse-distance"
    if base.startswith(PLANNER_PREFIXES):
        return "planner"
    return "detection"


def class_of(name: str) -> str | None:
    """The class of a per-class metric name, or None: ``"ATE[car]@0-20m"`` -> ``"car"``."""
    base = base_metric(name)
    if base.endswith("]") and "[" in base:
        return base[base.index("[") + 1 : -1]
    return None


def lower_is_better(name: str) -> bool:
    """Whether a smaller value of this metric or outcome is better (TP errors, ADE/FDE, collisions).

    ``ID-``, ``[class]`` and ``@bin`` decorations are ignored: ``"ID-ATE[car]@0-20m"`` is lower-is-better
    like ``"ATE"``.
    """
    base = base_metric(name).split("[", 1)[0]
    if base.startswith(INVERSE_DISTANCE_PREFIX):
        base = base[len(INVERSE_DISTANCE_PREFIX) :]
    return base in LOWER_IS_BETTER


# --- inputs -------------------------------------------------------------------------------------------------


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
        offline: Offline metric name -> values, each (n,); NaN where undefined for a model.
        online: Outcome name (DS, collisions, RC, IS) -> values, each (n,).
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
        object.__setattr__(self, "offline", {k: _as_vector(v, n, f"offline[{k!r}]") for k, v in self.offline.items()})
        object.__setattr__(self, "online", {k: _as_vector(v, n, f"online[{k!r}]") for k, v in self.online.items()})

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
        object.__setattr__(self, "offline", {k: _as_vector(v, n, f"offline[{k!r}]") for k, v in self.offline.items()})
        object.__setattr__(self, "online", {k: _as_vector(v, n, f"online[{k!r}]") for k, v in self.online.items()})


@dataclass(frozen=True)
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


def aggregate_models(routes: RouteTable, *, sum_outcomes: Iterable[str] = ("collisions",)) -> ModelTable:
    """Per-model aggregates, the study's protocol: the mean over a model's routes.

    Offline metrics and DS, RC, IS are the mean over the model's routes where the value is finite; the
    outcomes in ``sum_outcomes`` (#collisions) are the total over those routes. A model with no finite value
    for a column gets NaN there.

    Args:
        routes: One row per (model, route), (N,).
        sum_outcomes: Outcomes aggregated by sum instead of mean.

    Returns:
        One row per model, models in sorted order.
    """
    names, inverse = np.unique(np.array(routes.models, dtype=object), return_inverse=True)
    n_models = len(names)
    summed = set(sum_outcomes)

    def reduce(values: NDArrayFloat, how: str) -> NDArrayFloat:
        ok = np.isfinite(values)
        total = np.bincount(inverse[ok], weights=values[ok], minlength=n_models)
        count = np.bincount(inverse[ok], minlength=n_models).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = total if how == "sum" else total / count
        return np.where(count > 0, out, np.nan)

    offline = {k: reduce(v, "mean") for k, v in routes.offline.items()}
    online = {k: reduce(v, "sum" if k in summed else "mean") for k, v in routes.online.items()}
    return ModelTable(models=tuple(str(m) for m in names), offline=offline, online=online)


# --- results ------------------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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


# --- bootstrap kernels --------------------------------------------------------------------------------------


def resample_counts(n: int, n_resamples: int, seed: int) -> NDArrayFloat:
    """Bootstrap resamples of ``n`` items as integer weights: how often each item was drawn.

    All ``n_resamples * n`` indices are drawn at once with ``default_rng(seed).integers``; the same
    ``(n, n_resamples, seed)`` always gives the same resamples. The result is cached and read-only (every
    correlation over the same models reuses it).

    Args:
        n: Number of items (models).
        n_resamples: Number of resamples ``B``.
        seed: Seed of the generator.

    Returns:
        (B, n) float64 counts, read-only; each row sums to ``n``.
    """
    return _resample_counts(int(n), int(n_resamples), int(seed))


@functools.lru_cache(maxsize=64)
def _resample_counts(n: int, n_resamples: int, seed: int) -> NDArrayFloat:
    """Cached body of :func:`resample_counts`."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_resamples, n))
    flat = (np.arange(n_resamples)[:, None] * n + idx).ravel()
    counts = np.bincount(flat, minlength=n_resamples * n).reshape(n_resamples, n).astype(np.float64)
    counts.setflags(write=False)
    return counts


def _constant_in_resample(v: NDArrayFloat, cl: NDArrayInt, drawn: NDArrayFloat) -> NDArrayBool:
    """(B,) whether the items of the drawn clusters all share one value of ``v``.

    ``drawn`` is (B, C), 1 where a cluster was drawn. A resample is constant iff it draws no cluster
    whose own items differ and the clusters it draws all hold the same single value.
    """
    n_clusters = drawn.shape[1]
    cmin = np.full(n_clusters, np.inf)
    cmax = np.full(n_clusters, -np.inf)
    np.minimum.at(cmin, cl, v)
    np.maximum.at(cmax, cl, v)
    const = cmin == cmax
    _, value_id = np.unique(cmin[const], return_inverse=True)
    onehot = np.zeros((int(const.sum()), int(value_id.max()) + 1 if value_id.size else 0))
    onehot[np.arange(value_id.size), value_id] = 1.0
    values_drawn = ((drawn[:, const] @ onehot) > 0).sum(axis=1)
    mixed_drawn = drawn[:, ~const].sum(axis=1) > 0
    return ~mixed_drawn & (values_drawn == 1)


def _weighted_pearson(x: NDArrayFloat, y: NDArrayFloat, w: NDArrayFloat, rescale: bool = True) -> NDArrayFloat:
    """Weighted Pearson r per row (two-pass); ``x``, ``y`` are (n,) or (B, n), ``w`` is (B, n).

    ``rescale=False`` skips the per-row scaling, for inputs (ranks) whose squares cannot under- or overflow.
    """
    sw = w.sum(axis=1, keepdims=True)
    dx = x - (w * x).sum(axis=1, keepdims=True) / sw
    dy = y - (w * y).sum(axis=1, keepdims=True) / sw
    if rescale:
        dx, dy = _row_unit_range(dx, w), _row_unit_range(dy, w)
    wdx = w * dx
    sxy = (wdx * dy).sum(axis=1)
    sxx = (wdx * dx).sum(axis=1)
    syy = (w * dy * dy).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = sxy / np.sqrt(sxx * syy)
    return np.clip(r, -1.0, 1.0)


def _row_unit_range(d: NDArrayFloat, w: NDArrayFloat) -> NDArrayFloat:
    """Deviations divided by their largest drawn magnitude, per row.

    r is scale-invariant; the division keeps the squares of tiny (subnormal) or huge spreads representable.
    """
    drawn = w > 0
    top = np.where(drawn, np.abs(d), 0.0).max(axis=1, keepdims=True)
    # Undrawn entries carry weight 0 and can dwarf a subnormal spread of the drawn ones; scaling them would
    # overflow, and their value never matters, so they are zeroed first.
    return np.divide(np.where(drawn, d, 0.0), top, out=np.zeros_like(d), where=top > 0)


def _pearson_by_moments(x: NDArrayFloat, y: NDArrayFloat, cl: NDArrayInt, w: NDArrayFloat) -> NDArrayFloat:
    """Pearson r per resample from per-cluster sums of 1, x, y, x^2, y^2, xy: O(n + B * C).

    The one-pass variance E[x^2] - E[x]^2 loses about log10(E[x^2] / var) digits. Data are centred and
    scaled on the full sample first, so for almost every resample var ~ E[x^2]; the few resamples where
    var < 1e-4 * E[x^2] (values that nearly coincide) are recomputed two-pass on item weights, keeping
    every r within ~1e-12 of scipy on the expanded sample.
    """
    xc = x - x.mean()
    yc = y - y.mean()
    xc = xc / max(float(np.abs(xc).max()), np.finfo(np.float64).tiny)
    yc = yc / max(float(np.abs(yc).max()), np.finfo(np.float64).tiny)
    n_clusters = w.shape[1]
    cols = (np.ones_like(xc), xc, yc, xc * xc, yc * yc, xc * yc)
    sums = np.stack([np.bincount(cl, weights=c, minlength=n_clusters) for c in cols], axis=1)
    m: NDArrayFloat = (w @ sums) / (w @ sums[:, :1])
    ex2, ey2 = m[:, 3], m[:, 4]
    sxx = ex2 - m[:, 1] ** 2
    syy = ey2 - m[:, 2] ** 2
    sxy = m[:, 5] - m[:, 1] * m[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.clip(sxy / np.sqrt(sxx * syy), -1.0, 1.0)
    redo = ~((sxx > 1e-4 * ex2) & (syy > 1e-4 * ey2))
    if redo.any():
        r[redo] = _weighted_pearson(x, y, w[redo][:, cl])
    return r


def _resample_ranks(v: NDArrayFloat, cl: NDArrayInt, w: NDArrayFloat) -> NDArrayFloat:
    """Average ranks (ties share the mean rank) of every item within each expanded resample, (B, n).

    rank_i = sum_c w_c * less_c(i) + (sum_c w_c * equal_c(i) + 1) / 2, where less_c(i) and equal_c(i)
    count the items of cluster c below and equal to v_i: scipy.stats.rankdata's "average" rule on the
    expanded sample, as one (B, C) @ (C, n) product.
    """
    n_clusters = w.shape[1]
    less = np.zeros((n_clusters, v.shape[0]))
    equal = np.zeros((n_clusters, v.shape[0]))
    for c in range(n_clusters):  # one pass per cluster (model), not per item
        members = np.sort(v[cl == c])
        lo = np.searchsorted(members, v, side="left")
        less[c] = lo
        equal[c] = np.searchsorted(members, v, side="right") - lo
    return w @ (less + equal / 2.0) + 0.5


def _kendall_by_clusters(
    x: NDArrayFloat, y: NDArrayFloat, cl: NDArrayInt, w: NDArrayFloat, block: int = 512
) -> NDArrayFloat:
    """Kendall tau-b per resample from cluster weights, (B,).

    Copies of one item tie in both variables and add to no sum; copies of items i != j form
    w_c(i) * w_c(j) pairs of sign s_x(i, j) * s_y(i, j). So with K_cd = sum over i in c, j in d of
    s_x s_y (and likewise |s_x|, |s_y|), tau-b = w'Kw / sqrt(w'|K_x|w * w'|K_y|w): scipy's tau-b of the
    expanded sample. The C x C sums are built once, in row blocks to bound memory at block * n.
    """
    n_clusters = w.shape[1]
    onehot = np.zeros((x.shape[0], n_clusters))
    onehot[np.arange(x.shape[0]), cl] = 1.0
    k_num = np.zeros((n_clusters, n_clusters))
    k_x = np.zeros((n_clusters, n_clusters))
    k_y = np.zeros((n_clusters, n_clusters))
    for start in range(0, x.shape[0], block):
        stop = min(start + block, x.shape[0])
        sx = np.sign(x[start:stop, None] - x[None, :])
        sy = np.sign(y[start:stop, None] - y[None, :])
        rows = onehot[start:stop].T
        k_num += rows @ (sx * sy) @ onehot
        k_x += rows @ np.abs(sx) @ onehot
        k_y += rows @ np.abs(sy) @ onehot
    # w'Kw per row as ((w @ K) * w).sum(1): a BLAS product, much faster than the equivalent einsum.
    num = ((w @ k_num) * w).sum(axis=1)
    den = ((w @ k_x) * w).sum(axis=1) * ((w @ k_y) * w).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = num / np.sqrt(den)
    return np.clip(tau, -1.0, 1.0)


def bootstrap_statistic(
    x: NDArrayFloat,
    y: NDArrayFloat,
    method: Method,
    weights: NDArrayFloat,
    clusters: NDArrayInt | None = None,
) -> NDArrayFloat:
    """The correlation on every bootstrap resample at once.

    Args:
        x: Metric values, (n,), finite.
        y: Outcome values, (n,), finite.
        method: ``"pearson"``, ``"spearman"`` or ``"kendall"``.
        weights: (B, C) integer counts from :func:`resample_counts`: how often each cluster was drawn.
        clusters: (n,) cluster index in [0, C) of each item; None means every item is its own cluster
            (C = n), the model-level bootstrap.

    Returns:
        (B,) coefficients; NaN for a degenerate resample (metric or outcome with a single distinct value).

    Raises:
        ValueError: Unknown method or mismatched shapes.
    """
    n = x.shape[0]
    cl = np.arange(n, dtype=np.int64) if clusters is None else np.asarray(clusters, dtype=np.int64)
    if x.shape != y.shape or x.ndim != 1 or weights.ndim != 2 or cl.shape != (n,):
        raise ValueError(f"bad shapes: x {x.shape}, y {y.shape}, weights {weights.shape}, clusters {cl.shape}")
    if n and (cl.min() < 0 or cl.max() >= weights.shape[1]):
        raise ValueError(f"cluster indices must lie in [0, {weights.shape[1]}), got [{cl.min()}, {cl.max()}]")
    drawn = (weights > 0).astype(np.float64)
    degenerate = _constant_in_resample(x, cl, drawn) | _constant_in_resample(y, cl, drawn)
    if method == "pearson":
        out = _pearson_by_moments(x, y, cl, weights)
    elif method == "spearman":
        rx, ry = _resample_ranks(x, cl, weights), _resample_ranks(y, cl, weights)
        out = _weighted_pearson(rx, ry, weights[:, cl], rescale=False)
    elif method == "kendall":
        out = _kendall_by_clusters(x, y, cl, weights)
    else:
        raise ValueError(f"unknown correlation method {method!r} (known: {', '.join(METHODS)})")
    out[degenerate] = np.nan
    return out


def _percentile_ci(samples: NDArrayFloat, level: float) -> tuple[float, float, int]:
    """Percentile interval of the finite samples, and how many there were."""
    ok = samples[np.isfinite(samples)]
    if ok.size == 0:
        return math.nan, math.nan, 0
    alpha = 1.0 - level
    lo, hi = np.quantile(ok, [alpha / 2.0, 1.0 - alpha / 2.0])
    return float(lo), float(hi), int(ok.size)


# --- correlations -------------------------------------------------------------------------------------------


def _scipy_correlation(x: NDArrayFloat, y: NDArrayFloat, method: Method) -> tuple[float, float]:
    """(statistic, two-sided p-value) from scipy.stats."""
    if method == "pearson":
        res = stats.pearsonr(x, y)
    elif method == "spearman":
        res = stats.spearmanr(x, y)
    elif method == "kendall":
        res = stats.kendalltau(x, y)
    else:
        raise ValueError(f"unknown correlation method {method!r} (known: {', '.join(METHODS)})")
    return float(res.statistic), float(res.pvalue)


def _finite_pair(x: Any, y: Any) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
    """Both vectors restricted to the items where both are finite, and that mask."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"expected two vectors of the same shape (n,), got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok], ok


def _is_constant(v: NDArrayFloat) -> bool:
    """Whether all values are equal (no correlation is defined)."""
    return bool(v.size == 0 or np.all(v == v[0]))


def correlation(
    x: Any,
    y: Any,
    method: Method = "pearson",
    *,
    metric: str = "metric",
    outcome: str = "outcome",
    n_resamples: int = 2000,
    confidence_level: float = 0.95,
    seed: int = 0,
    clusters: Any = None,
    warn: bool = True,
) -> CorrelationResult:
    """One correlation with its p-value and bootstrap CI.

    Args:
        x: Metric values, (n,); items where x or y is NaN are dropped.
        y: Outcome values, (n,).
        method: ``"pearson"``, ``"spearman"`` or ``"kendall"`` (tau-b).
        metric: Name stored in the result.
        outcome: Name stored in the result.
        n_resamples: Bootstrap resamples ``B``; 0 skips the CI (NaN bounds).
        confidence_level: Coverage of the CI, in (0, 1).
        seed: Bootstrap seed.
        clusters: Optional (n,) labels; when given, whole clusters (models) are resampled instead of
            items and the result is marked ``level="route"``.
        warn: Emit :class:`UndefinedCorrelationWarning` when undefined (batch callers summarise instead).

    Returns:
        The result; ``r``, ``pvalue`` and the CI are NaN (with a warning) when undefined.

    Raises:
        ValueError: Mismatched shapes, unknown method, or a confidence level outside (0, 1).
    """
    if not 0.0 < confidence_level < 1.0:
        raise ValueError(f"confidence_level must lie in (0, 1), got {confidence_level}")
    if method not in METHODS:
        raise ValueError(f"unknown correlation method {method!r} (known: {', '.join(METHODS)})")
    xs, ys, ok = _finite_pair(x, y)
    level: Level = "model" if clusters is None else "route"
    n = int(xs.size)
    nan = math.nan
    if n < 3 or _is_constant(xs) or _is_constant(ys):
        if warn:
            why = "fewer than 3 finite pairs" if n < 3 else "a constant input"
            warnings.warn(
                f"{method} correlation of {metric!r} with {outcome!r} is undefined ({why}); returning NaN",
                UndefinedCorrelationWarning,
                stacklevel=2,
            )
        return CorrelationResult(metric, outcome, method, nan, nan, nan, nan, nan, n, 0, level, confidence_level)
    r, p = _scipy_correlation(xs, ys, method)
    lo = hi = nan
    n_boot = 0
    if n_resamples > 0:
        cluster_idx: NDArrayInt | None = None
        if clusters is None:
            weights = resample_counts(n, n_resamples, seed)
        else:
            labels = np.asarray(clusters)
            if labels.shape != ok.shape:
                raise ValueError(f"clusters: expected shape {ok.shape}, got {labels.shape}")
            _, inverse = np.unique(labels[ok], return_inverse=True)
            cluster_idx = inverse.astype(np.int64)
            weights = resample_counts(int(cluster_idx.max()) + 1, n_resamples, seed)
        boot = bootstrap_statistic(xs, ys, method, weights, cluster_idx)
        lo, hi, n_boot = _percentile_ci(boot, confidence_level)
    return CorrelationResult(metric, outcome, method, r, abs(r), p, lo, hi, n, n_boot, level, confidence_level)


def correlate_table(table: ModelTable, cfg: CorrelateConfig | None = None) -> list[CorrelationResult]:
    """Every (offline metric, outcome, method) correlation over the models.

    Args:
        table: The per-model table.
        cfg: Methods, outcomes, resamples, seed and confidence level; defaults if None.

    Returns:
        Results ordered by metric (table order), outcome (``cfg.outcomes`` order, those present), method.
    """
    cfg = cfg or CorrelateConfig()
    out = []
    for metric, x in table.offline.items():
        for outcome in _present_outcomes(table.online, cfg):
            for method in cfg.methods:
                out.append(
                    correlation(
                        x,
                        table.online[outcome],
                        method,  # type: ignore[arg-type]
                        metric=metric,
                        outcome=outcome,
                        n_resamples=cfg.n_resamples,
                        confidence_level=cfg.confidence_level,
                        seed=cfg.seed,
                        warn=False,
                    )
                )
    _warn_undefined(out)
    return out


def _warn_undefined(results: Sequence[CorrelationResult], level: str = "") -> None:
    """One warning for all undefined correlations of a batch, naming their likely cause.

    An outcome (or metric) all of whose correlations are undefined is constant over the models, e.g. RC when
    every model completes every route; the warning names those first, then the remaining metrics.
    """
    bad = [r for r in results if not math.isfinite(r.r)]
    if not bad:
        return

    def all_bad(key: str) -> list[str]:
        total: dict[str, int] = {}
        undefined: dict[str, int] = {}
        for r in results:
            total[getattr(r, key)] = total.get(getattr(r, key), 0) + 1
        for r in bad:
            undefined[getattr(r, key)] = undefined.get(getattr(r, key), 0) + 1
        return sorted(k for k, n in undefined.items() if n == total[k])

    dead_outcomes = all_bad("outcome")
    rest = [r for r in bad if r.outcome not in dead_outcomes]
    metrics = sorted({r.metric for r in rest})
    parts = []
    if dead_outcomes:
        parts.append(f"constant outcome {', '.join(dead_outcomes)}")
    if metrics:
        shown = ", ".join(metrics[:5]) + (f" and {len(metrics) - 5} more" if len(metrics) > 5 else "")
        parts.append(f"metrics {shown}")
    warnings.warn(
        f"{len(bad)} of {len(results)} {level}correlations are undefined (a constant metric or outcome, or fewer "
        f"than 3 models) and are NaN: {'; '.join(parts)}",
        UndefinedCorrelationWarning,
        stacklevel=3,
    )


def _present_outcomes(online: Mapping[str, Any], cfg: CorrelateConfig) -> list[str]:
    """The configured outcomes that the table has, in configured order."""
    return [o for o in cfg.outcomes if o in online]


# --- comparing two metrics ----------------------------------------------------------------------------------


def williams_test(r12: float, r13: float, r23: float, n: int) -> WilliamsResult:
    """Williams' test of H0: rho12 = rho13 for two dependent correlations sharing variable 1.

    Steiger (1980), eq. 3, with 1 the outcome and 2, 3 the two metrics::

        t = (r12 - r13) * sqrt( (n - 1)(1 + r23) / (2 (n - 1)/(n - 3) |R| + rbar^2 (1 - r23)^3) )
        |R| = 1 - r12^2 - r13^2 - r23^2 + 2 r12 r13 r23,   rbar = (r12 + r13) / 2,   df = n - 3.

    Args:
        r12: Correlation of the outcome with metric A.
        r13: Correlation of the outcome with metric B.
        r23: Correlation between metrics A and B.
        n: Number of observations (models), at least 4.

    Returns:
        t, df and the two-sided p-value.

    Raises:
        ValueError: n < 4, a correlation outside [-1, 1], or an impossible (non positive semi-definite)
            correlation matrix.
    """
    if n < 4:
        raise ValueError(f"Williams' test needs n >= 4, got {n}")
    for name, r in (("r12", r12), ("r13", r13), ("r23", r23)):
        if not -1.0 <= r <= 1.0:
            raise ValueError(f"{name} must lie in [-1, 1], got {r}")
    det = 1.0 - r12**2 - r13**2 - r23**2 + 2.0 * r12 * r13 * r23
    if det < -1e-12:
        raise ValueError(f"r12={r12}, r13={r13}, r23={r23} cannot come from one data set (|R| = {det:.3g} < 0)")
    det = max(det, 0.0)
    rbar = (r12 + r13) / 2.0
    denom = 2.0 * (n - 1) / (n - 3) * det + rbar**2 * (1.0 - r23) ** 3
    df = n - 3
    if denom <= 0.0:
        # Metrics A and B identical (r23 = 1, so r12 = r13): no difference to test.
        return WilliamsResult(0.0 if r12 == r13 else math.copysign(math.inf, r12 - r13), df, 1.0 if r12 == r13 else 0.0)
    t = (r12 - r13) * math.sqrt((n - 1) * (1.0 + r23) / denom)
    p = float(2.0 * stats.t.sf(abs(t), df))
    return WilliamsResult(float(t), df, p)


def compare_correlations(
    metric_a: Any,
    metric_b: Any,
    outcome: Any,
    *,
    names: tuple[str, str, str] = ("A", "B", "outcome"),
    method: Method = "pearson",
    n_resamples: int = 2000,
    confidence_level: float = 0.95,
    seed: int = 0,
    warn: bool = True,
) -> ComparisonResult:
    """Is metric A more predictive of the outcome than metric B (in |r|)?

    Models where A, B or the outcome is NaN are dropped. Each metric is sign-aligned with the outcome
    (multiplied by the sign of its r), so the comparison is of |r_A| with |r_B| and r_ab is the correlation
    of the aligned metrics. Williams' test (:func:`williams_test`) is run for Pearson; for the rank methods
    t and p are NaN and only the bootstrap CI is given. The CI is the percentile interval of
    ``s_A r_A* - s_B r_B*`` over paired resamples (the same models drawn for both), s the full-sample signs.

    Args:
        metric_a: Values of metric A, (n,).
        metric_b: Values of metric B, (n,).
        outcome: Outcome values, (n,).
        names: Names of A, B and the outcome, stored in the result.
        method: Correlation method.
        n_resamples: Bootstrap resamples; 0 skips the CI.
        confidence_level: Coverage of the CI.
        seed: Bootstrap seed.
        warn: Emit :class:`UndefinedCorrelationWarning` when undefined.

    Returns:
        The comparison; NaN fields when either correlation is undefined.

    Raises:
        ValueError: Mismatched shapes or an unknown method.
    """
    a = np.asarray(metric_a, dtype=np.float64)
    b = np.asarray(metric_b, dtype=np.float64)
    y = np.asarray(outcome, dtype=np.float64)
    if not (a.shape == b.shape == y.shape) or a.ndim != 1:
        raise ValueError(f"expected three vectors of one shape (n,), got {a.shape}, {b.shape}, {y.shape}")
    if method not in METHODS:
        raise ValueError(f"unknown correlation method {method!r} (known: {', '.join(METHODS)})")
    ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(y)
    a, b, y = a[ok], b[ok], y[ok]
    n = int(y.size)
    name_a, name_b, name_y = names
    nan = math.nan
    if n < 4 or _is_constant(a) or _is_constant(b) or _is_constant(y):
        if warn:
            warnings.warn(
                f"comparison of {name_a!r} and {name_b!r} on {name_y!r} is undefined "
                f"(n={n} or a constant input); returning NaN",
                UndefinedCorrelationWarning,
                stacklevel=2,
            )
        return ComparisonResult(
            name_a,
            name_b,
            name_y,
            method,
            nan,
            nan,
            nan,
            nan,
            nan,
            n - 3,
            nan,
            nan,
            nan,
            n,
            0,
            confidence_level,
        )
    r_a, _ = _scipy_correlation(a, y, method)
    r_b, _ = _scipy_correlation(b, y, method)
    s_a = 1.0 if r_a >= 0 else -1.0
    s_b = 1.0 if r_b >= 0 else -1.0
    r_ab, _ = _scipy_correlation(s_a * a, s_b * b, method)
    t = p = nan
    if method == "pearson":
        res = williams_test(abs(r_a), abs(r_b), float(np.clip(r_ab, -1.0, 1.0)), n)
        t, p = res.t, res.pvalue
    lo = hi = nan
    n_boot = 0
    if n_resamples > 0:
        w = resample_counts(n, n_resamples, seed)
        diff = s_a * bootstrap_statistic(a, y, method, w) - s_b * bootstrap_statistic(b, y, method, w)
        lo, hi, n_boot = _percentile_ci(diff, confidence_level)
    return ComparisonResult(
        name_a,
        name_b,
        name_y,
        method,
        abs(r_a),
        abs(r_b),
        abs(r_a) - abs(r_b),
        r_ab,
        t,
        n - 3,
        p,
        lo,
        hi,
        n,
        n_boot,
        confidence_level,
    )


# --- leave-one-model-out prediction -------------------------------------------------------------------------


def loo_prediction_error(x: Any, y: Any, *, metric: str = "metric", outcome: str = "outcome") -> PredictionResult:
    """Leave-one-model-out error of the least-squares line ``y ~ intercept + slope * x``.

    For every model i the line is fitted on the other n - 1 models (closed form on leave-one-out sums,
    all i at once) and evaluated at x_i. The baseline predicts the mean y of the other models. A fold whose
    remaining x are constant falls back to the baseline prediction.

    Args:
        x: Metric values, (n,); NaN pairs dropped.
        y: Outcome values, (n,).
        metric: Name stored in the result.
        outcome: Name stored in the result.

    Returns:
        RMSE and MAE of the line and of the baseline, and the all-models fit; NaN when n < 3.

    Raises:
        ValueError: Mismatched shapes.
    """
    xs, ys, _ = _finite_pair(x, y)
    n = int(xs.size)
    nan = math.nan
    if n < 3:
        return PredictionResult(metric, outcome, nan, nan, nan, nan, nan, nan, n)
    # Centre first: the fits are invariant to it and the leave-one-out sums lose less precision.
    x0, y0 = xs.mean(), ys.mean()
    xc, yc = xs - x0, ys - y0
    m = n - 1
    sx = xc.sum() - xc
    sy = yc.sum() - yc
    sxx = (xc * xc).sum() - xc * xc
    sxy = (xc * yc).sum() - xc * yc
    mean_x, mean_y = sx / m, sy / m
    var_x = sxx - m * mean_x**2
    cov = sxy - m * mean_x * mean_y
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(var_x > 1e-12 * max(float((xc * xc).sum()), 1e-300), cov / var_x, 0.0)
    pred = mean_y + slope * (xc - mean_x)
    err = yc - pred
    err0 = yc - mean_y
    full_var = float((xc * xc).sum())
    full_slope = float((xc * yc).sum() / full_var) if full_var > 0 else 0.0
    return PredictionResult(
        metric,
        outcome,
        float(np.sqrt(np.mean(err**2))),
        float(np.mean(np.abs(err))),
        float(np.sqrt(np.mean(err0**2))),
        float(np.mean(np.abs(err0))),
        full_slope,
        float(y0 - full_slope * x0),
        n,
    )


# --- route level --------------------------------------------------------------------------------------------


def route_correlations(routes: RouteTable, cfg: CorrelateConfig | None = None) -> list[CorrelationResult]:
    """Correlations over all (model, route) pairs; the bootstrap resamples whole models.

    Args:
        routes: One row per (model, route).
        cfg: Methods, outcomes, resamples, seed, level.

    Returns:
        Results with ``level="route"``, ``n`` = number of pairs used.
    """
    cfg = cfg or CorrelateConfig()
    out = []
    for metric, x in routes.offline.items():
        for outcome in _present_outcomes(routes.online, cfg):
            for method in cfg.methods:
                out.append(
                    correlation(
                        x,
                        routes.online[outcome],
                        method,  # type: ignore[arg-type]
                        metric=metric,
                        outcome=outcome,
                        n_resamples=cfg.n_resamples,
                        confidence_level=cfg.confidence_level,
                        seed=cfg.seed,
                        clusters=routes.models,
                        warn=False,
                    )
                )
    _warn_undefined(out, "route-level ")
    return out


def _pivot(routes: RouteTable, values: NDArrayFloat) -> NDArrayFloat:
    """(n_routes, n_models) matrix of one column, NaN where a pair is missing."""
    _, mi = np.unique(np.array(routes.models, dtype=object), return_inverse=True)
    _, ri = np.unique(np.array(routes.routes, dtype=object), return_inverse=True)
    mat = np.full((int(ri.max()) + 1, int(mi.max()) + 1), np.nan)
    mat[ri, mi] = values
    return mat


def rowwise_kendall(x: NDArrayFloat, y: NDArrayFloat, min_items: int = 3) -> NDArrayFloat:
    """Kendall tau-b of each row of x against the same row of y, ignoring NaN cells.

    Args:
        x: (R, M) values; NaN marks a missing item.
        y: (R, M) values.
        min_items: Rows with fewer items finite in both get NaN.

    Returns:
        (R,) tau-b; NaN for rows with too few items or a constant variable.
    """
    ok = np.isfinite(x) & np.isfinite(y)
    xz = np.where(ok, x, 0.0)
    yz = np.where(ok, y, 0.0)
    pair_ok = ok[:, :, None] & ok[:, None, :]
    sx = np.sign(xz[:, :, None] - xz[:, None, :]) * pair_ok
    sy = np.sign(yz[:, :, None] - yz[:, None, :]) * pair_ok
    num = (sx * sy).sum(axis=(1, 2))
    den = np.abs(sx).sum(axis=(1, 2)) * np.abs(sy).sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = np.where((den > 0) & (ok.sum(axis=1) >= min_items), num / np.sqrt(den), np.nan)
    return tau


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
                out.append(RouteAgreementResult(metric, outcome, math.nan, math.nan, math.nan, 0, cfg.confidence_level))
                continue
            lo = hi = math.nan
            if cfg.n_resamples > 0:
                w = resample_counts(tau.size, cfg.n_resamples, cfg.seed)
                lo, hi, _ = _percentile_ci(w @ tau / tau.size, cfg.confidence_level)
            out.append(
                RouteAgreementResult(metric, outcome, float(tau.mean()), lo, hi, int(tau.size), cfg.confidence_level)
            )
    return out


# --- the whole study ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyResult:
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


def _comparison_pairs(study: StudyResult, table: ModelTable, cfg: CorrelateConfig) -> list[tuple[str, str, str]]:
    """(A, B, outcome): the configured pairs, plus the best metric of each outcome against every other."""
    pairs: list[tuple[str, str, str]] = []
    for outcome in _present_outcomes(table.online, cfg):
        for a, b in cfg.comparisons:
            if a in table.offline and b in table.offline:
                pairs.append((a, b, outcome))
        # Distance-bin variants are left out of the automatic pairs: they are breakdowns, not candidates.
        ranked = [r for r in study.ranking(outcome) if distance_bin(r.metric) is None]
        if ranked:
            best = ranked[0].metric
            pairs.extend((best, r.metric, outcome) for r in ranked[1:])
    return list(dict.fromkeys(pairs))


def run_study(table: ModelTable, cfg: CorrelateConfig | None = None, routes: RouteTable | None = None) -> StudyResult:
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
    draft = StudyResult(correlations, (), (), primary_method=cfg.primary_method)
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
        route_corr = tuple(route_correlations(routes, cfg))
        agreement = tuple(within_route_agreement(routes, cfg))
    return StudyResult(correlations, comparisons, predictions, route_corr, agreement, cfg.primary_method)


def fisher_z_interval(r: float, n: int, confidence_level: float = 0.95) -> tuple[float, float]:
    """The classical Fisher-z confidence interval of a Pearson r (for docs and sanity checks).

    ``z = atanh(r)``, ``se = 1 / sqrt(n - 3)``, interval ``tanh(z -/+ q * se)`` with q the normal quantile.

    Args:
        r: Sample correlation in (-1, 1).
        n: Sample size, at least 4.
        confidence_level: Coverage.

    Returns:
        (low, high).

    Raises:
        ValueError: n < 4 or |r| >= 1.
    """
    if n < 4 or not -1.0 < r < 1.0:
        raise ValueError(f"Fisher-z needs n >= 4 and |r| < 1, got n={n}, r={r}")
    q = float(stats.norm.ppf(0.5 + confidence_level / 2.0))
    z = math.atanh(r)
    se = 1.0 / math.sqrt(n - 3)
    return math.tanh(z - q * se), math.tanh(z + q * se)


__all__ = [
    "LOWER_IS_BETTER",
    "METHODS",
    "OUTCOMES",
    "ComparisonResult",
    "CorrelationResult",
    "ExcludedEpisode",
    "ModelTable",
    "PredictionResult",
    "RouteAgreementResult",
    "RouteTable",
    "StudyResult",
    "UndefinedCorrelationWarning",
    "WilliamsResult",
    "aggregate_models",
    "base_metric",
    "bootstrap_statistic",
    "class_of",
    "compare_correlations",
    "correlate_table",
    "correlation",
    "distance_bin",
    "fisher_z_interval",
    "loo_prediction_error",
    "lower_is_better",
    "metric_family",
    "resample_counts",
    "rowwise_kendall",
    "route_correlations",
    "run_study",
    "to_rows",
    "williams_test",
    "within_route_agreement",
]
