"""The table commands (``config show``, ``ingest``, ``schema``, ``status``, ``simulate``'s summary) print
:class:`loopgap.tabular.TableSpec` tables: piped, at their own width, without markup, without trailing blanks."""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli.config import config_spec
from loopgap.cli.status import rows_spec
from loopgap.config import load_config
from loopgap.sim.study import SimulationResult
from loopgap.sim.summary import plural, summary_spec


def _lines(output: str) -> list[str]:
    lines = output.splitlines()
    assert all(line == line.rstrip() for line in lines), [line for line in lines if line != line.rstrip()]
    return lines


def test_config_show_piped_keeps_every_value_on_one_line() -> None:
    # Before, piped output was cut to 80 columns: metrics.class_aliases folded over four lines.
    res = CliRunner().invoke(cli, ["config", "show"])
    assert res.exit_code == 0, res.output
    lines = _lines(res.output)
    assert lines[0] == "loopgap configuration (defaults)"
    aliases = next(line for line in lines if "metrics.class_aliases" in line)
    assert "'walker': 'pedestrian'}" in aliases and aliases.rstrip().endswith("│ default │")
    assert "│ 'rule'" in next(line for line in lines if "agent.planner " in line), "values show as their repr"


def test_config_spec_rows_are_the_effective_values() -> None:
    spec = config_spec(load_config(None))
    row = next(r for r in spec.rows if r["key"] == "agent.planner_classes")
    assert row == {"key": "agent.planner_classes", "value": ("car",), "source": "default"}
    assert spec.cells()[[r["key"] for r in spec.rows].index("agent.planner_classes")][1] == "('car',)"


def test_schema_shows_bracketed_types() -> None:
    # Regression: cells were rich markup, so the type timestamp[us, UTC] printed as "timestamp".
    res = CliRunner().invoke(cli, ["schema", "episodes"])
    assert res.exit_code == 0, res.output
    assert "timestamp[us, UTC]" in res.output


def test_schema_piped_cuts_no_description() -> None:
    # Before, piped output was laid out for 80 columns: "'<architecture>@<c…" and descriptions over 3-5 lines.
    res = CliRunner().invoke(cli, ["schema"])
    assert res.exit_code == 0, res.output
    lines = _lines(res.output)
    assert "…" not in res.output
    assert any("Detector profile, '<architecture>@<checkpoint>'." in line for line in lines)


def test_ingest_summary_is_markup_free_and_right_aligned(tmp_path: Path,
                                                         make_episode: Callable[..., Any]) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    written = make_episode(logs / "a.mcap", frames=20)
    store = tmp_path / "store[bold]"
    res = CliRunner().invoke(cli, ["ingest", str(logs), "--store", str(store), "--jobs", "1"])
    assert res.exit_code == 0, res.output
    lines = _lines(res.output)
    # rich may fold a title wider than its table (the tmp path is), at the space and then anywhere; piped, the
    # console does not fold at all. Either way the path must come through whole, brackets included.
    title = "".join(itertools.takewhile(lambda line: not line.startswith("┏"), lines))
    assert title.replace(" ", "") == f"store{store}".replace(" ", ""), "a store path is text, not markup"
    assert re.search(r"│ ingested +│ 1 │", res.output)
    frames = next(line for line in lines if line.startswith("│ frames "))
    assert re.fullmatch(rf"│ frames +│ +{written.frames:,} │", frames), "counts are right-aligned"


def test_status_rows_and_quarantine_reasons(monkeypatch: pytest.MonkeyPatch) -> None:
    from loopgap.pipeline import status as pipeline_status

    status = pipeline_status.StoreStatus(root=Path("/s"), rows={"episodes": 1234, "frames": 5},
                                files_by_status={"quarantined": 1},
                                quarantined=(("/logs/[a].mcap", "box column length mismatch [3 != 4]"),),
                                plan=None, has_correlations=False)
    monkeypatch.setattr(pipeline_status, "store_status", lambda root, cfg: status)
    res = CliRunner().invoke(cli, ["status", "--store", "/s"])
    assert res.exit_code == 0, res.output
    lines = _lines(res.output)
    assert lines[0] == "store /s"
    # Regression: the reason was printed as markup, so "[3 != 4]" and the file name "[a]" vanished.
    assert "  quarantined /logs/[a].mcap: box column length mismatch [3 != 4]" in lines
    assert re.search(r"│ episodes +│ 1,234 │", res.output) and re.search(r"│ frames +│     5 │", res.output)
    assert [r["rows"] for r in rows_spec("/s", status.rows).rows] == [1234, 5], "machine rows keep the numbers"


def test_plural() -> None:
    assert [plural(n, "route") for n in (0, 1, 2)] == ["0 routes", "1 route", "2 routes"]


def test_simulate_summary_says_1_route_not_1_routes() -> None:
    # Regression: `loopgap simulate --routes 1` printed "1 models x 1 routes".
    result = SimulationResult(out_dir="o", episodes=(), models=("perfect",), wall_s=1.0, frames=10,
                              params={"models": 1, "routes": 1, "route_length_m": 50.0, "hz": 10.0, "seed": 0})
    assert summary_spec(result).title == "0 episodes: 1 model x 1 route x 50.0 m at 10.0 Hz, seed 0"


def test_status_shows_the_files_a_query_opens(monkeypatch: pytest.MonkeyPatch) -> None:
    from loopgap.pipeline import status as pipeline_status

    status = pipeline_status.StoreStatus(root=Path("/s"), rows={"episodes": 40, "frames": 5, "model_metrics": 1},
                                files_by_status={"ok": 40}, quarantined=(), plan=None, has_correlations=False,
                                files={"episodes": (2, 1), "frames": (0, 5), "model_metrics": (0, 1)})
    monkeypatch.setattr(pipeline_status, "store_status", lambda root, cfg: status)
    res = CliRunner().invoke(cli, ["status", "--store", "/s"])
    assert res.exit_code == 0, res.output
    assert re.search(r"│ episodes +│ +40 │ 2 packs, 1 part +│", res.output), res.output
    assert re.search(r"│ frames +│ +5 │ 5 parts +│", res.output)
    assert re.search(r"│ model_metrics +│ +1 │ 1 part +│", res.output)
