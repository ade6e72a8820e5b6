"""``loopgap query``: formats, --out, read-only, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli import query as query_cmd
from loopgap.store import write_table

if "query" not in cli.commands:
    cli.add_command(query_cmd.command)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    root = tmp_path / "s"
    write_table(root, "model_metrics", pa.table({
        "model": ["a@1", "b@2"], "metric": ["AP", "AP"], "class": ["all", "all"], "distance_bin": ["all", "all"],
        "aggregation": ["route_mean", "route_mean"], "value": [0.25, 0.75], "n_routes": [36, 36],
        "n_episodes": [36, 36], "config_hash": ["c", "c"]}), name="all")
    return root


def _q(store: Path, *args: str) -> tuple[int, str]:
    res = CliRunner().invoke(cli, ["query", *args, "--store", str(store)], terminal_width=200)
    return res.exit_code, res.output


def test_formats(store: Path, tmp_path: Path) -> None:
    sql = "select model, value from model_metrics order by model"
    code, out = _q(store, sql)
    assert code == 0 and "a@1" in out and "0.75" in out and "2 rows" in out
    code, out = _q(store, sql, "--format", "csv")
    assert code == 0 and out.splitlines() == ['"model","value"', '"a@1",0.25', '"b@2",0.75']
    code, out = _q(store, sql, "--format", "json")
    assert json.loads(out) == [{"model": "a@1", "value": 0.25}, {"model": "b@2", "value": 0.75}]
    code, _ = _q(store, sql, "--format", "parquet", "--out", str(tmp_path / "r.parquet"))
    assert code == 0 and pq.read_table(tmp_path / "r.parquet").column("value").to_pylist() == [0.25, 0.75]


def test_bad_sql_and_writes_are_one_line_errors(store: Path) -> None:
    for sql, text in (("selec 1", "syntax error"), ("drop view model_metrics", "read-only"),
                      ("select nope from model_metrics", "nope")):
        code, out = _q(store, sql)
        assert code == 1, sql
        lines = out.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("loopgap: error: query failed:") and text in lines[0]


def test_table_format_keeps_duplicate_names_and_markup(store: Path) -> None:
    # Regression: rows were dicts keyed by column name, so `select 1 as a, 2 as a` showed one value under
    # the first `a` and shifted the rest left; and cells were rich markup, so a string such as '[bold]x'
    # lost its brackets.
    code, out = _q(store, "select 1 as a, 2 as a, '[bold]x[/bold]' as s, null as n")
    assert code == 0
    header = next(line for line in out.splitlines() if "┃" in line)
    row = next(line for line in out.splitlines() if "│" in line)
    assert [c.strip() for c in header.strip("┃").split("┃")] == ["a", "a", "s", "n"]
    assert [c.strip() for c in row.strip("│").split("│")] == ["1", "2", "[bold]x[/bold]", ""]
    assert "1 row" in out and "1 rows" not in out


def test_piped_table_is_not_cut(store: Path) -> None:
    # Regression: piped output was laid out for 80 columns and every cell of a wide result ended in "…".
    res = CliRunner().invoke(cli, ["query", "from model_metrics", "--store", str(store)])
    assert res.exit_code == 0, res.output
    assert "…" not in res.output
    for name in ("distance_bin", "aggregation", "n_episodes", "config_hash", "route_mean"):
        assert name in res.output
