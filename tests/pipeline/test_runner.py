"""``recompute``: fills every derived table from the store, incrementally, and its numbers are right."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import scipy.stats
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.config import AppConfig, CorrelateConfig, MetricsConfig
from loopgap.errors import StoreError
from loopgap.ingest import ingest_paths
from loopgap.logs import read_log
from loopgap.pipeline import stages
from loopgap.pipeline.metrics import BoxSet, encode_classes, evaluate_episode
from loopgap.pipeline.runner import RecomputeReport, build_study, recompute
from loopgap.store import open_store

# One method on two outcomes with few resamples: these tests are about the stages, the plan and the CLI, and
# the correlations of the full configuration were most of each recompute's time (the shared `recomputed` study
# has them all, for the tests of the statistics; tests/pipeline/test_correlate.py checks them in depth).
CFG = AppConfig(correlate=CorrelateConfig(n_resamples=100, methods=("pearson",), outcomes=("DS", "collisions")))
#: ``CFG``'s [correlate] section (and a small report), for the CLI.
CFG_TOML = ("[correlate]\nn_resamples = 100\nmethods = ['pearson']\noutcomes = ['DS', 'collisions']\n"
            "[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n")
UNDEFINED = "ignore::loopgap.pipeline.stats.UndefinedCorrelationWarning"


def test_recompute_fills_episode_metrics_for_every_episode(recomputed: tuple[Path, RecomputeReport]) -> None:
    root, report = recomputed
    store = open_store(root)
    episodes = store.table("episodes").collect()
    rows = store.table("episode_metrics").collect()
    assert report.computed == episodes.height == 15
    assert set(rows["episode_id"]) == set(episodes["episode_id"])
    per_episode = rows.group_by("episode_id").len()["len"].unique().to_list()
    assert len(per_episode) == 1 and per_episode[0] > 100, "every episode gets the same full set of rows"
    for metric in ("AP", "AOS", "ID-AP", "NDS", "ATE", "ASE", "AOE", "AVE", "ID-NDS", "NDS-noTP", "ADE", "FDE"):
        assert metric in set(rows["metric"]), metric
    assert set(rows["distance_bin"]) == {"all", "0-20m", "20-40m", "40-50m"}
    assert report.models == 5 and report.correlations > 0 and report.excluded == 0


@pytest.mark.filterwarnings(UNDEFINED)  # at 40 m range the 40-50 m bin is empty, so constant
def test_second_run_is_a_no_op_and_config_change_recomputes(study_store: Path) -> None:
    recompute(study_store, CFG)
    again = recompute(study_store, CFG)
    assert again.computed == 0 and again.plan.up_to_date == 15
    other = dataclasses.replace(CFG, metrics=dataclasses.replace(CFG.metrics, max_range_m=40.0))
    changed = recompute(study_store, other)
    assert changed.computed == 15
    dry = recompute(study_store, CFG, dry_run=True)
    assert len(dry.plan.tasks) == 15 and dry.computed == 0


def test_episode_rows_equal_the_kernel_on_the_log_itself(recomputed: tuple[Path, RecomputeReport],
                                                         study_logs: Path) -> None:
    """The stage's Arrow plumbing loses nothing: same numbers as the kernel on arrays read from the MCAP."""
    study_store = recomputed[0]
    path = study_logs / "m2@72h" / "route01_rep0.mcap"
    box_keys = ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")

    def boxset(topic: str, scored: bool) -> BoxSet:
        msgs = [json.loads(m.data) for m in read_log(path, topics=[topic]).messages]
        col = {k: np.concatenate([np.asarray(d[k], dtype=float) for d in msgs]) for k in (*box_keys, "vx_mps",
                                                                                          "vy_mps")}
        frames = np.concatenate([np.full(len(d["x_m"]), d["frame_idx"]) for d in msgs])
        classes = encode_classes(sum((d["class"] for d in msgs), []), CFG.metrics)
        score = np.concatenate([d["score"] for d in msgs]) if scored else None
        return BoxSet.create(frames, classes, np.column_stack([col[k] for k in box_keys]),
                             np.column_stack([col["vx_mps"], col["vy_mps"]]), score)

    expected = evaluate_episode(boxset("/ground_truth/objects", False), boxset("/perception/detections", True),
                                cfg=CFG.metrics).as_dict()
    store = open_store(study_store)
    got = (store.table("episode_metrics")
           .filter((pl.col("model") == "m2@72h") & (pl.col("route_id") == "RouteScenario_1")).collect())
    assert got.height > 0
    for row in got.filter(~pl.col("metric").is_in(["ADE", "FDE"])).iter_rows(named=True):
        want = expected[(row["metric"], row["class"], row["distance_bin"])]
        if np.isnan(want):
            assert row["value"] is None
        else:
            assert row["value"] == pytest.approx(want, abs=1e-12), row


def test_ade_fde_from_the_logged_plans(recomputed: tuple[Path, RecomputeReport]) -> None:
    study_store = recomputed[0]
    store = open_store(study_store)
    rows = store.sql_polars("select model, metric, value from episode_metrics where metric in ('ADE', 'FDE') "
                            "and route_id = 'RouteScenario_0'")
    got = {(r["model"], r["metric"]): r["value"] for r in rows.iter_rows(named=True)}
    # The perception plan is the ground-truth plan shifted by noise * (k % 3) in x at every waypoint,
    # so ADE = FDE = noise * mean(k % 3 for k in 0..19) = noise * (7 * 0 + 7 * 1 + 6 * 2) / 20 = noise * 0.95.
    for i, model in enumerate(["m0@72h", "m1@72h", "m2@72h", "m3@72h", "m4@72h"]):
        noise = 0.05 + 0.25 * i
        assert got[(model, "ADE")] == pytest.approx(noise * 0.95)
        assert got[(model, "FDE")] == pytest.approx(noise * 0.95)


def test_model_metrics_follow_the_studys_protocol(recomputed: tuple[Path, RecomputeReport]) -> None:
    study_store = recomputed[0]
    store = open_store(study_store)
    mm = store.table("model_metrics").collect()
    outcomes = store.table("outcomes").collect()
    ds = mm.filter((pl.col("metric") == "DS") & (pl.col("aggregation") == "route_mean"))
    col = mm.filter(pl.col("metric") == "collisions")
    for model in ["m0@72h", "m3@72h"]:
        own = outcomes.filter(pl.col("model") == model)
        assert ds.filter(pl.col("model") == model)["value"][0] == pytest.approx(own["driving_score"].mean())
        assert col.filter(pl.col("model") == model)["value"][0] == own["collisions"].sum()
        assert col.filter(pl.col("model") == model)["aggregation"][0] == "route_sum"
    ep = store.table("episode_metrics").filter(
        (pl.col("metric") == "NDS") & (pl.col("class") == "all") & (pl.col("distance_bin") == "all")).collect()
    nds = mm.filter((pl.col("metric") == "NDS") & (pl.col("class") == "all") & (pl.col("distance_bin") == "all"))
    want = ep.group_by("model").agg(pl.col("value").mean())
    for model, value in want.iter_rows():
        assert nds.filter((pl.col("model") == model) & (pl.col("aggregation") == "route_mean"))["value"][0] == \
            pytest.approx(value)
    pooled = nds.filter(pl.col("aggregation") == "pooled")
    assert pooled.height == 5 and pooled["value"].is_not_null().all()


def test_correlations_equal_scipy_on_the_model_vectors(recomputed: tuple[Path, RecomputeReport]) -> None:
    study_store = recomputed[0]
    store = open_store(study_store)
    mm = store.table("model_metrics").filter(pl.col("aggregation") != "pooled").collect()

    def vector(metric: str) -> np.ndarray:
        sub = mm.filter((pl.col("metric") == metric) & (pl.col("class") == "all") & (pl.col("distance_bin") == "all"))
        return sub.sort("model")["value"].to_numpy()

    corr = store.table("correlations").filter(pl.col("level") == "model").collect()
    for metric, outcome in (("NDS", "DS"), ("AP", "collisions"), ("ADE", "DS")):
        row = corr.filter((pl.col("metric") == metric) & (pl.col("outcome") == outcome))
        x, y = vector(metric), vector(outcome)
        r, p = scipy.stats.pearsonr(x, y)
        pear = row.filter(pl.col("method") == "pearson")
        assert pear["r"][0] == pytest.approx(r, abs=1e-12) and pear["pvalue"][0] == pytest.approx(p, rel=1e-9)
        assert pear["abs_r"][0] == pytest.approx(abs(r))
        rho = scipy.stats.spearmanr(x, y).statistic
        assert row.filter(pl.col("method") == "spearman")["r"][0] == pytest.approx(rho, abs=1e-12)
        assert pear["n"][0] == 5


def test_incomplete_and_outcome_less_episodes_are_excluded(study_store: Path, tmp_path: Path,
                                                           write_study_episode) -> None:  # noqa: ANN001
    extra = tmp_path / "extra" / "m4@72h"
    extra.mkdir(parents=True)
    write_study_episode(extra / "route03_rep0.mcap", 4, 3, outcome=False)
    ingest_paths([tmp_path / "extra"], study_store)
    recompute(study_store, CFG)
    study = build_study(study_store, CFG)
    assert [(e.model, e.route, e.reason) for e in study.aggregates.excluded] == [
        ("m4@72h", "RouteScenario_3", "no outcome")]
    rows = open_store(study_store).table("episode_metrics").filter(pl.col("route_id") == "RouteScenario_3").collect()
    assert rows.height > 0, "its offline metrics are still computed"
    assert study.aggregates.models.n_models == 5


def test_crash_before_the_fingerprints_are_recorded_is_healed(study_store: Path) -> None:
    recompute(study_store, CFG)
    state = study_store / "manifest" / "derived" / "episode_metrics.json"
    doc = json.loads(state.read_text())
    victim = sorted(doc)[0]
    del doc[victim]
    state.write_text(json.dumps(doc))  # as if killed after writing the part, before recording it
    healed = recompute(study_store, CFG)
    assert healed.computed == 1 and healed.plan.tasks[0].episode_id == victim
    assert healed.plan.tasks[0].stages == ("episode_metrics",), "its matches are current: only the metrics rerun"


def test_matches_table_round_trips(recomputed: tuple[Path, RecomputeReport]) -> None:
    study_store = recomputed[0]
    eid, model = open_store(study_store).table("episodes").select("episode_id", "model").collect().row(0)
    rows = pq.read_table(study_store / "derived" / "matches" / f"model={model}" / f"{eid}.parquet")
    m = stages.stored_matches(rows, CFG.metrics)
    assert len(m.det) > 0 and m.slices[0] == "all" and m.classes == tuple(CFG.metrics.classes)


def test_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no such store"):
        recompute(tmp_path / "nope", CFG)
    res = CliRunner().invoke(cli, ["recompute", "--store", str(tmp_path / "nope")])
    assert res.exit_code == 1
    assert res.output.strip().count("\n") == 0 and "no such store" in res.output


def test_cli_recompute_and_report(study_store: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    toml = tmp_path / "loopgap.toml"
    toml.write_text(CFG_TOML)
    res = runner.invoke(cli, ["--config", str(toml), "recompute", "--store", str(study_store)])
    assert res.exit_code == 0, res.output
    assert "computed 15 episode(s)" in res.output
    out = tmp_path / "report"
    res = runner.invoke(cli, ["--config", str(toml), "report", "--store", str(study_store), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "report.html").is_file() and "Table 1" in res.output
    table1 = {row["metric"]: row for row in json.loads((out / "table1.json").read_text())["rows"]}
    corr = open_store(study_store).table("correlations").filter(
        (pl.col("method") == "pearson") & (pl.col("level") == "model")).collect()
    for metric in ("NDS", "AP", "AOS", "ADE", "FDE"):
        for outcome in ("DS", "collisions"):
            want = corr.filter((pl.col("metric") == metric) & (pl.col("outcome") == outcome))["abs_r"][0]
            assert table1[metric][f"abs_r_{outcome}"] == pytest.approx(want, abs=1e-12)


def test_config_hash_changes_with_the_metric_config() -> None:
    base = MetricsConfig()
    assert stages.config_hash(base) == stages.config_hash(MetricsConfig())
    assert stages.config_hash(base) != stages.config_hash(dataclasses.replace(base, nusc_dist_th_m=2.0))


def test_status_reports_staleness(study_store: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    # The configuration recompute ran with: under another [correlate] section, correlate would be stale.
    toml = tmp_path / "loopgap.toml"
    toml.write_text(CFG_TOML)
    before = runner.invoke(cli, ["--config", str(toml), "status", "--store", str(study_store)])
    assert before.exit_code == 0, before.output
    assert "15 ok" in before.output and "stale: 15 episode(s) to compute" in before.output
    assert "by stage: match 15, episode_metrics 15" in before.output
    recompute(study_store, CFG)
    after = runner.invoke(cli, ["--config", str(toml), "status", "--store", str(study_store)])
    assert "up to date: 15 episode(s)" in after.output
    assert "matches" in after.output, "the matches table is listed with its rows"
    lost = next((study_store / "derived" / "episode_metrics").glob("*/*.parquet"))
    lost.unlink()
    partly = runner.invoke(cli, ["--config", str(toml), "status", "--store", str(study_store)], terminal_width=200)
    assert "stale: 1 episode(s)" in partly.output and "by stage: episode_metrics 1" in partly.output
    dry = runner.invoke(cli, ["--config", str(toml), "recompute", "--dry-run", "--store", str(study_store)],
                        terminal_width=200)
    assert f"({lost.stem[:12]}): episode_metrics" in dry.output


def test_group_mean_is_the_mean_and_independent_of_row_order() -> None:
    """Regression (issue 11, defect 11): polars' group_by mean summed each group in thread order, so two
    ``recompute --force`` runs differed by up to 2.2e-16 in 69 of 2,916 model_metrics rows."""
    rng = np.random.default_rng(7)
    n = 20_000
    df = pl.DataFrame({"g": rng.integers(0, 300, n), "k": rng.integers(0, 3, n).astype(str),
                       "i": np.arange(n), "v": rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, n)})
    df = df.with_columns(pl.when(pl.col("i") % 17 == 0).then(None).otherwise(pl.col("v")).alias("v"))
    df = pl.concat([df, pl.DataFrame({"g": [999], "k": ["x"], "i": [n], "v": [None]},
                                     schema=df.schema)])  # an all-null group
    first = stages.group_mean(df, ["g", "k"], ["v"], order=["i"]).to_arrow()
    for seed in range(5):
        shuffled = df.sample(fraction=1.0, shuffle=True, seed=seed)
        again = stages.group_mean(shuffled, ["g", "k"], ["v"], order=["i"]).to_arrow()
        assert again.equals(first), "bit-identical whatever order the rows arrive in"
    got = pl.from_arrow(first)
    want = df.group_by("g", "k").agg(pl.col("v").mean()).sort("g", "k")
    assert got.select("g", "k").equals(want.select("g", "k"))
    assert got["v"].is_null().to_list() == want["v"].is_null().to_list() and got["v"][-1] is None
    np.testing.assert_allclose(got["v"].drop_nulls().to_numpy(), want["v"].drop_nulls().to_numpy(),
                               rtol=1e-12, atol=1e-300)


def test_aggregate_is_byte_identical_whatever_the_row_order(recomputed: tuple[Path, RecomputeReport]) -> None:
    """Regression (issue 11, defect 11): ``model_metrics`` depended on the order episode rows were read in."""
    root = recomputed[0]
    store = open_store(root)
    rows = store.table("episode_metrics").collect()
    kwargs = {"episodes": store.table("episodes").collect(), "outcomes": store.table("outcomes").collect(),
              "matches": {}, "cfg": CFG.metrics}
    first = stages.aggregate(episode_rows=rows, **kwargs)
    for seed in range(3):
        again = stages.aggregate(episode_rows=rows.sample(fraction=1.0, shuffle=True, seed=seed), **kwargs)
        assert again.model_metrics.equals(first.model_metrics)
        for name, values in first.routes.offline.items():
            assert again.routes.offline[name].tobytes() == values.tobytes(), name


@pytest.mark.filterwarnings(UNDEFINED)
def test_recompute_force_twice_and_across_jobs_gives_byte_identical_files(study_store: Path) -> None:
    def derived_bytes() -> dict[str, bytes]:
        d = study_store / "derived"
        return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*.parquet"))
                if "_state" not in p.parts}

    recompute(study_store, CFG, force=True)
    first = derived_bytes()
    assert any(k.startswith("model_metrics") for k in first)
    recompute(study_store, CFG, force=True, jobs=2)
    assert derived_bytes() == first
