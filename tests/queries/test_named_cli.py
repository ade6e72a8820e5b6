"""``loopgap query --list`` and ``--name``, and the command's usage errors (one line, exit 2)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pyarrow.csv as pcsv
import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli import query as query_cmd
from loopgap.queries import catalog, run_named

if "query" not in cli.commands:
    cli.add_command(query_cmd.command)


def _q(*args: str, width: int = 200) -> tuple[int, str]:
    res = CliRunner().invoke(cli, ["query", *args], terminal_width=width)
    return res.exit_code, res.output


def test_list_shows_every_query_with_its_parameters() -> None:
    code, out = _q("--list")
    assert code == 0, out
    lines = out.splitlines()
    for q in catalog().values():
        assert q.name in lines, q.name  # the name alone on its line
        assert f"  {q.description}" in lines  # whole, not cut or folded, when piped
        for p in q.params:
            assert any(line.lstrip().startswith(f"-p {p.name}={p.type}") and p.doc in line for line in lines)
    assert "…" not in out
    assert lines[-1].startswith(f"{len(catalog())} named queries")


def test_list_as_data() -> None:
    code, out = _q("--list", "--format", "json")
    assert code == 0
    rows = json.loads(out)
    assert [r["name"] for r in rows] == list(catalog())
    worst = next(r for r in rows if r["name"] == "worst_routes")
    assert worst["parameters"] == "n INTEGER = 5; model VARCHAR = NULL"


def test_name_runs_the_query_with_its_parameters(named_store: Any) -> None:
    code, out = _q("--name", "worst_routes", "-p", "n=1", "--param", "model=b@2", "--store", str(named_store.root),
                   "--format", "csv")
    assert code == 0, out
    expected = run_named(named_store.root, "worst_routes", {"n": 1, "model": "b@2"})
    assert pcsv.read_csv(io.BytesIO(out.encode())).to_pylist() == expected.to_pylist()
    code, out = _q("--name", "model_metrics_wide", "--store", str(named_store.root))
    assert code == 0 and "nuScenes-AP" in out and "2 rows" in out and "…" not in out


@pytest.mark.parametrize(("args", "message"), [
    ([], "give one of SQL, --name NAME or --list"),
    (["select 1", "--name", "worst_routes"], "not SQL and --name"),
    (["--list", "--name", "worst_routes"], "not --name and --list"),
    (["select 1", "-p", "n=1"], "-p sets a parameter of a named query: use it with --name NAME"),
    (["--name", "worst_routes", "-p", "n"], "-p 'n': expected KEY=VALUE"),
    (["--name", "worst_routes", "-p", "n=1", "-p", "n=2"], "-p n: given twice"),
    (["--name", "worst_route"], "unknown named query 'worst_route' (known: collision_actor_detections, "),
    (["--name", "worst_routes", "-p", "n=three"], "query worst_routes: parameter n: expected INTEGER"),
    (["--name", "worst_routes", "-p", "top=3"], "query worst_routes: unknown parameter top"),
    (["--name", "recall_by_distance", "-p", "protocol=waymo"], "is not one of 'nuscenes', 'kitti', 'kitti_bev'"),
    (["select 1", "--max-rows", "-1"], "--max-rows must be at least 1, got -1"),
    (["select 1", "--max-rows", "0"], "--max-rows must be at least 1, got 0"),
])
def test_usage_errors_are_one_line_exit_2(named_store: Any, args: list[str], message: str) -> None:
    code, out = _q(*args, "--store", str(named_store.root))
    lines = out.strip().splitlines()
    assert code == 2, out
    assert len(lines) == 1 and lines[0].startswith("loopgap: error: ") and message in lines[0], out


def test_a_named_query_failure_is_exit_1(tmp_path: Path) -> None:
    code, out = _q("--name", "worst_routes", "--store", str(tmp_path / "nowhere"))
    assert code == 1 and len(out.strip().splitlines()) == 1 and "no store here" in out


def test_max_rows(named_store: Any) -> None:
    code, out = _q("--name", "recall_by_distance", "--max-rows", "2", "--store", str(named_store.root))
    assert code == 0 and "18 rows (16 not shown; use --max-rows or --format csv)" in out
    assert sum("│" in line for line in out.splitlines()) == 2


def test_parquet_to_a_terminal_is_a_usage_error(named_store: Any, tmp_path: Path) -> None:
    # A real terminal (a pty), since the check is on stdout being one; piped, the bytes go through.
    master, slave = os.openpty()
    try:
        proc = subprocess.run([sys.executable, "-m", "loopgap", "query", "select 1 as a", "--format", "parquet",
                               "--store", str(named_store.root)], stdout=slave, stderr=subprocess.PIPE,
                              stdin=subprocess.DEVNULL, timeout=120, check=False, text=True)
    finally:
        os.close(slave)
        os.close(master)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "loopgap: error: query: --format parquet writes binary data: give --out FILE or redirect stdout"]
    piped = subprocess.run([sys.executable, "-m", "loopgap", "query", "select 1 as a", "--format", "parquet",
                            "--store", str(named_store.root)], capture_output=True, timeout=120, check=False)
    assert piped.returncode == 0 and piped.stdout[:4] == b"PAR1"
