"""``loopgap report`` on a store that changed since the last recompute (issue 13): one line on stderr, a
banner in the terminal output and in report.html; none when the store is up to date."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.config import ReportConfig
from loopgap.ingest import ingest_paths
from loopgap.report import render_report
from loopgap.report.html import STALE_HEADLINE

MODELS = ("a@1", "b@1", "c@1")


def _store(tmp_path: Path, make_episode: Any) -> Path:
    for i, model in enumerate(MODELS):
        for route in (0, 1):
            p = tmp_path / "logs" / model / f"r{route}.mcap"
            p.parent.mkdir(parents=True, exist_ok=True)
            make_episode(p, model=model, route_id=route, seed=10 * i + route, driving_score=30.0 + 20 * i + route)
    ingest_paths([tmp_path / "logs"], tmp_path / "store")
    return tmp_path / "store"


def _report(root: Path, out: Path, toml: Path) -> Any:
    return CliRunner().invoke(cli, ["--config", str(toml), "report", "--store", str(root),
                                                     "--out", str(out)])


def test_report_warns_when_the_store_is_not_recomputed(tmp_path: Path, make_episode: Any) -> None:
    root = _store(tmp_path, make_episode)
    toml = tmp_path / "loopgap.toml"
    toml.write_text("[correlate]\nn_resamples = 50\n[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n")
    assert CliRunner().invoke(cli, ["--config", str(toml), "recompute", "--store", str(root)]).exit_code == 0
    fresh = _report(root, tmp_path / "r1", toml)
    assert fresh.exit_code == 0, fresh.output
    assert "not recomputed" not in fresh.stderr and "Not up to date" not in fresh.stdout
    assert 'class="stale"' not in (tmp_path / "r1" / "report.html").read_text()

    # A leaderboard run of one model arrives after the recompute: its outcomes change the aggregates.
    doc = {"_checkpoint": {"records": [
        {"route_id": f"RouteScenario_{r}", "status": "Completed", "infractions": {}, "meta": {},
         "scores": {"score_composed": 5.0, "score_route": 100.0, "score_penalty": 0.05}} for r in (0, 1)]}}
    board = tmp_path / "boards" / "a@1" / "results.json"
    board.parent.mkdir(parents=True)
    board.write_text(json.dumps(doc))
    os.utime(board, ns=(1_700_000_000 * 10**9,) * 2)
    ingest_paths([tmp_path / "boards"], root)
    stale = _report(root, tmp_path / "r2", toml)
    assert stale.exit_code == 0, stale.output
    lines = [line for line in stale.stderr.splitlines() if "not recomputed" in line]
    assert len(lines) == 1 and lines[0].startswith("loopgap: warning: ") and "run `loopgap recompute`" in lines[0]
    assert "outcomes changed since the last recompute (1 source added)" in lines[0]
    assert STALE_HEADLINE in stale.stdout and "aggregate, correlate: outcomes changed" in stale.stdout
    page = (tmp_path / "r2" / "report.html").read_text()
    assert 'class="stale"' in page and "outcomes changed since the last recompute (1 source added)" in page


def test_render_report_banner_only_when_stale(tmp_path: Path, study: Any, table: Any) -> None:
    cfg = ReportConfig(figure_formats=("png",), figure_dpi=50)  # the banner is the test, not the figures
    render_report(table, study, tmp_path / "a", cfg)
    render_report(table, study, tmp_path / "b", cfg, stale=["3 episode(s) to compute (by stage: match 3)"])
    assert 'class="stale"' not in (tmp_path / "a" / "report.html").read_text()
    page = (tmp_path / "b" / "report.html").read_text()
    assert page.index('class="stale"') < page.index('id="findings"'), "the banner comes before the findings"
    assert "3 episode(s) to compute (by stage: match 3)" in page
