"""``kill -9`` during ingest leaves a consistent store, and a rerun finishes the job."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from loopgap.ingest import ingest_paths
from loopgap.store import open_store
from loopgap.store.layout import table_files
from loopgap.store.manifest import Manifest
from loopgap.store.schemas import BASE_TABLES

_SCRIPT = "import sys; from loopgap.ingest import ingest_paths; ingest_paths([sys.argv[1]], sys.argv[2], jobs=1)"


def _consistent(root: Path) -> None:
    """Every visible part is a whole Parquet file owned by a manifest entry (after healing, nothing else)."""
    owned = {e.source_id for e in Manifest(root).entries.values()}
    for table in BASE_TABLES:
        for part in table_files(root, table):
            pq.ParquetFile(part).metadata  # noqa: B018 - raises on a partial file
            assert part.stem in owned or table != "episodes", part


def test_sigkill_mid_ingest_then_rerun_finishes(tmp_path: Path, make_episode: Any) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    for i in range(16):
        make_episode(logs / f"ep{i:02d}.mcap", route_id=i, frames=60, seed=i, max_boxes=20)
    root = tmp_path / "store"
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT, str(logs), str(root)], env={**os.environ})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        mdir = root / "manifest"
        if mdir.is_dir() and len(list(mdir.glob("*.json"))) >= 3:
            break
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((root / "manifest").glob("*.json")))
    assert 3 <= done < 16, "the kill should land mid-run"
    _consistent(root)
    # Episodes visible through the catalog are exactly the committed ones (episodes is renamed last).
    rerun = ingest_paths([logs], root)
    assert rerun.count("skipped") >= 3
    assert rerun.count("skipped") + rerun.count("ingested") == 16
    _consistent(root)
    clean = tmp_path / "clean"
    ingest_paths([logs], clean)
    a, b = open_store(root).row_counts(), open_store(clean).row_counts()
    assert a == b
    assert a["episodes"] == 16
