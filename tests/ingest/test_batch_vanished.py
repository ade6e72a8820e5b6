"""Issue 11, defect 5: a file removed between the walk and its processing is skipped with a warning.

Before the fix, ``_process`` called ``stat()`` outside its ``try``; the ``FileNotFoundError`` was re-raised in the
parent and ended the whole batch with a traceback (4 of 12 runs). The removal is placed deterministically here:
after the walk, just before a file's worker is handed it (in the parent's pool at ``--jobs 2``).
"""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path
from typing import Any

import orjson
import pytest
from click.testing import CliRunner

from loopgap import _procs
from loopgap.cli import cli
from loopgap.cli import ingest as ingest_cmd
from loopgap.ingest import ingest_paths
from loopgap.ingest import run as ingest_run
from loopgap.ingest import workers as ingest_workers
from loopgap.store import open_store
from loopgap.store.layout import TMP_SUFFIX

if "ingest" not in cli.commands:
    cli.add_command(ingest_cmd.command)


def _leaderboard(path: Path) -> None:
    record = {"route_id": "RouteScenario_1", "status": "Completed", "scores": {
        "score_composed": 50.0, "score_route": 100.0, "score_penalty": 0.5},
        "infractions": {"collisions_vehicle": ["x"]}, "meta": {"route_length": 100.0}}
    path.write_bytes(orjson.dumps({"_checkpoint": {"records": [record]}}))


@pytest.fixture
def batch(tmp_path: Path, make_episode: Any) -> Path:
    d = tmp_path / "in" / "pointpillars@80h"
    d.mkdir(parents=True)
    for k in range(4):
        make_episode(d / f"ep{k}.mcap", route_id=k, seed=k)
    shutil.copyfile(d / "ep1.mcap", d / "ep1-copy.mcap")
    _leaderboard(d / "results.json")
    return d


def _remove_when_handed_out(monkeypatch: pytest.MonkeyPatch, victims: set[str], jobs: int) -> None:
    """Delete each victim just before the run hands it to a worker (after the walk and the parent's stat)."""
    if jobs == 1:
        original = ingest_workers.process

        def process(path: str, *args: Any) -> Any:
            for v in list(victims):
                Path(v).unlink()
                victims.discard(v)
            return original(path, *args)

        monkeypatch.setattr(ingest_workers, "process", process)
        return

    class RemovingPool(_procs._Pool):
        def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Any:
            for v in list(victims):
                Path(v).unlink()
                victims.discard(v)
            return super().submit(fn, *args, **kwargs)

    monkeypatch.setattr(_procs, "_Pool", RemovingPool)


def _check(report: Any, root: Path, gone: list[Path], ingested: list[str]) -> None:
    by_name = {Path(f.path).name: f for f in report.files}
    for p in gone:
        f = by_name[p.name]
        assert f.action == "vanished", f
        assert f.error == f"{p}: vanished before it was read (removed or renamed while ingest ran); skipped"
    assert sorted(n for n, f in by_name.items() if f.action == "ingested") == sorted(ingested)
    assert report.exit_code == 3
    assert [p for p in root.rglob(f"*{TMP_SUFFIX}")] == []
    store = open_store(root)
    paths = {r["path"] for r in store.sql("select path from manifest").to_pylist()}
    assert not paths & {str(p) for p in gone}, "nothing is recorded of a file that was never read"


@pytest.mark.parametrize("jobs", [1, 2])
def test_file_removed_before_its_worker_reads_it_11(tmp_path: Path, batch: Path, jobs: int,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    gone = [batch / "ep2.mcap"]
    if jobs == 1:
        gone.append(batch / "results.json")  # read by the parent after the logs
    _remove_when_handed_out(monkeypatch, {str(p) for p in gone}, jobs)
    root = tmp_path / "store"
    report = ingest_paths([batch.parent], root, jobs=jobs)
    ingested = ["ep0.mcap", "ep1-copy.mcap", "ep3.mcap"] + ([] if jobs == 1 else ["results.json"])
    _check(report, root, gone, ingested)
    assert report.count("duplicate") == 1
    # The next run finds everything stored and the removed file gone: nothing left to warn about.
    monkeypatch.undo()
    again = ingest_paths([batch.parent], root, jobs=jobs)
    assert again.exit_code == 0 and again.count("ingested") == 0


@pytest.mark.parametrize("jobs", [1, 2])
def test_copy_is_ingested_when_the_first_of_its_copies_vanishes_11(tmp_path: Path, batch: Path, jobs: int,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    gone = [batch / "ep1-copy.mcap"]  # sorts before ep1.mcap, so it is the copy sent to a worker
    _remove_when_handed_out(monkeypatch, {str(p) for p in gone}, jobs)
    root = tmp_path / "store"
    report = ingest_paths([batch.parent], root, jobs=jobs)
    _check(report, root, gone, ["ep0.mcap", "ep1.mcap", "ep2.mcap", "ep3.mcap", "results.json"])
    assert report.count("duplicate") == 0


def test_file_removed_after_the_walk_11(tmp_path: Path, batch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    walk = ingest_run.walk
    gone = [batch / "ep0.mcap", batch / "results.json"]

    def walk_then_remove(paths: list[str | Path]) -> Any:
        found = walk(paths)
        for p in gone:
            p.unlink()
        return found

    monkeypatch.setattr(ingest_run, "walk", walk_then_remove)
    root = tmp_path / "store"
    res = CliRunner().invoke(cli, ["ingest", str(batch.parent), "--store", str(root), "--jobs", "2"])
    assert res.exit_code == 3, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    lines = [ln for ln in res.output.splitlines() if ln.startswith("vanished ")]
    assert lines == [f"vanished {p}: vanished before it was read (removed or renamed while ingest ran); skipped"
                     for p in gone]
    assert open_store(root).sql("select count(*) as n from episodes").to_pylist() == [{"n": 3}]


def test_a_killed_worker_ends_no_batch_11(tmp_path: Path, batch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The same path as a vanished file's error once was: whatever a worker raises reaches the parent. A worker
    # killed outright breaks the pool; the files it leaves are reported and the next run ingests them.
    class KillingPool(_procs._Pool):
        submitted = 0

        def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Any:
            KillingPool.submitted += 1
            if KillingPool.submitted == 3:
                os.kill(next(iter(self._processes)), signal.SIGKILL)
            return super().submit(fn, *args, **kwargs)

    monkeypatch.setattr(_procs, "_Pool", KillingPool)
    root = tmp_path / "store"
    res = CliRunner().invoke(cli, ["ingest", str(batch.parent), "--store", str(root), "--jobs", "2"])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    died = [ln for ln in res.output.splitlines() if "a worker process died" in ln]
    assert died and all(ln.startswith("quarantined ") for ln in died), res.output
    assert res.exit_code == 3
    monkeypatch.undo()
    again = ingest_paths([batch.parent], root, jobs=2)
    assert again.exit_code == 0
    assert open_store(root).sql("select count(*) as n from episodes").to_pylist() == [{"n": 4}]
    assert [p for p in root.rglob(f"*{TMP_SUFFIX}")] == []
