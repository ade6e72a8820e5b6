"""Bootstrap kernels: every resample of a correlation at once, as integer weights (pure numpy).

All ``B`` resamples of ``n`` items are drawn at once as an index array ``(B, n)`` from
``numpy.random.default_rng(seed)`` and turned into integer weights ``(B, n)``: how often each item (model)
was drawn. Every statistic is then computed on the whole batch. With integer weights the weighted Pearson,
the Spearman of weighted average ranks and the weighted tau-b equal exactly what scipy gives on the expanded
resample (tests/pipeline/stats check this). The same seed gives the same resamples for every metric, so the
resamples of two metrics over the same models are paired.

Clusters: at route level an item is a (model, route) pair and the bootstrap draws whole models, so the
weights are ``(B, C)`` over the C clusters and each item takes its cluster's weight.

A resample in which the metric or the outcome takes a single distinct value has no correlation: it is NaN
and left out of the percentiles (:func:`percentile_ci` counts the valid ones).
"""

from __future__ import annotations

import functools
import math
from typing import Literal, get_args

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = ["METHODS", "Method", "bootstrap_statistic", "percentile_ci", "resample_counts"]

Method = Literal["pearson", "spearman", "kendall"]
#: Every correlation method, in the order the report lists them.
METHODS: tuple[Method, ...] = get_args(Method)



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
    usable: NDArrayBool = ~mixed_drawn & (values_drawn == 1)
    return usable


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
    clipped: NDArrayFloat = np.clip(r, -1.0, 1.0)
    return clipped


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
        r: NDArrayFloat = np.clip(sxy / np.sqrt(sxx * syy), -1.0, 1.0)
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
    clipped: NDArrayFloat = np.clip(tau, -1.0, 1.0)
    return clipped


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


def percentile_ci(samples: NDArrayFloat, level: float) -> tuple[float, float, int]:
    """Percentile interval of the finite samples, and how many there were."""
    ok = samples[np.isfinite(samples)]
    if ok.size == 0:
        return math.nan, math.nan, 0
    alpha = 1.0 - level
    lo, hi = np.quantile(ok, [alpha / 2.0, 1.0 - alpha / 2.0])
    return float(lo), float(hi), int(ok.size)

