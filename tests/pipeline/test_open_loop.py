"""Open-loop evaluation (issue 14): logs without outcomes get model_metrics, never correlations, and every
command says why.

Two stores of the conftest's study, written from the same seeds as the session's closed-loop study (so the
same frames): ``open`` has no outcome at all; ``mixed`` has outcomes for models 0-3, except model 3's route
2, and none for model 4. The oracles are computed here from ``episode_metrics`` and the ``outcome`` view
with numpy and scipy, not with the aggregate stage's code.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import scipy.stats
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.config import AppConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline import stages
from loopgap.pipeline.coverage import Coverage, episode_roles, exclusion_reason
from loopgap.pipeline.plan import MIN_MODELS
from loopgap.pipeline.runner import RecomputeReport, build_aggregates, build_study
from loopgap.pipeline.status import store_status
from loopgap.queries import run_named
from loopgap.store import open_store

#: The conftest's study (tests/pipeline/conftest.py; its module is not importable under --import-mode=importlib).
MODELS = ("m0@72h", "m1@72h", "m2@72h", "m3@72h", "m4@72h")
ROUTES = (0, 1, 2)
UNDEFINED = "ignore::loopgap.pipeline.stats.UndefinedCorrelationWarning"
#: (model index, route) pairs of the mixed store that have no outcome.
MIXED_WITHOUT = {(3, 2), *((4, r) for r in ROUTES)}


def _build(root: Path, write: Callable[..., None], without: set[tuple[int, int]], toml: Path) -> tuple[Path, str]:
    logs = root / "logs"
    for i, model in enumerate(MODELS):
        (logs / model).mkdir(parents=True)
        for route in ROUTES:
            write(logs / model / f"route{route:02d}_rep0.mcap", i, route, outcome=(i, route) not in without)
    store = root / "store"
    assert ingest_paths([logs], store, jobs=1).quarantined == 0
    res = CliRunner().invoke(cli, ["--config", str(toml), "recompute", "--store", str(store)])
    assert res.exit_code == 0, res.output
    return store, res.output


@pytest.fixture(scope="session")
def toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "loopgap.toml"
    # The conftest's pipeline_cfg, and one small figure format: the figures are not what these tests check.
    path.write_text("[correlate]\nn_resamples = 200\n[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n")
    return path


@pytest.fixture(scope="session")
def open_store_(tmp_path_factory: pytest.TempPathFactory, write_study_episode: Callable[..., None],
                toml: Path) -> tuple[Path, str]:
    """The open-loop store and what ``loopgap recompute`` printed for it (tests only read it)."""
    return _build(tmp_path_factory.mktemp("open_loop"), write_study_episode,
                  {(i, r) for i in range(len(MODELS)) for r in ROUTES}, toml)


@pytest.fixture(scope="session")
def mixed_store(tmp_path_factory: pytest.TempPathFactory, write_study_episode: Callable[..., None],
                toml: Path) -> tuple[Path, str]:
    return _build(tmp_path_factory.mktemp("mixed"), write_study_episode, MIXED_WITHOUT, toml)


def _frame(store: Path, table: str) -> pl.DataFrame:
    return open_store(store).table(table).collect()


def _route_means(rows: pl.DataFrame, keep: set[tuple[str, int]] | None = None) -> dict[tuple[str, ...], float]:
    """Oracle: per (model, metric, class, bin), the mean over routes of the per-route mean over repetitions,
    nulls skipped, with numpy; only the (model, route) pairs in ``keep`` when it is given."""
    acc: dict[tuple[str, ...], dict[int, list[float]]] = {}
    for model, route, metric, cls, dbin, value in rows.select(
            "model", "route_id", "metric", "class", "distance_bin", "value").iter_rows():
        if keep is not None and (model, route) not in keep:
            continue
        acc.setdefault((model, metric, cls, dbin), {}).setdefault(route, [])
        if value is not None:
            acc[(model, metric, cls, dbin)][route].append(value)
    out = {}
    for key, per_route in acc.items():
        means = [float(np.mean(v)) for v in per_route.values() if v]
        out[key] = float(np.mean(means)) if means else float("nan")
    return out


def _stored(mm: pl.DataFrame, aggregation: str) -> dict[tuple[str, ...], float]:
    sub = mm.filter(pl.col("aggregation") == aggregation)
    return {(m, me, c, b): (np.nan if v is None else v) for m, me, c, b, v in
            sub.select("model", "metric", "class", "distance_bin", "value").iter_rows()}


# --- the open-loop store ------------------------------------------------------------------------------------


def test_open_loop_model_metrics_are_the_means_of_episode_metrics(open_store_: tuple[Path, str]) -> None:
    store, _ = open_store_
    mm = _frame(store, "model_metrics")
    want = _route_means(_frame(store, "episode_metrics"))
    got = _stored(mm, "route_mean")
    assert got.keys() == want.keys() and len(want) > 500
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15, nan_ok=True), key
    assert set(mm["aggregation"]) == {"route_mean", "pooled"}, "no outcome rows without outcomes"
    assert set(mm["model"]) == set(MODELS)
    assert (mm["n_routes"] == len(ROUTES)).all() and (mm["n_episodes"] == len(ROUTES)).all()
    assert open_store(store).row_counts()["correlations"] == 0


def test_open_loop_offline_values_equal_the_closed_loop_studys(
    open_store_: tuple[Path, str], recomputed: tuple[Path, RecomputeReport]
) -> None:
    # The same frames with and without an outcome: an outcome changes nothing offline, pooled values
    # included (which concatenate the matches, here in another episode order: equal to rounding).
    closed = _frame(recomputed[0], "model_metrics").filter(~pl.col("metric").is_in(["DS", "collisions", "RC", "IS"]))
    opened = _frame(open_store_[0], "model_metrics")
    for aggregation in ("route_mean", "pooled"):
        want, got = _stored(closed, aggregation), _stored(opened, aggregation)
        assert got.keys() == want.keys(), aggregation
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15, nan_ok=True), (aggregation, key)


def test_open_loop_status_recompute_and_query_say_why(open_store_: tuple[Path, str], toml: Path) -> None:
    store, recompute_out = open_store_
    assert "5 model(s) in model_metrics (15 episode(s)), 0 with outcomes" in recompute_out
    assert "note: no correlations: no episode has an outcome (open-loop evaluation)" in recompute_out
    res = CliRunner().invoke(cli, ["--config", str(toml), "status", "--store", str(store)])
    assert res.exit_code == 0, res.output
    assert ("offline metrics: 15 episode(s) of 5 model(s), in model_metrics; with outcomes: 0 episode(s) of 0 "
            "model(s)") in res.output
    assert ("no correlations: no episode has an outcome (open-loop evaluation); the offline metrics per model are "
            "in model_metrics") in res.output
    assert "up to date: 15 episode(s)" in res.output
    wide = run_named(store, "model_metrics_wide").to_pylist()
    nds = _stored(_frame(store, "model_metrics"), "route_mean")
    assert [r["model"] for r in wide] == list(MODELS)
    for row in wide:
        assert row["NDS"] == nds[(row["model"], "NDS", "all", "all")]
        assert row["DS"] is None and row["collisions"] is None and row["n_routes"] == len(ROUTES)


def test_open_loop_report_shows_the_offline_metrics(open_store_: tuple[Path, str], toml: Path,
                                                    tmp_path: Path) -> None:
    store, _ = open_store_
    res = CliRunner().invoke(cli, ["--config", str(toml), "report", "--store", str(store), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "no correlations: no episode has an outcome (open-loop evaluation)" in res.output
    assert "Offline metrics per model (mean over routes)" in res.output
    page = (tmp_path / "report.html").read_text()
    assert "None of the 15 episodes has an outcome (open-loop evaluation)" in page
    assert "<h2>No correlations</h2>" in page and "Table 1" not in page and "<h2>Figures</h2>" not in page
    assert not (tmp_path / "table1.csv").exists()
    rows = pl.read_csv(tmp_path / "model_metrics.csv")
    mm = _stored(_frame(store, "model_metrics"), "route_mean")
    assert rows["model"].to_list() == list(MODELS)
    for model, nds in rows.select("model", "NDS").iter_rows():
        assert nds == mm[(model, "NDS", "all", "all")]
    assert "DS" not in rows.columns, "no outcome column where no model has one"
    assert pl.read_csv(tmp_path / "excluded.csv").height == 15


def test_build_study_still_refuses_without_outcomes(open_store_: tuple[Path, str], pipeline_cfg: AppConfig) -> None:
    from loopgap.errors import StoreError

    with pytest.raises(StoreError, match="at least 3 models"):
        build_study(open_store_[0], pipeline_cfg)


# --- the mixed store ----------------------------------------------------------------------------------------


@pytest.mark.filterwarnings(UNDEFINED)
def test_mixed_store_correlates_only_the_models_with_outcomes(mixed_store: tuple[Path, str],
                                                              pipeline_cfg: AppConfig) -> None:
    store, out = mixed_store
    assert "5 model(s) in model_metrics (15 episode(s)), 4 with outcomes; 4 episode(s) excluded" in out
    eps = _frame(store, "episode_metrics")
    outcome = pl.DataFrame(open_store(store).sql("select model, route_id, driving_score from outcome"))
    with_outcome = {(m, r) for m, r in outcome.select("model", "route_id").iter_rows()}
    assert len(with_outcome) == 15 - len(MIXED_WITHOUT)
    # The correlations' points: the models with outcomes, each metric over the routes that have one.
    offline = _route_means(eps, with_outcome)
    models = sorted({m for m, _ in with_outcome})
    assert models == list(MODELS[:4])
    ds = outcome.group_by("model").agg(pl.col("driving_score").mean()).sort("model")
    assert ds["model"].to_list() == models
    corr = _frame(store, "correlations").filter(pl.col("level") == "model")
    for metric in ("NDS", "AP", "ADE"):
        x = np.array([offline[(m, metric, "all", "all")] for m in models])
        r, p = scipy.stats.pearsonr(x, ds["driving_score"].to_numpy())
        row = corr.filter((pl.col("metric") == metric) & (pl.col("outcome") == "DS") & (pl.col("method") == "pearson"))
        assert row["n"][0] == 4
        assert row["r"][0] == pytest.approx(r, abs=1e-12) and row["pvalue"][0] == pytest.approx(p, rel=1e-9)
    # model_metrics: every model's offline means over all its complete routes; outcomes only where they are.
    mm = _frame(store, "model_metrics")
    got, want = _stored(mm, "route_mean"), _route_means(eps)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15, nan_ok=True), key
    m3 = MODELS[3]
    assert got[(m3, "NDS", "all", "all")] != pytest.approx(offline[(m3, "NDS", "all", "all")], rel=1e-9), \
        "model 3's offline mean is over its 3 routes, its correlated value over the 2 with an outcome"
    ds_rows = mm.filter(pl.col("metric") == "DS")
    assert sorted(ds_rows["model"]) == models
    assert ds_rows.filter(pl.col("model") == m3)["n_routes"][0] == 2
    assert mm.filter((pl.col("model") == m3) & (pl.col("metric") == "NDS"))["n_routes"].unique().to_list() == [3]
    agg = build_aggregates(store, pipeline_cfg)
    assert agg.models.models == tuple(models) and agg.evaluated.models == MODELS
    assert agg.coverage == Coverage(episodes=15, with_metrics=15, evaluated=15, truncated=0, correlated=11,
                                    models=5, models_correlated=4)


@pytest.mark.filterwarnings(UNDEFINED)
def test_mixed_store_status_and_report_name_the_models_without_outcomes(mixed_store: tuple[Path, str],
                                                                        toml: Path, tmp_path: Path) -> None:
    store, _ = mixed_store
    res = CliRunner().invoke(cli, ["--config", str(toml), "status", "--store", str(store)])
    assert "with outcomes: 11 episode(s) of 4 model(s)" in res.output
    assert "correlations: over the 4 model(s) with outcomes; 1 model(s) without outcomes are in model_metrics only" \
        in res.output
    res = CliRunner().invoke(cli, ["--config", str(toml), "report", "--store", str(store), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "1 model(s) without outcomes have offline metrics only" in res.output
    page = (tmp_path / "report.html").read_text()
    assert f"1 model has offline metrics but no outcome ({MODELS[4]})" in page
    offline = pl.read_csv(tmp_path / "offline_models.csv")
    assert offline["model"].to_list() == list(MODELS)
    assert pl.read_csv(tmp_path / "models.csv")["model"].to_list() == list(MODELS[:4])


# --- the rule, on hand-made rows ----------------------------------------------------------------------------


@pytest.mark.parametrize(("status", "truncated", "has_outcome", "ds", "reason"), [
    ("ok", False, True, 80.0, ""),
    ("ok", False, True, None, "no outcome"),
    ("incomplete", True, False, None, "truncated log"),
    ("incomplete", True, False, 80.0, "truncated log"),
    ("incomplete", False, True, 80.0, "damaged summary"),
    ("incomplete", False, False, None, "no outcome"),
    ("incomplete", False, False, 80.0, "no /episode/outcome in its log"),
])
def test_exclusion_reason(status: str, truncated: bool, has_outcome: bool, ds: float | None, reason: str) -> None:
    assert exclusion_reason(status, truncated, has_outcome, ds) == reason


def test_truncated_episodes_leave_model_metrics_and_are_counted(recomputed: tuple[Path, RecomputeReport],
                                                               pipeline_cfg: AppConfig) -> None:
    store = recomputed[0]
    from loopgap.pipeline.plan import stage
    from loopgap.pipeline.runner import _store_inputs  # the stage's own inputs, to mark one episode truncated

    inputs: dict[str, Any] = _store_inputs(store, stage("aggregate").inputs, pipeline_cfg, {})
    episodes = inputs["episodes"]
    victim = episodes.filter((pl.col("model") == MODELS[1])
                             & (pl.col("route_id") == "RouteScenario_0"))["episode_id"][0]
    marked = episodes.with_columns(
        pl.when(pl.col("episode_id") == victim).then(True).otherwise(pl.col("truncated")).alias("truncated"),
        pl.when(pl.col("episode_id") == victim).then(pl.lit("incomplete")).otherwise(pl.col("status")).alias("status"))
    matches = {eid: stages.stored_matches(rows, pipeline_cfg.metrics) for eid, rows in inputs["matches"].items()}
    agg = stages.aggregate(episodes=marked, episode_rows=inputs["episode_metrics"], outcomes=inputs["outcomes"],
                           matches=matches, cfg=pipeline_cfg.metrics)
    keep = {(m, r) for m, r in episodes.filter(pl.col("episode_id") != victim).select("model", "route_id").iter_rows()}
    want = _route_means(inputs["episode_metrics"], keep)
    mm = pl.from_arrow(agg.model_metrics)
    assert isinstance(mm, pl.DataFrame)
    got = _stored(mm, "route_mean")
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15, nan_ok=True), key
    assert mm.filter((pl.col("model") == MODELS[1]) & (pl.col("metric") == "NDS"))["n_routes"].unique().to_list() \
        == [2]
    assert [(e.model, e.reason) for e in agg.excluded] == [(MODELS[1], "truncated log")]
    assert agg.coverage.truncated == 1 and agg.coverage.evaluated == 14
    assert "(1 truncated episode(s) left out)" in agg.coverage.lines(MIN_MODELS)[0]


def test_roles_keep_the_episodes_order_and_join_the_chosen_outcome() -> None:
    episodes = pl.DataFrame({
        "episode_id": ["e2", "e1", "e3"], "model": ["b", "a", "a"], "route_id": [0, 0, 1],
        "repetition": [0, 0, 0], "status": ["ok", "incomplete", "ok"], "truncated": [False, False, False],
        "has_outcome": [True, False, True]}, schema_overrides={"route_id": pl.Int32, "repetition": pl.Int32})
    outcomes = pl.DataFrame({"model": ["a", "b"], "route_id": [1, 0], "repetition": [0, 0],
                             "driving_score": [50.0, 70.0]},
                            schema_overrides={"route_id": pl.Int32, "repetition": pl.Int32})
    roles = episode_roles(episodes, outcomes)
    assert roles["episode_id"].to_list() == ["e2", "e1", "e3"]
    assert roles["driving_score"].to_list() == [70.0, None, 50.0]
    assert roles["correlated"].to_list() == [True, False, True]
    assert roles["complete"].to_list() == [True, True, True]


def test_coverage_lines() -> None:
    def cov(correlated: int, models_correlated: int) -> Coverage:
        return Coverage(episodes=16, with_metrics=15, evaluated=15, truncated=0, correlated=correlated, models=5,
                        models_correlated=models_correlated)

    assert cov(0, 0).open_loop and not cov(3, 1).open_loop
    assert cov(15, 5).lines(3)[1] == "correlations: over the 5 model(s) with outcomes"
    assert cov(6, 2).lines(3)[1] == ("no correlations: they need outcomes for at least 3 models, only 2 have any; "
                                     "the offline metrics per model are in model_metrics")
    assert Coverage(episodes=3, with_metrics=0, evaluated=0, truncated=0, correlated=0, models=0,
                    models_correlated=0).lines(3) == []


def test_status_of_a_store_without_metrics_has_no_coverage(study_store: Path, pipeline_cfg: AppConfig) -> None:
    assert store_status(study_store, pipeline_cfg).coverage is None  # ingested, not recomputed
