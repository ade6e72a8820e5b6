"""Correlation statistics: one correlation with its bootstrap CI, Williams' test, metric comparisons and
leave-one-out prediction (pure numpy/scipy).

The study's protocol (Schreier et al., ICCV 2023 workshops, Sec. 4) correlates each offline metric with each
online outcome over the models; this module computes one such correlation and the numbers the paper leaves
out:

* **Three coefficients.** Pearson, Spearman and Kendall (tau-b), with their scipy.stats p-values
  (``pearsonr``, ``spearmanr``, ``kendalltau``; two-sided). ``r`` keeps its sign; ``abs_r = |r|`` is what
  Table 1 shows. TP errors and ADE/FDE are lower-is-better, so when they predict DS their r is negative,
  and #collisions is lower-is-better too; |r| makes them comparable.
* **Bootstrap confidence intervals**, percentile method, resampling *models* with replacement (the model is
  the unit of observation); the kernels are in :mod:`loopgap.pipeline.stats.bootstrap`. ``n_boot`` in every
  result says how many resamples were valid (a resample where the metric or outcome is constant has no
  correlation; with very few models or heavily tied outcomes such as integer collision counts that happens).
* **Comparing two metrics** that share the outcome: Williams' t-test for dependent correlations (Steiger
  1980, Psychological Bulletin 87(2), eq. 3), df = n - 3, two-sided, plus a paired bootstrap CI of the
  difference in |r|. Both compare the *sign-aligned* correlations: each metric is multiplied by the sign of
  its full-sample r with the outcome, so that |r_A| - |r_B| is compared, which is what Table 1 ranks.
* **Leave-one-model-out prediction error** of a least-squares line outcome ~ a + b * metric: RMSE and MAE,
  beside the same errors of the mean-only model (no metric), so a metric's value is its error reduction.
* **Route level.** With ``clusters`` (the model of each (model, route) pair) whole models are resampled;
  the p-values there treat pairs as independent and are optimistic, the bootstrap CI is the honest one.
  :func:`rowwise_kendall` gives the within-route rank agreement.

NaN handling: an item whose metric or outcome is NaN (not finite) is dropped *for that pair only*; ``n`` in
each result is the number used. Fewer than 3, or a constant metric or outcome, make the correlation
undefined: the result has NaN r, p and CI, and :class:`UndefinedCorrelationWarning` is emitted
(scikit-learn's convention for undefined metrics).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.pipeline.stats.bootstrap import METHODS, Method, bootstrap_statistic, percentile_ci, resample_counts
from loopgap.pipeline.stats.results import (
    ComparisonResult,
    CorrelationResult,
    Level,
    PredictionResult,
    UndefinedCorrelationWarning,
    WilliamsResult,
)

__all__ = [
    "compare_correlations",
    "correlation",
    "fisher_z_interval",
    "loo_prediction_error",
    "rowwise_kendall",
    "warn_undefined",
    "williams_test",
]


def _scipy_stats() -> Any:
    """scipy.stats, imported on first use: it is 0.6 s of every command's start otherwise (a scheduled
    recompute with nothing to do imports this module to plan, and never correlates)."""
    from scipy import stats

    return stats


def _scipy_correlation(x: NDArrayFloat, y: NDArrayFloat, method: Method) -> tuple[float, float]:
    """(statistic, two-sided p-value) from scipy.stats."""
    if method == "pearson":
        res = _scipy_stats().pearsonr(x, y)
    elif method == "spearman":
        res = _scipy_stats().spearmanr(x, y)
    elif method == "kendall":
        res = _scipy_stats().kendalltau(x, y)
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
        return CorrelationResult(metric=metric, outcome=outcome, method=method, r=nan, abs_r=nan, pvalue=nan,
                                 ci_low=nan, ci_high=nan, n=n, n_boot=0, level=level,
                                 confidence_level=confidence_level)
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
        lo, hi, n_boot = percentile_ci(boot, confidence_level)
    return CorrelationResult(metric=metric, outcome=outcome, method=method, r=r, abs_r=abs(r), pvalue=p, ci_low=lo,
                             ci_high=hi, n=n, n_boot=n_boot, level=level, confidence_level=confidence_level)


def warn_undefined(results: Sequence[CorrelationResult], level: str = "") -> None:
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
        same = r12 == r13
        return WilliamsResult(t=0.0 if same else math.copysign(math.inf, r12 - r13), df=df, pvalue=1.0 if same else 0.0)
    t = (r12 - r13) * math.sqrt((n - 1) * (1.0 + r23) / denom)
    p = float(2.0 * _scipy_stats().t.sf(abs(t), df))
    return WilliamsResult(t=float(t), df=df, pvalue=p)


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
            metric_a=name_a, metric_b=name_b, outcome=name_y, method=method, abs_r_a=nan, abs_r_b=nan,
            diff_abs_r=nan, r_ab=nan, t=nan, df=n - 3, pvalue=nan, ci_low=nan, ci_high=nan, n=n, n_boot=0,
            confidence_level=confidence_level,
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
        lo, hi, n_boot = percentile_ci(diff, confidence_level)
    return ComparisonResult(
        metric_a=name_a, metric_b=name_b, outcome=name_y, method=method, abs_r_a=abs(r_a), abs_r_b=abs(r_b),
        diff_abs_r=abs(r_a) - abs(r_b), r_ab=r_ab, t=t, df=n - 3, pvalue=p, ci_low=lo, ci_high=hi, n=n,
        n_boot=n_boot, confidence_level=confidence_level,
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
        return PredictionResult(metric=metric, outcome=outcome, rmse=nan, mae=nan, rmse_baseline=nan,
                                mae_baseline=nan, slope=nan, intercept=nan, n=n)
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
        metric=metric,
        outcome=outcome,
        rmse=float(np.sqrt(np.mean(err**2))),
        mae=float(np.mean(np.abs(err))),
        rmse_baseline=float(np.sqrt(np.mean(err0**2))),
        mae_baseline=float(np.mean(np.abs(err0))),
        slope=full_slope,
        intercept=float(y0 - full_slope * x0),
        n=n,
    )


# --- rank agreement and the classical interval ----------------------------------------------------------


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
    q = float(_scipy_stats().norm.ppf(0.5 + confidence_level / 2.0))
    z = math.atanh(r)
    se = 1.0 / math.sqrt(n - 3)
    return math.tanh(z - q * se), math.tanh(z + q * se)
