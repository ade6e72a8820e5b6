"""One outcome per episode (issue 13): the ``outcome`` view's precedence rule, the same in the aggregates, with
a log's outcome and two leaderboard runs of the same routes; the store-wide stages go stale when outcomes
change, and an older store is upgraded rather than read with NULLs."""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import pandas as pd
import polars as pl
import pyarrow as pa
import pyarrow.compute
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from loopgap.cli import cli
from loopgap.errors import QueryError, StoreError
from loopgap.ingest import ingest_paths
from loopgap.pipeline.plan import stale_lines
from loopgap.pipeline.runner import build_study, current_plan, recompute
from loopgap.pipeline.stages import choose_outcomes
from loopgap.pipeline.status import store_status
from loopgap.store import open_store
from loopgap.store.io import stored_partition_columns
from loopgap.store.layout import part_path, table_files
from loopgap.store.manifest import Manifest
from loopgap.store.schemas import BASE_TABLES, polars_schema

T0 = 1_700_000_000
_INFRACTIONS = ("collisions_layout", "collisions_pedestrian", "collisions_vehicle", "outside_route_lanes",
                "red_light", "route_dev", "route_timeout", "stop_infraction", "vehicle_blocked")


def _results(path: Path, scores: dict[int, float], mtime_s: int) -> None:
    """A leaderboard 1.0 results file (checkpoint_tools' layout, FIELD-NOTES §4) with one record per route
    (DS = score, RC 100), modified at ``mtime_s``: a checkpoint has no time of its own."""
    records = [{"index": i, "route_id": f"RouteScenario_{r}", "status": "Completed",
                "infractions": dict.fromkeys(_INFRACTIONS, []),
                "meta": {"duration_game": 60.0, "duration_system": 90.0, "route_length": 100.0},
                "scores": {"score_composed": ds, "score_penalty": ds / 100.0, "score_route": 100.0}}
               for i, (r, ds) in enumerate(scores.items())]
    doc = {"_checkpoint": {"global_record": {}, "progress": [len(records), len(records)], "records": records},
           "entry_status": "Finished", "eligible": True, "sensors": [], "labels": [], "values": []}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=4, sort_keys=True))
    os.utime(path, ns=(mtime_s * 10**9, mtime_s * 10**9))


def _ds(root: Path, model: str) -> float:
    rows = open_store(root).table("model_metrics").filter(
        (pl.col("model") == model) & (pl.col("metric") == "DS")).collect()
    assert rows.height == 1
    return float(rows["value"][0])


def test_log_outcome_plus_two_leaderboard_runs_give_one_outcome_the_newest_run(study_store: Path, tmp_path: Path,
                                                                                pipeline_cfg: Any) -> None:
    toml = tmp_path / "loopgap.toml"
    toml.write_text(f"[correlate]\nn_resamples = {pipeline_cfg.correlate.n_resamples}\n")
    args = ["--config", str(toml)]
    recompute(study_store, pipeline_cfg)
    log_ds = _ds(study_store, "m0@72h")
    # Run "a" is the newer file although it comes first in path order and its content hash is arbitrary.
    _results(study_store.parent / "runs" / "a" / "m0@72h" / "results.json", {0: 40.0, 1: 50.0, 2: 60.0}, T0 + 60)
    _results(study_store.parent / "runs" / "b" / "m0@72h" / "results.json", {0: 10.0, 1: 10.0, 2: 10.0}, T0)
    report = ingest_paths([study_store.parent / "runs"], study_store)
    assert [f.action for f in report.files] == ["ingested", "ingested"]

    # Before the recompute: status and recompute --dry-run say the aggregates are stale, and why.
    plan = current_plan(study_store, pipeline_cfg)
    assert plan is not None and not plan.tasks
    assert [s.name for s in plan.stale] == ["aggregate", "correlate"]
    assert stale_lines(plan) == ["aggregate, correlate: outcomes changed since the last recompute "
                                 "(2 sources added)"]
    status = CliRunner().invoke(cli, [*args, "status", "--store", str(study_store)])
    assert status.exit_code == 0, status.output
    assert "aggregate, correlate: outcomes changed since the last recompute (2 sources added)" in status.output
    assert "up to date" not in status.output.replace("15 up to date", "")
    dry = CliRunner().invoke(cli, [*args, "recompute", "--dry-run", "--store", str(study_store)])
    assert "would run aggregate, correlate: outcomes changed since the last recompute (2 sources added)" \
        in dry.output
    assert _ds(study_store, "m0@72h") == log_ds, "a dry run writes nothing"

    store = open_store(study_store)
    assert store.sql("select count(*) as n from outcomes where model = 'm0@72h'").to_pylist() == [{"n": 9}]
    dup = store.sql("select model, route_id, repetition from outcome group by all having count(*) > 1")
    assert dup.num_rows == 0, "exactly one outcome row per (model, route, repetition)"
    won = store.sql("select route_id, source, driving_score, candidates from outcome where model = 'm0@72h' "
                    "order by route_id").to_pylist()
    assert won == [{"route_id": f"RouteScenario_{r}", "source": "leaderboard", "driving_score": ds, "candidates": 3}
                   for r, ds in ((0, 40.0), (1, 50.0), (2, 60.0))]
    # The aggregates choose by the same rule as the view users query.
    view = store.sql("select model, route_id, repetition, source_id from outcome order by all")
    chosen = choose_outcomes(store.table("outcomes").collect()).select("model", "route_id", "repetition",
                                                                         "source_id")
    assert chosen.sort(pl.all()).to_arrow().to_pylist() == view.to_pylist()

    done = recompute(study_store, pipeline_cfg)
    assert done.computed == 0 and done.plan.store_stages == ("aggregate", "correlate")
    assert _ds(study_store, "m0@72h") == pytest.approx(50.0), "recompute's DS is the newest run's: mean(40, 50, 60)"
    after = current_plan(study_store, pipeline_cfg)
    assert after is not None and after.up_to_date_all and stale_lines(after) == []
    again = recompute(study_store, pipeline_cfg)
    assert again.skipped == ("aggregate", "correlate") and again.plan.store_stages == ()
    assert "up to date: 15 episode(s) and the store-wide stages" in \
        CliRunner().invoke(cli, [*args, "status", "--store", str(study_store)]).output


def test_a_rerun_log_replaces_the_old_one_and_its_outcome_counts(tmp_path: Path, make_episode: Any) -> None:
    first, second = tmp_path / "first" / "ep.mcap", tmp_path / "second" / "ep.mcap"
    for p, ds, t in ((first, 30.0, T0), (second, 80.0, T0 + 3600)):
        p.parent.mkdir()
        make_episode(p, route_id=2, seed=int(ds), driving_score=ds)
        os.utime(p, ns=(t * 10**9, t * 10**9))
    ingest_paths([first], tmp_path / "s")
    ingest_paths([second], tmp_path / "s", replace=True)
    rows = open_store(tmp_path / "s").sql("select source, driving_score, recorded_at, candidates from outcome")
    assert rows.to_pylist() == [{"source": "log", "driving_score": 80.0, "candidates": 1,
                                 "recorded_at": datetime.fromtimestamp(T0 + 3600, UTC)}]


_KEYS = st.tuples(st.sampled_from(["m0", "m1"]), st.sampled_from(["RouteScenario_2", "RouteScenario_10"]),
                  st.integers(0, 1))
_ROW = st.tuples(_KEYS, st.sampled_from(["log", "leaderboard"]), st.integers(0, 3), st.sampled_from("abcdef"),
                 st.floats(0, 100))


def _frame(rows: list[tuple[Any, ...]]) -> pl.DataFrame:
    schema = polars_schema("outcomes")
    base = datetime(2026, 1, 1, tzinfo=UTC)
    data = {c: [None] * len(rows) for c in schema}
    data |= {"model": [r[0][0] for r in rows], "route_id": [r[0][1] for r in rows],
             "repetition": [r[0][2] for r in rows], "origin": [r[1] for r in rows],
             "recorded_at": [base + timedelta(seconds=r[2]) for r in rows],
             # One source per row: a file holds at most one row per key.
             "source_id": [f"{r[3]}{i:02d}" for i, r in enumerate(rows)], "driving_score": [r[4] for r in rows]}
    return pl.DataFrame(data, schema=schema)


@settings(max_examples=60, deadline=None)
@given(st.lists(_ROW, max_size=12))
def test_choose_outcomes_follows_the_documented_rule(rows: list[tuple[Any, ...]]) -> None:
    """An oracle written from docs/tables.md: leaderboard over log, then newest recorded_at, then larger
    source_id; one row per key, whatever order the rows come in."""
    df = _frame(rows)
    got = choose_outcomes(df)
    want: dict[tuple[Any, ...], tuple[Any, ...]] = {}
    for r in df.iter_rows(named=True):
        key = (r["model"], r["route_id"], r["repetition"])
        rank = (r["origin"] == "leaderboard", r["recorded_at"], r["source_id"])
        want[key] = max(want.get(key, rank), rank)
    counts = df.group_by("model", "route_id", "repetition").len()
    assert got.height == counts.height
    assert [(r["model"], r["route_id"], r["repetition"], r["source_id"]) for r in got.iter_rows(named=True)] == \
        [(*k, want[k][2]) for k in sorted(want)]
    assert (got["source"] == got["origin"]).all()
    n = {(r["model"], r["route_id"], r["repetition"]): r["len"] for r in counts.iter_rows(named=True)}
    assert got["candidates"].to_list() == [n[k] for k in sorted(want)]
    assert got.schema == pl.Schema({**df.schema, "source": pl.String(), "candidates": pl.Int64()})
    assert choose_outcomes(df.reverse()).equals(got), "independent of row order"


def _integer_routes(t: pa.Table) -> pa.Table:
    """A table as store schema 2 and older held it: the route as the integer index (RouteScenario_N -> N)."""
    i = t.schema.get_field_index("route_id")
    index = pa.compute.cast(pa.compute.replace_substring(t.column(i), "RouteScenario_", ""), pa.int32())
    return t.set_column(i, pa.field("route_id", pa.int32()), index)


def test_a_version_2_store_gets_string_route_ids_in_place(study_store: Path, pipeline_cfg: Any) -> None:
    """Schema 3 made route ids strings: a packed, recomputed v2 store is rewritten in place (every file, loose or
    pack, row groups and pack footers kept), nothing is recomputed, and every row reads as before."""
    from loopgap.store import packs
    from loopgap.store.schemas import TABLES

    recompute(study_store, pipeline_cfg)
    packs.compact(study_store, min_loose=1)
    store = open_store(study_store)
    before = {t: store.table(t).collect() for t in TABLES}
    members = {t: {m: packs.read(loc, t).to_pylist() for m, loc in packs.locations(study_store, t).items()}
               for t in packs.PACKED_TABLES}
    groups = {}
    for t in TABLES:
        for path in table_files(study_store, t):
            f = pq.ParquetFile(path)
            if "route_id" not in f.schema_arrow.names:
                continue
            groups[path] = [f.metadata.row_group(g).num_rows for g in range(f.metadata.num_row_groups)]
            footer = f.metadata.metadata
            w = pq.ParquetWriter(path.with_suffix(".v2"), _integer_routes(f.schema_arrow.empty_table()).schema)
            for g in range(f.metadata.num_row_groups):
                w.write_table(_integer_routes(f.read_row_group(g)))
            w.add_key_value_metadata({k: v for k, v in footer.items() if k != b"ARROW:schema"})
            w.close()
            path.with_suffix(".v2").replace(path)
    manifest = Manifest(study_store)
    for e in manifest.entries.values():
        manifest.put(type(e)(**{**e.__dict__, "schema_version": 2}))
        raw = json.loads((study_store / "manifest" / f"{e.source_id}.json").read_text())
        if isinstance(raw.get("route_id"), str):  # as v2 wrote it: the index
            raw["route_id"] = int(raw["route_id"].removeprefix("RouteScenario_"))
            (study_store / "manifest" / f"{e.source_id}.json").write_text(json.dumps(raw))
    assert "written by store schema v2 (this loopgap writes v3: string route ids" in \
        store_status(study_store, pipeline_cfg).upgrade
    # Reading it before the upgrade: one line that says what to do, through polars and through SQL.
    with pytest.raises(StoreError, match="episodes: integer route ids of store schema 2 or older.*upgrade"):
        open_store(study_store).table("episodes")
    res = CliRunner().invoke(cli, ["query", "select route_id from episodes order by route_key(route_id)",
                                   "--store", str(study_store)])
    assert res.exit_code == 1 and res.output.count("\n") == 1 and "upgrade the store in place" in res.output
    done = recompute(study_store, pipeline_cfg)
    assert (done.upgraded, done.computed) == (len(manifest.entries), 0)
    store = open_store(study_store)
    for t in TABLES:
        assert store.table(t).collect().equals(before[t]), t
    for t in packs.PACKED_TABLES:
        assert {m: packs.read(loc, t).to_pylist() for m, loc in packs.locations(study_store, t).items()} == \
            members[t], t
    for path, sizes in groups.items():
        meta = pq.ParquetFile(path).metadata
        assert [meta.row_group(g).num_rows for g in range(meta.num_row_groups)] == sizes, path
    assert {e.route_id for e in Manifest(study_store).entries.values() if e.route_id} <= \
        set(before["episodes"]["route_id"].to_list())


def test_a_version_1_store_is_upgraded_not_read_with_nulls(study_store: Path, pipeline_cfg: Any) -> None:
    """A store written before outcomes.recorded_at: read-only commands refuse it with one line, recompute
    (like ingest) fills the column from the manifest's mtime_ns and marks the entries current."""
    manifest = Manifest(study_store)
    for e in manifest.entries.values():
        path = part_path(study_store, "outcomes", e.source_id, {"model": e.model or ""})
        pq.write_table(pq.read_table(path).drop_columns(["recorded_at"]), path)  # the v1 layout
        manifest.put(type(e)(**{**e.__dict__, "schema_version": 1}))
    # v1 also kept the partition column inside every file, beside the model=<m> directory name, and, like v2,
    # the route as an integer index.
    for table in BASE_TABLES:
        for path in table_files(study_store, table):
            t = _integer_routes(pq.read_table(path))
            model = unquote(path.parent.name.partition("=")[2])
            pq.write_table(t.add_column(0, "model", pa.array([model] * t.num_rows, pa.string())), path)
    with pytest.raises(QueryError, match="schema v1.*upgrade the store in place"):
        open_store(study_store).sql("select count(*) from outcome")
    status = store_status(study_store, pipeline_cfg)
    assert "15 manifest entries written by store schema v1" in status.upgrade
    with pytest.raises(StoreError, match="upgrade the store in place"):
        build_study(study_store, pipeline_cfg)
    dry = recompute(study_store, pipeline_cfg, dry_run=True)
    assert "schema v1" in dry.note and Manifest(study_store).entries[e.source_id].schema_version == 1
    done = recompute(study_store, pipeline_cfg)
    assert done.upgraded == 15
    after = Manifest(study_store)
    assert {x.schema_version for x in after.entries.values()} == {3}
    assert open_store(study_store).sql("select distinct route_id from episodes order by route_key(route_id)"
                                       ).column(0).to_pylist()[:2] == ["RouteScenario_0", "RouteScenario_1"]
    rows = open_store(study_store).table("outcomes").collect()
    assert rows["recorded_at"].null_count() == 0
    want = {x.source_id: datetime.fromtimestamp(x.mtime_ns // 1000 / 1e6, UTC) for x in after.entries.values()}
    assert dict(zip(rows["source_id"], rows["recorded_at"], strict=True)) == want
    assert store_status(study_store, pipeline_cfg).upgrade == ""
    for table in BASE_TABLES:  # every part in the v2 layout: pandas reads the folder (it refused v1's)
        assert not any(stored_partition_columns(p, table) for p in table_files(study_store, table)), table
    assert len(pd.read_parquet(study_store / "tables" / "detections")) == \
        open_store(study_store).table("detections").collect().height
