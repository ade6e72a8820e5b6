"""write_table layout and atomicity, the DuckDB catalog, open_store and read-only SQL."""

from __future__ import annotations

from pathlib import Path

import duckdb
import pyarrow as pa
import pytest

from loopgap.errors import QueryError, StoreError
from loopgap.store import open_store, refresh_catalog, write_table
from loopgap.store.schemas import TABLES


def _metrics(n: int, model: str) -> pa.Table:
    return pa.table({"episode_id": ["e1"] * n, "model": [model] * n, "route_id": ["RouteScenario_0"] * n,
                     "metric": ["AP"] * n, "class": ["car"] * n, "distance_bin": ["all"] * n,
                     "value": [0.5 + i for i in range(n)], "config_hash": ["c"] * n})


def test_write_table_layout_and_views(tmp_path: Path) -> None:
    root = tmp_path / "s"
    p = write_table(root, "episode_metrics", _metrics(3, "pp/weird=1"), name="e1", partition={"model": "pp/weird=1"})
    assert p == root / "derived" / "episode_metrics" / "model=pp%2Fweird%3D1" / "e1.parquet"
    assert not list(p.parent.glob(".*"))  # no temporary left
    write_table(root, "correlations", pa.table({
        "metric": ["AP"], "outcome": ["DS"], "method": ["pearson"], "level": ["model"], "r": [0.5], "abs_r": [0.5],
        "pvalue": [0.1], "ci_low": [None], "ci_high": [None], "n": [16], "n_boot": [2000], "config_hash": ["c"]}),
        name="all")
    refresh_catalog(root)
    con = duckdb.connect(str(root / "catalog.duckdb"), read_only=True)
    try:
        # The partition value is read from the file, never parsed back from the directory name.
        assert con.sql("select distinct model from episode_metrics").fetchall() == [("pp/weird=1",)]
        assert con.sql("select count(*) from correlations").fetchall() == [(1,)]
        # A table without parts is an empty view with the schema's columns.
        cols = [d[0] for d in con.sql("select * from tracks").description]
        assert cols == list(TABLES["tracks"].columns)
        assert con.sql("select count(*) from tracks").fetchall() == [(0,)]
    finally:
        con.close()
    store = open_store(root)
    assert store.table("episode_metrics").collect()["value"].to_list() == [0.5, 1.5, 2.5]
    assert store.table("detections").collect().height == 0


def test_sql_is_read_only_and_errors_are_one_line(tmp_path: Path) -> None:
    root = tmp_path / "s"
    write_table(root, "episode_metrics", _metrics(1, "m"), name="e1", partition={"model": "m"})
    store = open_store(root)
    assert store.sql_polars("select count(*) as n from episode_metrics")["n"].to_list() == [1]
    with pytest.raises(QueryError) as err:
        store.sql("create table x as select 1")
    assert "\n" not in str(err.value) and "read-only" in str(err.value)
    with pytest.raises(QueryError, match="syntax error"):
        store.sql("selec 1")
    with pytest.raises(QueryError, match="does not exist"):
        store.sql("select * from no_such_table")


def test_open_store_refuses_a_missing_store(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no store here"):
        open_store(tmp_path / "nope")


def test_atomic_write_leaves_no_temporary_when_the_rename_fails(tmp_path: Path) -> None:
    from loopgap.store.io import atomic_write_bytes

    (tmp_path / "taken").mkdir()
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "taken", b"x")  # a directory stands where the file would go
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]
    atomic_write_bytes(tmp_path / "f", b"x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "taken"]
