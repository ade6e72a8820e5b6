"""``kill -9`` of ``loopgap ingest``, ``ingest --replace`` and ``recompute`` at random points (issue 11).

Each kill lands at a random time inside the command's working phase: from the moment the process holds the
store's lock (seen in ``/proc/locks``, without touching the lock) to the time a clean run of the same command
took. After the kill the store is checked as it stands, before anything heals it: every Parquet file is
whole, and every visible episode has its manifest entry and all its parts. Then the command is run again
and the store must equal the store of a clean run byte for byte, except for what is legitimately
run-specific: ``ingested_at`` (in ``episodes`` and in manifest entries) and the DuckDB catalog file (see
``snapshot`` in conftest.py). CI kills each command once; ``LOOPGAP_FUZZ=full`` makes 50 kills in all.

Also: two ``recompute --force`` runs give byte-identical derived files (issue 11, defect 11).
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pyarrow.parquet as pq
import pytest

from loopgap.store.layout import part_path
from loopgap.store.manifest import Manifest

pytestmark = pytest.mark.slow

KILLS_FULL = 50
MODES = ("ingest", "replace", "recompute")


def _command(mode: str, store: Path, logs: list[Path]) -> list[str]:
    exe = Path(sys.executable).with_name("loopgap")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "loopgap"]
    if mode == "recompute":
        return [*cmd, "--config", str(_fast_config(store.parent)), "recompute", "--store", str(store)]
    return [*cmd, "ingest", *map(str, logs), "--store", str(store), *(["--replace"] if mode == "replace" else [])]


#: Few resamples and one small figure format: the job's report stage with the defaults was most of each
#: recompute's time, and what is checked is the store and the report's publication, not the figures.
FAST_CONFIG = "[correlate]\nn_resamples = 100\n[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n"


def _fast_config(folder: Path) -> Path:
    path = folder / "fast.toml"
    if not path.is_file():
        path.write_text(FAST_CONFIG)
    return path


def _alive_in_group(pgid: int) -> list[int]:
    """Processes of group ``pgid`` that still run (zombies do not: nothing here may reap them)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2:].split()  # state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _holds_lock(pid: int) -> bool:
    """Whether ``pid`` holds a flock (the store's lock is the only one loopgap takes)."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return False
    return any(line.split()[1:2] == ["FLOCK"] and str(pid) in line.split()[4:5] for line in text.splitlines())


def _run(mode: str, store: Path, logs: list[Path], *, kill_after: float | None = None) -> tuple[float, bool, bool]:
    """Run a command; with ``kill_after``, SIGKILL it that long after it takes the lock.

    The command runs in a session of its own, so that what it leaves running after the kill (its worker
    pool's processes) can be seen, and then ended, as a group.

    Returns:
        The working-phase duration (from the lock to the exit or the kill), whether the kill landed before
        the process ended on its own, and whether processes it started outlived it.
    """
    env = {**os.environ, "COLUMNS": "200"}
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(_command(mode, store, logs), env=env, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
        t_lock = None
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if _holds_lock(proc.pid):
                t_lock = time.monotonic()
                break
            time.sleep(0.002)
        t_lock = t_lock or time.monotonic()
        if kill_after is None:
            proc.wait(timeout=300)
            err.seek(0)
            text = err.read()
            assert proc.returncode == 0, f"{mode}: exit {proc.returncode}: {text[-800:]}"
            assert "Traceback" not in text, text
            return time.monotonic() - t_lock, False, False
        time.sleep(max(0.0, t_lock + kill_after - time.monotonic()))
        landed = proc.poll() is None
        if landed:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        took = time.monotonic() - t_lock
        # What the command started must go with it (loopgap._procs.die_with_parent): give the kernel and the
        # forkserver a moment, then count and end whatever of the group is left.
        until = time.monotonic() + 3.0
        while (orphans := bool(_alive_in_group(proc.pid))) and time.monotonic() < until:
            time.sleep(0.05)
        if orphans:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # the group of the process just killed: only what it started
        return took, landed, orphans


def _half_visible(root: Path) -> list[str]:
    """What a reader could see half-done in a store left by a kill (read only: nothing is healed)."""
    out = []
    for p in sorted(root.rglob("*.parquet")):
        try:
            pq.ParquetFile(p).metadata  # noqa: B018 - raises on a partial file
        except Exception as exc:  # noqa: BLE001 - any failure to read it is the finding
            out.append(f"{p.relative_to(root)} is not a whole Parquet file: {exc}")
    entries = Manifest(root).entries
    for p in sorted((root / "tables" / "episodes").glob("*/*.parquet")):
        e = entries.get(p.stem)
        if e is None or e.status == "quarantined":
            out.append(f"episode {p.stem[:12]} is visible without its manifest entry")
            continue
        missing = [t for t, m in e.parts if not part_path(root, t, e.source_id, {"model": m}).is_file()]
        if missing:
            out.append(f"episode {p.stem[:12]} is visible without its parts {missing}")
    return out


@pytest.fixture(scope="module")
def kill_setup(fuzz_kit: SimpleNamespace, good_logs: list[Any], tmp_path_factory: pytest.TempPathFactory
               ) -> SimpleNamespace:
    """Logs, base stores and the clean result of each command, with its working-phase duration."""
    kit = fuzz_kit
    root = tmp_path_factory.mktemp("kill")
    logs = [g.path for g in good_logs]
    # Re-recorded episodes: the same (model, route, repetition) as three of the logs, other content.
    again = kit.simulate(root / "again", models="3", routes=1, seed=3)
    base = {"ingest": root / "base_empty", "replace": root / "base_replace", "recompute": root / "base_recompute"}
    base["ingest"].mkdir()
    for b in ("replace", "recompute"):
        _run("ingest", base[b], logs)
    batch = {"ingest": logs, "replace": again, "recompute": []}
    clean, work_s = {}, {}
    for mode in MODES:
        store = root / f"clean_{mode}"
        shutil.copytree(base[mode], store)
        work_s[mode], _, _ = _run(mode, store, batch[mode])
        clean[mode] = kit.snapshot(store)
    return SimpleNamespace(root=root, base=base, batch=batch, clean=clean, work_s=work_s)


@pytest.mark.long
def test_sigkill_at_random_points_then_rerun_matches_a_clean_run(fuzz_kit: SimpleNamespace,
                                                                 kill_setup: SimpleNamespace) -> None:
    kit, ks = fuzz_kit, kill_setup
    rng = random.Random(int(os.environ.get("LOOPGAP_FUZZ_SEED", "11")))
    n = KILLS_FULL if kit.FULL else len(MODES)
    counts: Counter[str] = Counter()
    failures: list[str] = []
    for i in range(n):
        mode = MODES[i % len(MODES)]
        store = ks.root / f"killed_{i:03d}"
        shutil.copytree(ks.base[mode], store)
        after = rng.uniform(0.0, ks.work_s[mode])
        _, landed, orphans = _run(mode, store, ks.batch[mode], kill_after=after)
        counts["left processes running"] += orphans
        if orphans:
            failures.append(f"kill {i} ({mode}, {after:.3f} s after the lock): processes it started outlived it")
        counts["kills"] += 1
        counts[f"kills of {mode}"] += 1
        counts["landed before the end" if landed else "ended before the kill"] += 1
        problems = _half_visible(store)
        if problems:
            counts["half-visible states"] += 1
            failures.append(f"kill {i} ({mode}, {after:.3f} s after the lock): {problems[:3]}")
        _run(mode, store, ks.batch[mode])
        diff = kit.snapshot_diff(ks.clean[mode], kit.snapshot(store))
        problems = kit.store_problems(store) if mode != "recompute" else []
        if diff or problems:
            counts["reruns unlike a clean run"] += 1
            failures.append(f"kill {i} ({mode}, {after:.3f} s after the lock), rerun: {(diff + problems)[:4]}")
        shutil.rmtree(store, ignore_errors=True)
    kit.TOTALS.add("kill -9", **{k: counts[k] for k in ("kills", "half-visible states", "left processes running",
                                                         "reruns unlike a clean run")})
    report = (f"{n} kills (work phase: " + ", ".join(f"{m} {s:.2f} s" for m, s in ks.work_s.items()) + "); "
              + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    print(report)
    if failures:
        pytest.fail(report + "\n" + "\n".join(failures[:10]), pytrace=False)


def test_two_forced_recomputes_give_identical_derived_files(fuzz_kit: SimpleNamespace,
                                                           kill_setup: SimpleNamespace) -> None:
    """Issue 11, defect 11: ``recompute --force`` twice, every derived file byte for byte the same."""
    kit, ks = fuzz_kit, kill_setup
    store = ks.root / "forced"
    shutil.copytree(ks.root / "clean_recompute", store)
    first = {k: v for k, v in kit.snapshot(store).items() if k.startswith("derived")}
    r = kit.loopgap_cli("--config", str(_fast_config(ks.root)), "recompute", "--store", str(store), "--force",
                        timeout=300)
    assert r.returncode == 0, r.stderr
    diff = kit.snapshot_diff(first, {k: v for k, v in kit.snapshot(store).items() if k.startswith("derived")})
    assert not diff, diff
