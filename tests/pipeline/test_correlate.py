"""Tests of loopgap.pipeline.stats and loopgap.pipeline.correlations: scipy as the oracle, a hand-worked
Williams' test, properties."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats

from loopgap.config import CorrelateConfig
from loopgap.pipeline.correlations import ModelTable, RouteTable, correlate_table, run_study, within_route_agreement
from loopgap.pipeline.metrics.names import metric_family, parse_column
from loopgap.pipeline.stats import (
    METHODS,
    UndefinedCorrelationWarning,
    bootstrap_statistic,
    compare_correlations,
    correlation,
    fisher_z_interval,
    loo_prediction_error,
    resample_counts,
    rowwise_kendall,
    to_rows,
    williams_test,
)

SCIPY = {"pearson": stats.pearsonr, "spearman": stats.spearmanr, "kendall": stats.kendalltau}


def _study_vectors(seed: int = 7, n: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DS and two metrics that predict it with different noise (A better than B)."""
    rng = np.random.default_rng(seed)
    ds = rng.uniform(20.0, 80.0, n)
    a = 0.01 * ds + rng.normal(0.0, 0.08, n)
    b = 0.01 * ds + rng.normal(0.0, 0.2, n)
    return ds, a, b


# --- names --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "family"),
    [
        ("AP", "detection"),
        ("AOS", "detection"),
        ("NDS", "detection"),
        ("NDS-noATE", "detection"),
        ("NDS-noTP", "detection"),
        ("ATE", "detection"),
        ("AP@0-20m", "detection"),
        ("ID-AP", "inverse-distance"),
        ("ID-NDS", "inverse-distance"),
        ("ID-AP@20-40m", "inverse-distance"),
        ("ADE", "planner"),
        ("FDE", "planner"),
        ("FDE@0-20m", "planner"),
    ],
)
def test_metric_family(name: str, family: str) -> None:
    assert metric_family(name) == family


def test_name_helpers() -> None:
    def lower_is_better(name: str) -> bool:
        return parse_column(name).spec.lower_is_better

    assert parse_column("AP@0-20m").metric == "AP"
    assert parse_column("AP@0-20m").distance_bin == "0-20m"
    assert parse_column("NDS").distance_bin == "all"
    assert lower_is_better("ATE")
    assert lower_is_better("ID-ATE@0-20m")
    assert lower_is_better("FDE")
    assert lower_is_better("collisions")
    assert not lower_is_better("AP")
    assert not lower_is_better("NDS-noATE")
    assert not lower_is_better("ID-NDS")
    # Per-class names as the metrics stage writes them: AP[car], ATE[car]@0-20m.
    assert lower_is_better("ATE[car]@0-20m")
    assert not lower_is_better("AP[pedestrian]")
    assert parse_column("ATE[car]@0-20m").class_name == "car"
    assert parse_column("AP@0-20m").class_name == "all"
    assert metric_family("ID-nuScenes-AP") == "inverse-distance"


# --- equal to scipy -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_correlation_equals_scipy(method: str) -> None:
    ds, a, _ = _study_vectors()
    res = correlation(a, ds, method, n_resamples=200)  # type: ignore[arg-type]
    ref = SCIPY[method](a, ds)
    assert res.r == pytest.approx(ref.statistic, abs=1e-15)
    assert res.pvalue == pytest.approx(ref.pvalue, rel=1e-12)
    assert res.abs_r == abs(res.r)
    assert res.n == 16
    assert res.ci_low <= res.r <= res.ci_high


@pytest.mark.parametrize("method", METHODS)
def test_negative_correlation_abs_ci(method: str) -> None:
    ds, a, _ = _study_vectors()
    res = correlation(-a, ds, method, n_resamples=300)  # type: ignore[arg-type]
    assert res.r < 0
    assert res.abs_r == -res.r
    # |r|-scale CI is the signed CI mirrored: it brackets |r|.
    assert res.abs_ci_low == -res.ci_high
    assert res.abs_ci_high == -res.ci_low
    assert res.abs_ci_low <= res.abs_r <= res.abs_ci_high


@pytest.mark.parametrize("method", METHODS)
def test_bootstrap_batch_equals_scipy_on_expanded_resamples(method: str) -> None:
    # Integer weights must give exactly what scipy gives on the resample written out, ties included
    # (a resample repeats models, so both variables have ties; DS is rounded to add more).
    ds, a, _ = _study_vectors()
    ds = np.round(ds, -1)
    w = resample_counts(16, 12, seed=3)
    got = bootstrap_statistic(a, ds, method, w)  # type: ignore[arg-type]
    for b in range(w.shape[0]):
        idx = np.repeat(np.arange(16), w[b].astype(int))
        assert got[b] == pytest.approx(SCIPY[method](a[idx], ds[idx]).statistic, abs=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_cluster_bootstrap_equals_scipy_on_expanded_resamples(method: str) -> None:
    # Route level: 4 models (clusters) x 3 routes; a resample draws whole models, so the expanded sample
    # repeats all three routes of a model as often as the model was drawn.
    rng = np.random.default_rng(8)
    clusters = np.repeat(np.arange(4), 3)
    x = rng.normal(size=12)
    y = np.round(x + rng.normal(size=12), 0)  # ties in y
    w = resample_counts(4, 15, seed=2)
    got = bootstrap_statistic(x, y, method, w, clusters)  # type: ignore[arg-type]
    for b in range(w.shape[0]):
        idx = np.concatenate([np.tile(np.flatnonzero(clusters == c), int(w[b, c])) for c in range(4)])
        if np.all(x[idx] == x[idx][0]) or np.all(y[idx] == y[idx][0]):
            assert np.isnan(got[b])
        else:
            assert got[b] == pytest.approx(SCIPY[method](x[idx], y[idx]).statistic, abs=1e-12)


def test_resample_counts_shape_and_seed() -> None:
    w = resample_counts(16, 500, seed=0)
    assert w.shape == (500, 16)
    np.testing.assert_array_equal(w.sum(axis=1), 16.0)
    np.testing.assert_array_equal(w, resample_counts(16, 500, seed=0))
    assert not np.array_equal(w, resample_counts(16, 500, seed=1))


def test_bootstrap_reproducible_with_seed() -> None:
    ds, a, b = _study_vectors()
    r1 = correlation(a, ds, "spearman", n_resamples=500, seed=11)
    r2 = correlation(a, ds, "spearman", n_resamples=500, seed=11)
    r3 = correlation(a, ds, "spearman", n_resamples=500, seed=12)
    assert r1 == r2
    assert (r1.ci_low, r1.ci_high) != (r3.ci_low, r3.ci_high)
    c1 = compare_correlations(a, b, ds, n_resamples=500, seed=5)
    c2 = compare_correlations(a, b, ds, n_resamples=500, seed=5)
    assert c1 == c2


def test_bootstrap_ci_brackets_the_truth_roughly() -> None:
    # With a strong true correlation and n=200, the 95 % CI is narrow and close to the Fisher-z interval.
    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    y = 0.8 * x + 0.6 * rng.normal(size=200)
    res = correlation(x, y, "pearson", n_resamples=2000)
    lo, hi = fisher_z_interval(res.r, 200)
    assert res.ci_low == pytest.approx(lo, abs=0.03)
    assert res.ci_high == pytest.approx(hi, abs=0.03)


def test_degenerate_resamples_are_dropped_and_counted() -> None:
    # Three models, two of them tied in x: a resample that draws only the tied pair (or one model thrice)
    # has constant x. Those resamples are NaN and not counted in n_boot.
    x = np.array([1.0, 1.0, 2.0])
    y = np.array([1.0, 2.0, 3.0])
    w = resample_counts(3, 400, seed=0)
    boot = bootstrap_statistic(x, y, "pearson", w)
    constant_x = w[:, 2] == 0
    constant_x |= (w == 3).any(axis=1)
    assert np.isnan(boot[constant_x]).all()
    assert np.isfinite(boot[~constant_x]).all()
    res = correlation(x, y, "pearson", n_resamples=400, seed=0)
    assert res.n_boot == int((~constant_x).sum())
    assert 0 < res.n_boot < 400


def test_nan_models_are_dropped_per_pair() -> None:
    ds, a, _ = _study_vectors()
    a_nan = a.copy()
    a_nan[[2, 5]] = np.nan
    res = correlation(a_nan, ds, "pearson", n_resamples=0)
    keep = np.ones(16, bool)
    keep[[2, 5]] = False
    assert res.n == 14
    assert res.r == pytest.approx(stats.pearsonr(a[keep], ds[keep]).statistic, abs=1e-15)
    assert math.isnan(res.ci_low)
    assert res.n_boot == 0


def test_undefined_correlation_warns_and_returns_nan() -> None:
    with pytest.warns(UndefinedCorrelationWarning, match="constant"):
        res = correlation(np.ones(5), np.arange(5.0), "pearson")
    assert math.isnan(res.r)
    assert math.isnan(res.pvalue)
    assert math.isnan(res.ci_low)
    with pytest.warns(UndefinedCorrelationWarning, match="fewer than 3"):
        res = correlation([1.0, 2.0, np.nan], [1.0, 2.0, 3.0], "kendall")
    assert res.n == 2
    assert math.isnan(res.abs_r)


def test_batch_warns_once_for_undefined_correlations() -> None:
    # RC constant over the models (every route completed): 2 metrics x 3 methods undefined, one warning.
    ds, a, b = _study_vectors()
    table = ModelTable(
        models=tuple(f"m{i}" for i in range(16)),
        offline={"AP": a, "AOS": b},
        online={"DS": ds, "RC": np.full(16, 100.0)},
    )
    with pytest.warns(UndefinedCorrelationWarning) as record:
        res = correlate_table(table, CorrelateConfig(n_resamples=0))
    assert len(record) == 1
    assert "6 of 12 correlations are undefined" in str(record[0].message)
    assert str(record[0].message).endswith("are NaN: constant outcome RC")
    assert sum(math.isnan(r.r) for r in res) == 6


def test_bad_input_raises_value_error() -> None:
    with pytest.raises(ValueError, match="shape"):
        correlation(np.arange(4.0), np.arange(5.0))
    with pytest.raises(ValueError, match="unknown correlation method"):
        correlation(np.arange(4.0), np.arange(4.0), "cosine")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="confidence_level"):
        correlation(np.arange(4.0), np.arange(4.0), confidence_level=95.0)


# --- properties (hypothesis) --------------------------------------------------------------------------------

_values = arrays(np.float64, st.integers(4, 20), elements=st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False))


@pytest.mark.hypothesis
@settings(max_examples=40, deadline=None)
@given(data=st.data(), method=st.sampled_from(METHODS))
def test_properties_abs_r_order_sign(data: st.DataObject, method: str) -> None:
    x = data.draw(_values)
    y = data.draw(arrays(np.float64, x.shape, elements=st.floats(-1e3, 1e3, allow_nan=False)))
    if np.all(x == x[0]) or np.all(y == y[0]):
        with pytest.warns(UndefinedCorrelationWarning):
            correlation(x, y, method, n_resamples=50)  # type: ignore[arg-type]
        return
    res = correlation(x, y, method, n_resamples=50)  # type: ignore[arg-type]
    assert 0.0 <= res.abs_r <= 1.0
    assert -1.0 <= res.ci_low <= res.ci_high <= 1.0
    perm = data.draw(st.permutations(range(x.size)))
    shuffled = correlation(x[list(perm)], y[list(perm)], method, n_resamples=0)  # type: ignore[arg-type]
    assert shuffled.r == pytest.approx(res.r, abs=1e-9)
    flipped = correlation(-x, y, method, n_resamples=0)  # type: ignore[arg-type]
    assert flipped.r == pytest.approx(-res.r, abs=1e-9)
    assert flipped.abs_r == pytest.approx(res.abs_r, abs=1e-9)


@pytest.mark.hypothesis
@settings(max_examples=30, deadline=None)
@given(data=st.data(), method=st.sampled_from(METHODS))
def test_property_bootstrap_in_range_and_order_free(data: st.DataObject, method: str) -> None:
    x = data.draw(_values)
    y = data.draw(arrays(np.float64, x.shape, elements=st.floats(-1e3, 1e3, allow_nan=False)))
    w = resample_counts(x.size, 20, seed=0)
    boot = bootstrap_statistic(x, y, method, w)  # type: ignore[arg-type]
    finite = boot[np.isfinite(boot)]
    assert np.all((finite >= -1.0) & (finite <= 1.0))
    # Permuting items together with their weights changes nothing.
    perm = np.array(data.draw(st.permutations(range(x.size))))
    np.testing.assert_allclose(bootstrap_statistic(x[perm], y[perm], method, w[:, perm]), boot, atol=1e-9)  # type: ignore[arg-type]


# --- Williams' test -----------------------------------------------------------------------------------------


def test_williams_hand_worked_example() -> None:
    # Steiger (1980) eq. 3 with r12 = 0.85 (NDS vs DS), r13 = 0.80 (AP vs DS), r23 = 0.95 (NDS vs AP), n = 16:
    #   |R|   = 1 - 0.85^2 - 0.80^2 - 0.95^2 + 2 * 0.85 * 0.80 * 0.95
    #         = 1 - 0.7225 - 0.64 - 0.9025 + 1.292                        = 0.027
    #   rbar  = (0.85 + 0.80) / 2 = 0.825;  rbar^2 = 0.680625;  (1 - r23)^3 = 0.05^3 = 0.000125
    #   denom = 2 * (15 / 13) * 0.027 + 0.680625 * 0.000125
    #         = 0.0623077 + 0.0000851                                      = 0.0623928
    #   num   = (n - 1)(1 + r23) = 15 * 1.95                               = 29.25
    #   t     = (0.85 - 0.80) * sqrt(29.25 / 0.0623928) = 0.05 * sqrt(468.80) = 0.05 * 21.652 = 1.0826
    #   df    = 13; two-sided p = 2 * P(T_13 > 1.0826) ~= 0.30 (t tables: t_13 = 1.079 at one-sided 0.15).
    res = williams_test(0.85, 0.80, 0.95, 16)
    assert res.df == 13
    assert res.t == pytest.approx(1.0826, abs=5e-4)
    assert res.pvalue == pytest.approx(0.2987, abs=5e-4)
    assert res.pvalue == pytest.approx(2.0 * stats.t.sf(res.t, 13), rel=1e-12)


def test_williams_symmetry_and_edge_cases() -> None:
    fwd = williams_test(0.6, 0.3, 0.5, 30)
    back = williams_test(0.3, 0.6, 0.5, 30)
    assert back.t == pytest.approx(-fwd.t)
    assert back.pvalue == pytest.approx(fwd.pvalue)
    assert williams_test(0.5, 0.5, 0.4, 20).t == 0.0
    assert williams_test(0.5, 0.5, 0.4, 20).pvalue == pytest.approx(1.0)
    with pytest.raises(ValueError, match="n >= 4"):
        williams_test(0.5, 0.4, 0.3, 3)
    with pytest.raises(ValueError, match="cannot come from one data set"):
        williams_test(0.9, -0.9, 0.9, 20)


def test_compare_correlations_uses_sign_aligned_metrics() -> None:
    ds, a, b = _study_vectors()
    plain = compare_correlations(a, b, ds, names=("A", "B", "DS"), n_resamples=400)
    r_a = stats.pearsonr(a, ds).statistic
    r_b = stats.pearsonr(b, ds).statistic
    r_ab = stats.pearsonr(a, b).statistic
    expected = williams_test(r_a, r_b, r_ab, 16)
    assert plain.abs_r_a == pytest.approx(abs(r_a))
    assert plain.abs_r_b == pytest.approx(abs(r_b))
    assert plain.t == pytest.approx(expected.t)
    assert plain.pvalue == pytest.approx(expected.pvalue)
    assert plain.ci_low <= plain.diff_abs_r <= plain.ci_high
    # A lower-is-better metric (negated B) gives the same |r| comparison, test and CI.
    flipped = compare_correlations(a, -b, ds, names=("A", "B", "DS"), n_resamples=400)
    for f in ("abs_r_b", "diff_abs_r", "r_ab", "t", "pvalue", "ci_low", "ci_high"):
        assert getattr(flipped, f) == pytest.approx(getattr(plain, f), abs=1e-12), f


def test_compare_rank_method_has_no_williams() -> None:
    ds, a, b = _study_vectors()
    res = compare_correlations(a, b, ds, method="spearman", n_resamples=100)
    assert math.isnan(res.t)
    assert math.isnan(res.pvalue)
    assert res.abs_r_a == pytest.approx(abs(stats.spearmanr(a, ds).statistic))
    assert res.n_boot == 100


# --- leave one model out ------------------------------------------------------------------------------------


def test_loo_prediction_equals_explicit_loop() -> None:
    ds, a, _ = _study_vectors()
    errors, base = [], []
    for i in range(16):
        keep = np.arange(16) != i
        slope, intercept = np.polyfit(a[keep], ds[keep], 1)
        errors.append(ds[i] - (intercept + slope * a[i]))
        base.append(ds[i] - ds[keep].mean())
    errors_arr, base_arr = np.array(errors), np.array(base)
    res = loo_prediction_error(a, ds, metric="A", outcome="DS")
    assert res.rmse == pytest.approx(np.sqrt(np.mean(errors_arr**2)), rel=1e-9)
    assert res.mae == pytest.approx(np.mean(np.abs(errors_arr)), rel=1e-9)
    assert res.rmse_baseline == pytest.approx(np.sqrt(np.mean(base_arr**2)), rel=1e-12)
    assert res.mae_baseline == pytest.approx(np.mean(np.abs(base_arr)), rel=1e-12)
    slope, intercept = np.polyfit(a, ds, 1)
    assert res.slope == pytest.approx(slope)
    assert res.intercept == pytest.approx(intercept)
    assert 0.0 < res.rmse_skill < 1.0


def test_loo_hand_case_perfect_line() -> None:
    # y = 2x + 1 exactly: every leave-one-out line is the same line, so the error is 0.
    # Baseline for x = 0..3 (y = 1, 3, 5, 7), error y_i - mean(others):
    #   y_0: 1 - (3+5+7)/3 = -4;  y_1: 3 - 13/3 = -4/3;  y_2: 5 - 11/3 = +4/3;  y_3: 7 - 3 = +4
    #   MAE = (4 + 4/3 + 4/3 + 4) / 4 = 8/3.
    res = loo_prediction_error(np.arange(4.0), 2.0 * np.arange(4.0) + 1.0)
    assert res.rmse == pytest.approx(0.0, abs=1e-12)
    assert res.mae_baseline == pytest.approx(8.0 / 3.0)
    assert res.slope == pytest.approx(2.0)
    assert res.intercept == pytest.approx(1.0)


# --- tables, aggregation, study -----------------------------------------------------------------------------


def _route_table(n_models: int = 6, n_routes: int = 5, seed: int = 0) -> RouteTable:
    rng = np.random.default_rng(seed)
    quality = np.linspace(0.3, 0.9, n_models)
    models, routes, ap, ds, col = [], [], [], [], []
    for m in range(n_models):
        for r in range(n_routes):
            models.append(f"m{m}")
            routes.append(f"r{r}")
            ap.append(quality[m] + rng.normal(0, 0.05))
            ds.append(100 * quality[m] + rng.normal(0, 10))
            col.append(float(rng.poisson(5 * (1 - quality[m]))))
    return RouteTable(
        models=tuple(models),
        routes=tuple(routes),
        offline={"AP": np.array(ap), "ATE": 1.0 - np.array(ap)},
        online={"DS": np.array(ds), "collisions": np.array(col)},
    )


def _model_means(routes: RouteTable) -> ModelTable:
    """The study's per-model protocol on a route table (mean over routes, collisions summed), for these tests
    only: the pipeline computes it once, in the aggregate stage (tests/pipeline/test_aggregate.py)."""
    names = sorted(set(routes.models))
    of = np.array(routes.models)

    def reduce(v: np.ndarray, how: str) -> list[float]:
        return [float(getattr(np, how)(v[(of == m) & np.isfinite(v)])) for m in names]

    return ModelTable(
        models=tuple(names),
        offline={k: reduce(v, "mean") for k, v in routes.offline.items()},
        online={k: reduce(v, "sum" if k == "collisions" else "mean") for k, v in routes.online.items()},
    )


def test_table_validation() -> None:
    with pytest.raises(ValueError, match="unique"):
        ModelTable(models=("a", "a"), offline={}, online={})
    with pytest.raises(ValueError, match=r"offline\['AP'\]"):
        ModelTable(models=("a", "b"), offline={"AP": [1.0]}, online={})
    with pytest.raises(ValueError, match="once"):
        RouteTable(models=("a", "a"), routes=("r", "r"), offline={}, online={})


def test_route_correlations_are_pooled_with_cluster_bootstrap() -> None:
    rt = _route_table()
    cfg = CorrelateConfig(n_resamples=300, methods=("pearson", "kendall"))
    res = correlate_table(rt, cfg)
    assert {r.level for r in res} == {"route"}
    by = {(r.metric, r.outcome, r.method): r for r in res}
    ap_ds = by[("AP", "DS", "pearson")]
    assert ap_ds.n == 30
    assert ap_ds.r == pytest.approx(stats.pearsonr(rt.offline["AP"], rt.online["DS"]).statistic)
    assert by[("AP", "DS", "kendall")].r == pytest.approx(stats.kendalltau(rt.offline["AP"], rt.online["DS"]).statistic)
    assert ap_ds.ci_low < ap_ds.r < ap_ds.ci_high
    # Resampling 6 models (not 30 pairs) gives a wider interval than an i.i.d. pair bootstrap would.
    iid = correlation(rt.offline["AP"], rt.online["DS"], "pearson", n_resamples=300)
    assert (ap_ds.ci_high - ap_ds.ci_low) > (iid.ci_high - iid.ci_low)


def test_rowwise_kendall_equals_scipy_per_row() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5, 7))
    y = np.round(x + rng.normal(size=(5, 7)), 0)
    x[1, 3] = np.nan
    y[2, [0, 1, 2, 3, 4]] = np.nan
    tau = rowwise_kendall(x, y, min_items=3)
    for i in range(5):
        ok = np.isfinite(x[i]) & np.isfinite(y[i])
        if ok.sum() < 3:
            assert math.isnan(tau[i])
        else:
            assert tau[i] == pytest.approx(stats.kendalltau(x[i, ok], y[i, ok]).statistic, abs=1e-12)


def test_within_route_agreement() -> None:
    rt = _route_table()
    res = {(r.metric, r.outcome): r for r in within_route_agreement(rt, CorrelateConfig(n_resamples=200))}
    ap, ate = res[("AP", "DS")], res[("ATE", "DS")]
    assert ap.n_routes == 5
    assert ap.mean_tau > 0.0
    assert ate.mean_tau == pytest.approx(-ap.mean_tau)
    assert ap.ci_low <= ap.mean_tau <= ap.ci_high
    # By hand: the mean of the per-route scipy taus.
    x = np.array(rt.offline["AP"]).reshape(6, 5).T
    y = np.array(rt.online["DS"]).reshape(6, 5).T
    assert ap.mean_tau == pytest.approx(np.mean([stats.kendalltau(x[i], y[i]).statistic for i in range(5)]))


def test_run_study_and_rows() -> None:
    rt = _route_table(n_models=8)
    table = _model_means(rt)
    cfg = CorrelateConfig(n_resamples=200, comparisons=(("AP", "ATE"),))
    study = run_study(table, cfg, routes=rt)
    assert len(study.correlations) == 2 * 2 * 3
    got = study.get("AP", "DS")
    assert got is not None
    assert got.method == "pearson"
    assert got.r == pytest.approx(stats.pearsonr(table.offline["AP"], table.online["DS"]).statistic)
    assert study.get("AP", "DS", level="route") is not None
    assert study.comparison("AP", "ATE", "DS") is not None
    assert study.prediction("ATE", "collisions") is not None
    rows = to_rows(study.correlations)
    assert list(rows[0]) == [
        "metric", "outcome", "method", "r", "abs_r", "pvalue", "ci_low", "ci_high", "n", "n_boot", "level",
        "confidence_level", "abs_ci_low", "abs_ci_high", "family",
    ]  # fmt: skip
    assert {tuple(r) for r in rows} == {tuple(rows[0])}
    assert set(to_rows(study.comparisons)[0]) >= {"metric_a", "metric_b", "t", "pvalue", "ci_low", "ci_high"}
    assert "rmse_skill" in to_rows(study.predictions)[0]
    assert "abs_mean_tau" in to_rows(study.route_agreement)[0]
    assert table.to_rows()[0]["model"] == "m0"


def test_rows_become_arrow_tables() -> None:
    # The store integration writes these rows with pyarrow.Table.from_pylist: one type per column.
    rt = _route_table(n_models=6)
    study = run_study(_model_means(rt), CorrelateConfig(n_resamples=50), routes=rt)
    tables = {
        "correlations": pa.Table.from_pylist(to_rows(study.correlations + study.route_correlations)),
        "comparisons": pa.Table.from_pylist(to_rows(study.comparisons)),
        "predictions": pa.Table.from_pylist(to_rows(study.predictions)),
        "agreement": pa.Table.from_pylist(to_rows(study.route_agreement)),
    }
    corr = tables["correlations"].schema
    assert corr.field("r").type == pa.float64()
    assert corr.field("n").type == pa.int64()
    assert corr.field("metric").type == pa.string()
    assert tables["comparisons"].schema.field("df").type == pa.int64()
    assert all(t.num_rows > 0 for t in tables.values())


def test_correlate_table_respects_config() -> None:
    ds, a, b = _study_vectors()
    table = ModelTable(models=tuple(f"m{i}" for i in range(16)), offline={"AP": a, "AOS": b}, online={"DS": ds})
    res = correlate_table(table, CorrelateConfig(methods=("kendall",), primary_method="kendall", n_resamples=0))
    assert [(r.metric, r.outcome, r.method) for r in res] == [("AP", "DS", "kendall"), ("AOS", "DS", "kendall")]


def test_fisher_z_interval_worked_number() -> None:
    # docs/report.md: r = 0.85, n = 16: z = atanh(0.85) = 1.2562, se = 1/sqrt(13) = 0.27735,
    # z +- 1.95996 * 0.27735 = 1.25615 +- 0.54360 -> (0.71256, 1.79975) -> tanh -> (0.6123, 0.9468):
    # an interval 0.33 wide around |r| = 0.85.
    lo, hi = fisher_z_interval(0.85, 16)
    assert lo == pytest.approx(0.6123, abs=1e-4)
    assert hi == pytest.approx(0.9468, abs=1e-4)


def test_subnormal_spread_with_a_large_undrawn_value_does_not_overflow() -> None:
    """Regression (hypothesis): x = [0, 1, 2e-313, 2e-313] with the resample drawing only the tiny values
    divided the undrawn 1 by a subnormal spread and overflowed."""
    from loopgap.pipeline.stats.bootstrap import _row_unit_range

    d = np.array([[0.0, 1.0, 2.22507386e-313, 2.22507386e-313]])
    w = np.array([[0.0, 0.0, 1.0, 1.0]])
    out = _row_unit_range(d, w)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, [[0.0, 0.0, 1.0, 1.0]])
