"""Issue 11, defects 2, 6, 7 and 10: odd store paths, store directories that cannot be written, leaked catalog
temporaries, and ``query --out`` into a missing directory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import duckdb
import pytest

from loopgap.config import AppConfig
from loopgap.ingest import heal, ingest_paths
from loopgap.pipeline.runner import recompute
from loopgap.store import open_store
from loopgap.store.layout import CATALOG_FILE

#: Store names with every character the campaign tried: glob characters, quotes, a comma, a space, unicode.
ODD_NAMES = ["st[ab]", "st*", "st?", "st'q", 'st"q', "st,c", "st d", "stü€", "st[!x]]{a,b}"]


@pytest.mark.parametrize("name", ODD_NAMES)
def test_odd_store_path_reads_only_itself_issue11(name: str, tmp_path: Path, store_kit: SimpleNamespace) -> None:
    # A sibling that the root, read as a glob, would match ("st[ab]" -> "sta", "st*" -> anything).
    sibling = store_kit.ingested(tmp_path / "sta", models=("other@1", "other@2", "other@3"), seed=50)
    root = tmp_path / name
    code, out = store_kit.cli("ingest", str(store_kit.make_logs(tmp_path / "logs", ("pp@1",))), "--store", str(root))
    assert code == 0, out
    store = open_store(root)
    assert store.sql("select model from episodes").column("model").to_pylist() == ["pp@1"]
    assert store.table("episodes").collect()["model"].to_list() == ["pp@1"]
    assert store.sql("select count(*) as n from manifest").column("n").to_pylist() == [1]
    code, out = store_kit.cli("query", "select model from episodes", "--store", str(root), "--format", "csv")
    assert code == 0 and out.splitlines() == ['"model"', '"pp@1"']
    # Any DuckDB client reads the catalog, and it too sees this store only.
    con = duckdb.connect(str(root / CATALOG_FILE), read_only=True)
    try:
        assert con.sql("select model from episodes").fetchall() == [("pp@1",)]
        assert con.sql("select count(*) from manifest").fetchall() == [(1,)]
    finally:
        con.close()
    assert open_store(sibling).sql("select count(*) as n from episodes").column("n").to_pylist() == [3]


def test_odd_store_path_end_to_end_with_recompute_issue11(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    store_kit.ingested(tmp_path / "sa", models=("x@1", "x@2", "x@3"), seed=30)
    root = tmp_path / "s[ab]*? 'q\",ü"
    code, out = store_kit.cli("ingest", str(store_kit.make_logs(tmp_path / "logs", ("pp@1", "cp@2"))),
                              "--store", str(root))
    assert code == 0, out
    report = recompute(root, AppConfig(), jobs=1)
    assert report.computed == 2
    models = open_store(root).sql("select distinct model from episode_metrics order by model")
    assert models.column("model").to_pylist() == ["cp@2", "pp@1"]
    code, out = store_kit.cli("recompute", "--store", str(root))
    assert code == 0, out


def test_store_that_is_a_file_is_one_line_issue11(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    file = tmp_path / "store.txt"
    file.write_text("not a store\n")
    logs = store_kit.make_logs(tmp_path / "logs", ("pp@1",))
    for args, phrase in ((("ingest", str(logs)), "not a directory"), (("recompute",), "no such store"),
                         (("query", "select 1"), "no store here")):
        res = store_kit.loopgap(*args, "--store", str(file))
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 1 and len(lines) == 1 and phrase in lines[0], (args, res.stderr)
    assert file.read_text() == "not a store\n"


def test_read_only_store_is_one_line_for_ingest_and_recompute_issue11(
        tmp_path: Path, store_kit: SimpleNamespace, as_reader: Callable[..., subprocess.CompletedProcess[str]],
) -> None:
    root = store_kit.ingested(tmp_path / "store")
    more = store_kit.make_logs(tmp_path / "more", ("zz@9",), seed=9)
    before = store_kit.snapshot(root)
    for args in (("ingest", str(more)), ("recompute",)):
        res = as_reader(*args, "--store", str(root), store=root, cwd=tmp_path)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 1 and len(lines) == 1, (args, res.stderr)
        assert "cannot write here" in lines[0] and "need write access" in lines[0]
    assert store_kit.snapshot(root) == before


def test_moved_read_only_store_answers_queries_and_is_not_written_issue11(
        tmp_path: Path, store_kit: SimpleNamespace, as_reader: Callable[..., subprocess.CompletedProcess[str]],
) -> None:
    moved = tmp_path / "moved"
    store_kit.ingested(tmp_path / "store").rename(moved)  # the catalog's paths now point nowhere
    before = store_kit.snapshot(moved)
    res = as_reader("query", "select count(*) as n from episodes", "--store", str(moved), "--format", "csv",
                    store=moved, cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.splitlines() == ['"n"', "2"], res.stderr
    assert store_kit.snapshot(moved) == before


def test_query_never_writes_into_a_store_issue11(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    # A writable store whose catalog is stale (moved): the query used to rebuild catalog.duckdb, unlocked.
    moved = tmp_path / "moved"
    store_kit.ingested(tmp_path / "store").rename(moved)
    before = {p: p.stat().st_mtime_ns for p in moved.rglob("*")}
    assert open_store(moved).sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
    code, _ = store_kit.cli("query", "select * from detections", "--store", str(moved))
    assert code == 0
    assert {p: p.stat().st_mtime_ns for p in moved.rglob("*")} == before


def test_killed_catalog_refresh_leaves_temporaries_that_heal_sweeps_issue11(
        tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    # Kill a real refresh after DuckDB created its temporary catalog and WAL, before the rename.
    script = (
        "import os, signal, sys, duckdb\n"
        "from loopgap.store import catalog\n"
        "root = sys.argv[1]\n"
        "real = duckdb.connect\n"
        "def connect(path, *a, **k):\n"
        "    con = real(path, *a, **k)\n"
        "    con.execute('create table filler as select range from range(100000)')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "catalog.duckdb.connect = connect\n"
        "catalog.refresh_catalog(root)\n"
    )
    res = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, check=False,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")})
    assert res.returncode == -signal.SIGKILL
    leaked = sorted(p.name for p in root.glob(".catalog.duckdb.*"))
    assert len(leaked) == 2 and leaked[0].endswith(".tmp") and leaked[1].endswith(".tmp.wal"), leaked
    (root / f"..catalog.json.{os.getpid() + 1}.tmp").write_bytes(b"{")  # a killed state write
    assert heal(root) == 3
    assert not list(root.glob(".catalog.duckdb.*")) and not list(root.glob("..catalog.json.*"))
    assert open_store(root).sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
    # And through a normal run: ingest heals first.
    subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, check=False,
                   env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")})
    assert len(list(root.glob(".catalog.duckdb.*"))) == 2
    ingest_paths([store_kit.make_logs(tmp_path / "more", ("zz@9",), seed=9)], root)
    assert not list(root.glob(".catalog.duckdb.*"))
    # And through recompute, which does not heal: its own refresh sweeps them under the lock (the fuzz
    # suite's kill test found them left behind a killed recompute, kill 17 of 50).
    subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, check=False,
                   env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")})
    assert len(list(root.glob(".catalog.duckdb.*"))) == 2
    res = store_kit.loopgap("recompute", "--store", str(root))
    assert res.returncode == 0, res.stderr
    assert not list(root.glob(".catalog.duckdb.*"))


def test_query_out_into_a_missing_directory_is_one_line_issue11(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    target = tmp_path / "missing" / "dir" / "r.csv"
    res = store_kit.loopgap("query", "select * from episodes", "--store", str(root), "--format", "csv",
                            "--out", str(target))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(lines) == 1 and "does not exist" in lines[0] and str(target) in lines[0]
    assert not (tmp_path / "missing").exists()
    # A good --out is written whole, without a temporary left beside it.
    out = tmp_path / "r.csv"
    code, _ = store_kit.cli("query", "select model from episodes order by model", "--store", str(root),
                            "--format", "csv", "--out", str(out))
    assert code == 0 and out.read_text().splitlines() == ['"model"', '"cp@2"', '"pp@1"']
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_ingest_brings_a_moved_stores_catalog_up_to_date(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    # catalog.duckdb (for outside DuckDB clients) reads the parts by absolute globs: after a move it pointed at
    # the old place until something changed, though catalog_is_current knew it was stale.
    import duckdb

    store_kit.ingested(tmp_path / "store").rename(tmp_path / "moved")
    report = ingest_paths([tmp_path / "store-logs"], tmp_path / "moved")
    assert {f.action for f in report.files} == {"skipped"}
    con = duckdb.connect(str(tmp_path / "moved" / "catalog.duckdb"), read_only=True)
    try:
        assert con.sql("select count(*) from episodes").fetchall() == [(2,)]
    finally:
        con.close()
