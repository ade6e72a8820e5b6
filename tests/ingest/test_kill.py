"""``kill -9`` during ingest leaves a consistent store, and a rerun finishes the job.

The command kills itself at a chosen step of one episode's commit, so each state a crash can leave is met
on every run, whatever the machine's load: the episode staged (temporary parts only), half renamed (some
parts in place, ``episodes`` not yet), and wholly renamed without its manifest entry.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from loopgap.ingest import ingest_paths
from loopgap.store import open_store, packs
from loopgap.store.layout import TMP_SUFFIX, table_files
from loopgap.store.manifest import Manifest
from loopgap.store.schemas import BASE_TABLES

#: Logs in the batch, and the one whose commit is killed (1-based, in path order).
N_LOGS, KILLED = 6, 4

# Ingest, killing this process (SIGKILL: no handler, no cleanup) at ``point`` of the KILLED-th commit.
_SCRIPT = """
import os, signal, sys
import loopgap.ingest.commit as commit_mod
from loopgap.ingest import ingest_paths

logs, root, point, killed = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
real, calls = commit_mod.commit, []

def commit(parts):
    parts = list(parts)
    calls.append(1)
    if len(calls) == killed:
        if point == "half-renamed":
            real(parts[:1])
        elif point == "renamed":
            real(parts)
        os.kill(os.getpid(), signal.SIGKILL)
    return real(parts)

commit_mod.commit = commit
ingest_paths([logs], root, jobs=1)
"""


def _parts(root: Path) -> dict[str, set[str]]:
    """The ids of every visible part (loose, or a member of a pack) by table; each file must be whole Parquet."""
    out = {}
    for table in BASE_TABLES:
        for part in table_files(root, table):
            pq.ParquetFile(part).metadata  # noqa: B018 - raises on a partial file
        out[table] = set(packs.locations(root, table))
    return out


@pytest.fixture(scope="module")
def batch(tmp_path_factory: pytest.TempPathFactory, make_episode: Any) -> tuple[Path, dict[str, int]]:
    """The logs, and the row counts of a store that ingested them without a kill."""
    logs = tmp_path_factory.mktemp("kill") / "logs"
    logs.mkdir()
    for i in range(N_LOGS):
        make_episode(logs / f"ep{i:02d}.mcap", route_id=i, frames=60, seed=i, max_boxes=20)
    clean = logs.parent / "clean"
    ingest_paths([logs], clean)
    return logs, open_store(clean).row_counts()


@pytest.mark.parametrize("point", ["staged", "half-renamed", "renamed"])
def test_sigkill_mid_ingest_then_rerun_finishes(tmp_path: Path, batch: tuple[Path, dict[str, int]],
                                                point: str) -> None:
    logs, clean_rows = batch
    root = tmp_path / "store"
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(logs), str(root), point, str(KILLED)],
                          env={**os.environ}, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    owned = {e.source_id for e in Manifest(root).entries.values()}
    assert len(owned) == KILLED - 1, "the episodes before the killed one are committed, it and later ones not"
    parts = _parts(root)
    orphans = set().union(*parts.values()) - owned
    # Only the killed episode's parts can lack an entry, and its episodes row is visible only once all its
    # other parts are (episodes is renamed last).
    assert len(orphans) == (point != "staged")
    assert parts["episodes"] - owned == (orphans if point == "renamed" else set())
    assert bool(list(root.rglob(f"*{TMP_SUFFIX}"))) == (point != "renamed")

    rerun = ingest_paths([logs], root)
    assert rerun.count("skipped") == KILLED - 1
    assert rerun.count("ingested") == N_LOGS - KILLED + 1
    assert not list(root.rglob(f"*{TMP_SUFFIX}")), "heal removed the killed run's temporaries"
    owned = {e.source_id for e in Manifest(root).entries.values()}
    assert set().union(*_parts(root).values()) <= owned, "every part is owned after healing"
    assert open_store(root).row_counts() == clean_rows
    assert clean_rows["episodes"] == N_LOGS
