"""The Store object as a notebook uses it: repr, with-block, one connection across sql() calls, unknown tables."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from loopgap.errors import SchemaMismatchError, UnknownTableError
from loopgap.ingest import ingest_paths
from loopgap.store import api, open_store
from loopgap.store.schemas import TABLES


def test_repr_names_the_root(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    assert repr(open_store(root)) == f"Store({str(root)!r})"


def test_sql_calls_share_one_connection_until_the_store_changes(tmp_path: Path, store_kit: SimpleNamespace,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    root = store_kit.ingested(tmp_path / "store")
    opened: list[object] = []

    class Counting(api.SandboxedConnection):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            opened.append(self)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(api, "SandboxedConnection", Counting)
    with open_store(root) as store:
        for _ in range(5):
            assert store.sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
        assert len(opened) == 1
        # A new episode (a new part, and a model directory that did not exist) shows up in the next call.
        logs = store_kit.make_logs(tmp_path / "more", models=("new@8", "new@9"), seed=50)
        assert ingest_paths([logs], root, jobs=1).quarantined == 0
        assert store.sql("select count(*) as n from episodes").column("n").to_pylist() == [4]
        assert len(opened) == 2
        assert store.sql("select count(distinct model) as n from outcome").column("n").to_pylist() == [4]
        assert len(opened) == 2
    assert store._con is None  # closed by the with-block  # noqa: SLF001
    assert store.sql("select 1 as one").column("one").to_pylist() == [1]  # and usable again
    # The kept connection copies the small tables into memory; what it answers is what the files hold.
    assert store.sql("select count(*) as n from outcomes").column("n").to_pylist() == \
        [open_store(root).table("outcomes").collect().height]
    store.close()


def test_a_part_removed_between_calls_is_not_read(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    store = open_store(root)
    assert store.sql("select count(*) as n from detections").column("n").to_pylist()[0] > 0
    for part in root.glob("tables/detections/*/*.parquet"):
        part.unlink()
    # The cached connection's file list named them; it must be rebuilt, not fail or read stale data.
    assert store.sql("select count(*) as n from detections").column("n").to_pylist() == [0]
    store.close()


def test_unknown_table_is_a_key_error_listing_the_known_ones(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    store = open_store(store_kit.ingested(tmp_path / "store"))
    with pytest.raises(KeyError) as info:
        store.table("detection")
    assert isinstance(info.value, UnknownTableError) and isinstance(info.value, SchemaMismatchError)
    message = str(info.value)
    assert message.startswith("table 'detection': unknown table (known: ")
    assert all(name in message for name in TABLES)


def test_the_cli_query_does_not_abort_at_exit(
        tmp_path: Path, store_kit: SimpleNamespace, as_reader: Callable[..., subprocess.CompletedProcess[str]],
) -> None:
    # DuckDB aborted the process now and then ("terminate called after throwing ...", exit -6) when the CLI
    # exited with its connection still open (Store.sql keeps one); the CLI's one-shot query now closes it
    # first. Seen on a moved, read-only store, which this reproduces.
    root = store_kit.ingested(tmp_path / "store").rename(tmp_path / "moved")
    for _ in range(2):
        res = as_reader("query", "select count(*) as n from detections", "--store", str(root), "--format", "csv",
                        store=root, cwd=tmp_path)
        assert res.returncode == 0 and res.stdout.splitlines()[0] == '"n"', (res.returncode, res.stderr)


def test_the_kept_connections_in_memory_copies_answer_as_the_files_do(tmp_path: Path,
                                                                      store_kit: SimpleNamespace) -> None:
    # Store.sql reads small tables into memory once (sandbox CACHE_MAX_BYTES); every column and row must be
    # what a connection that reads the files gives, types included.
    root = store_kit.ingested(tmp_path / "store")
    with open_store(root) as store, store.connect() as files:
        for table in ("episodes", "outcomes", "events", "outcome", "frames"):
            q = f"select * from {table} order by all"
            kept, read = store.sql(q), files.sql(q)
            assert kept.num_rows > 0 and kept.equals(read), table
        assert "_cache" in store.sql("select distinct schema_name from duckdb_tables()").column(0).to_pylist()
