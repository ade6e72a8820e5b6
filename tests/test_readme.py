"""Every SQL example of README.md runs on a demo store and returns rows (issue 13), and the NDS example gives the
report's number.

The examples are read from the README itself: the ``$ loopgap query ...`` lines of its console blocks (run
through the CLI, with ``--store`` added) and the ``store.sql("...")`` calls of its Python blocks (run through
:func:`loopgap.open_store`), so an example added or changed there is tested without touching this file.

Regression: the README's NDS example averaged ``episode_metrics`` over every class and distance bin (12 rows
per episode), which gave 0.424 where the report says 0.479.
"""

from __future__ import annotations

import ast
import json
import re
import shlex
import warnings
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from loopgap import open_store
from loopgap.cli import cli
from loopgap.config import AppConfig, CorrelateConfig, ReportConfig
from loopgap.demo import run_demo

#: A reduced demo study with its report: about 15 s here.
pytestmark = pytest.mark.slow

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def shell_queries(text: str) -> list[list[str]]:
    """The arguments after ``loopgap`` of every ``[$ ]loopgap query ...`` line of the shell blocks."""
    out = []
    for block in _blocks(text, "(?:console|bash|sh|shell)"):
        for line in block.splitlines():
            command = line.removeprefix("$ ")
            if command.startswith("loopgap query "):
                out.append(shlex.split(command, comments=True)[1:])
    return out


def python_calls(text: str) -> list[tuple[str, dict[str, Any] | None]]:
    """The SQL and the named parameters (a literal dict, if given) of every ``<x>.sql("...")`` /
    ``.sql_polars("...")`` call of the Python blocks."""
    out = []
    for block in _blocks(text, "python"):
        for node in ast.walk(ast.parse(block)):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in ("sql", "sql_polars") and node.args
                    and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                params = ast.literal_eval(node.args[1]) if len(node.args) > 1 else None
                out.append((node.args[0].value, params))
    return out


def python_queries(text: str) -> list[str]:
    """The SQL of :func:`python_calls`."""
    return [sql for sql, _ in python_calls(text)]


def test_the_readme_has_the_examples_this_file_tests() -> None:
    # Guards the extraction: a README that gained examples in a shape the parsers miss would pass vacuously.
    text = README.read_text()
    assert len(shell_queries(text)) >= 3 and len(python_queries(text)) >= 2
    assert len(re.findall(r"loopgap query (?:\"|--)", text)) == len(shell_queries(text))
    assert text.count('store.sql("') == len(python_queries(text))


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("readme")
    with warnings.catch_warnings():
        # Short routes: every model may complete them all, making some correlations undefined.
        warnings.simplefilter("ignore")
        run_demo(out, AppConfig(correlate=CorrelateConfig(n_resamples=100),
                                report=ReportConfig(figure_formats=("png",), figure_dpi=50)), jobs=1,
                 sizes={"models": ["perfect", "poor", "pointpillars@36h", "pvrcnnpp@72h"], "routes": 2,
                        "route_length_m": 80.0})
    return out


def _row_count(output: str) -> int:
    last = output.strip().splitlines()[-1]
    match = re.fullmatch(r"([\d,]+) rows?( \(.*\))?", last)
    assert match, output
    return int(match.group(1).replace(",", ""))


@pytest.mark.parametrize("args", shell_queries(README.read_text()), ids=lambda a: " ".join(a[1:])[:60])
def test_shell_example_runs_and_returns_rows(demo: Path, args: list[str]) -> None:
    if args[1:] == ["--list"]:  # the named queries, not rows
        from loopgap.queries import catalog

        res = CliRunner().invoke(cli, args)
        assert res.exit_code == 0, res.output
        assert all(name in res.output for name in catalog()), res.output
        return
    res = CliRunner().invoke(cli, [*args, "--store", str(demo / "store")])
    assert res.exit_code == 0, res.output
    assert _row_count(res.output) > 0, res.output


@pytest.mark.parametrize(("sql", "params"), python_calls(README.read_text()), ids=lambda s: str(s)[:60])
def test_python_example_runs_and_returns_rows(demo: Path, sql: str, params: dict[str, Any] | None) -> None:
    with open_store(demo / "store") as store:
        assert store.sql(sql, params).num_rows > 0


def _report_nds(demo: Path) -> dict[str, float]:
    doc: dict[str, Any] = json.loads((demo / "report" / "models.json").read_text())
    return {row["model"]: row["NDS"] for row in doc["rows"]}


def _nds_examples(sqls: list[str]) -> list[str]:
    return [s for s in sqls if "metric = 'NDS'" in s and "model_metrics" in s]


def test_nds_examples_give_the_reports_nds(demo: Path) -> None:
    text = README.read_text()
    report = _report_nds(demo)
    assert len(report) == 4
    python = _nds_examples(python_queries(text))
    shell = _nds_examples([args[1] for args in shell_queries(text)])
    assert python and shell, "the README shows per-model NDS in both forms"
    with open_store(demo / "store") as store:
        for sql in python + shell:
            got = {row["model"]: row["nds"] for row in store.sql(sql).to_pylist()}
            assert got.keys() == report.keys()
            for model, value in report.items():
                assert got[model] == pytest.approx(value, abs=1e-12), model


def test_the_old_nds_example_was_wrong(demo: Path) -> None:
    # The regression, shown: averaging every class and bin is not the study's NDS, so a test of the README's
    # numbers can tell the two apart on this store.
    old = "select model, avg(value) as nds from episode_metrics where metric = 'NDS' group by model"
    with open_store(demo / "store") as store:
        wrong = {r["model"]: r["nds"] for r in store.sql(old).to_pylist()}
    report = _report_nds(demo)
    assert any(abs(wrong[m] - report[m]) > 1e-3 for m in report)
