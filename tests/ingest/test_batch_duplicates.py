"""Issue 11, defect 4: identical files in one batch are ingested once and the copies named as duplicates.

Before the fix, copies reached the workers: one worker staged the same ``source_id`` twice under one
temporary name, and committing the second copy raised ``FileNotFoundError`` (5 of 36 runs at 2 jobs, 10 of 15
at 3), leaving temporary files; at ``--jobs 1`` the 12 copies were reported as 12 "ingested".
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli import ingest as ingest_cmd
from loopgap.ingest import ingest_paths
from loopgap.store import open_store
from loopgap.store.layout import TMP_SUFFIX

if "ingest" not in cli.commands:
    cli.add_command(ingest_cmd.command)

COPIES = 12


@pytest.fixture
def batch(tmp_path: Path, make_episode: Any) -> tuple[Path, Path, list[Path]]:
    """12 copies of one log among three distinct logs (one of the same size as the copies)."""
    d = tmp_path / "in"
    d.mkdir()
    make_episode(d / "a00.mcap", model="pointpillars@80h", route_id=0, seed=1)
    copies = [d / f"copy{i:02d}.mcap" for i in range(COPIES)]
    for c in copies:
        shutil.copyfile(d / "a00.mcap", c)
    make_episode(d / "b.mcap", model="pointpillars@80h", route_id=1, seed=2)
    # Same size, other content: equal sizes alone must not make files duplicates.
    make_episode(d / "c.mcap", model="pointpillars@81h", route_id=0, seed=1)
    make_episode(d / "d.mcap", model="centerpoint@36h", route_id=2, seed=3, frames=7)
    return d, d / "a00.mcap", copies


def _temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob(f"*{TMP_SUFFIX}")]


def _check(report: Any, root: Path, first: Path, copies: list[Path]) -> None:
    by_path = {Path(f.path): f for f in report.files}
    assert by_path[first].action == "ingested"
    for c in copies:
        f = by_path[c.resolve()]
        assert f.action == "duplicate", (c, f)
        assert f.source_id == by_path[first].source_id
        assert f.error == f"{c}: same content as {first} (ingested in this run); not ingested twice"
    assert [Path(f.path).name for f in report.files if f.action == "ingested"] == ["a00.mcap", "b.mcap", "c.mcap",
                                                                                     "d.mcap"]
    assert report.count("duplicate") == COPIES
    assert report.exit_code == 0
    assert _temporaries(root) == []
    store = open_store(root)
    assert store.sql("select count(*) as n from episodes").to_pylist() == [{"n": 4}]
    assert len(store.sql("select * from manifest").to_pylist()) == 4


def test_copies_in_one_batch_at_one_job_11(tmp_path: Path, batch: tuple[Path, Path, list[Path]]) -> None:
    d, first, copies = batch
    root = tmp_path / "store"
    _check(ingest_paths([d], root, jobs=1), root, first, copies)
    # A second run reads nothing new: each copy is now skipped by its content hash, no file is ingested.
    again = ingest_paths([d], root, jobs=1)
    assert again.count("ingested") == 0 and again.exit_code == 0


@pytest.mark.parametrize("jobs", [2, 3])
def test_copies_in_one_batch_in_parallel_11(tmp_path: Path, batch: tuple[Path, Path, list[Path]], jobs: int) -> None:
    d, first, copies = batch
    # The crash was intermittent (it needed two copies in one worker's queue), so the run is repeated.
    for run in range(4):
        root = tmp_path / f"store{run}"
        _check(ingest_paths([d], root, jobs=jobs), root, first, copies)


def test_cli_names_each_duplicate_and_counts_them_11(tmp_path: Path, batch: tuple[Path, Path, list[Path]]) -> None:
    d, first, copies = batch
    res = CliRunner().invoke(cli, ["ingest", str(d), "--store", str(tmp_path / "s"), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("duplicate ")]
    assert lines == [f"duplicate {c}: same content as {first} (ingested in this run); not ingested twice"
                     for c in copies]
    summary = next(ln for ln in res.output.splitlines() if "duplicate (copy in this run)" in ln)
    assert summary.split()[-2] == str(COPIES)
