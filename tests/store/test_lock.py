"""The store lock (issue 15): a second writer's one-line error names the holder, ``wait=True`` waits for it,
a process may take its own lock again, and a killed holder leaves nothing stale.

The holders run in other processes: a flock belongs to an open file description, and this process's own
holds are re-entrant, so only another process can hold the lock against this one.
"""

from __future__ import annotations

import fcntl
import multiprocessing
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace

import pytest

from loopgap.errors import StoreError
from loopgap.store.lock import holder_line, store_lock

SRC = Path(__file__).resolve().parents[2] / "src"
# Takes the lock, says so on stdout, then holds it for argv[2] seconds (or until killed). With argv[3] ==
# "raw" it takes the bare flock, as a holder does in the instant before it has written who it is.
HOLDER = """\
import fcntl, sys, time
from pathlib import Path
from loopgap.store.lock import store_lock
root, hold = Path(sys.argv[1]), float(sys.argv[2])
if sys.argv[3:] == ["raw"]:
    root.mkdir(parents=True, exist_ok=True)
    fh = open(root / ".lock", "a+b")
    fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
    print("held", flush=True)
    time.sleep(hold)
else:
    with store_lock(root):
        print("held", flush=True)
        time.sleep(hold)
        (root.parent / "releasing").write_text("")
"""


@pytest.fixture
def holder(tmp_path: Path) -> Iterator[SimpleNamespace]:
    """``start(root, hold_s, raw=False)``: a holder process with the lock taken (returns the Popen)."""
    script = tmp_path / "holder.py"
    script.write_text(HOLDER)
    procs: list[subprocess.Popen[str]] = []

    def start(root: Path, hold_s: float, raw: bool = False) -> subprocess.Popen[str]:
        args = [sys.executable, str(script), str(root), str(hold_s), *(["raw"] if raw else [])]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": str(SRC)})
        procs.append(proc)
        assert proc.stdout is not None and proc.stdout.readline() == "held\n", "the holder did not start"
        return proc

    yield SimpleNamespace(start=start, script=script)
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()


def _free_elsewhere(root: Path) -> bool:
    """Whether another process can take the lock now (a bare flock, as any other writer would)."""
    code = ("import fcntl, sys\nfh = open(sys.argv[1], 'a+b')\n"
            "try:\n    fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n"
            "    sys.exit(3)\n")
    return subprocess.run([sys.executable, "-c", code, str(root / ".lock")], check=False, timeout=60).returncode == 0


def test_a_busy_lock_is_one_line_naming_the_holder(tmp_path: Path, holder: SimpleNamespace) -> None:
    root = tmp_path / "store"
    proc = holder.start(root, 60)
    with pytest.raises(StoreError) as err, store_lock(root):
        pytest.fail("took a lock another process holds")
    message = str(err.value)
    m = re.fullmatch(r"store (.+): another loopgap process is writing this store: pid (\d+) on host '(.+)' "
                     r"since (\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ) \((.+)\); pass --wait to wait for it", message)
    assert m is not None, message
    assert m[1] == str(root) and int(m[2]) == proc.pid and m[3] == socket.gethostname()
    since = datetime.strptime(m[4], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=UTC)
    assert abs((datetime.now(UTC) - since).total_seconds()) < 60, "since is the holder's start, in UTC"
    assert m[5] == shlex.join(["holder.py", str(root), "60"]), "the command line, script name first"


def test_the_cli_says_who_holds_the_lock_in_one_line(tmp_path: Path, holder: SimpleNamespace,
                                                     store_kit: SimpleNamespace) -> None:
    root = tmp_path / "store"
    proc = holder.start(root, 60)
    code, out = store_kit.cli("recompute", "--store", str(root))
    lines = out.strip().splitlines()
    assert code == 1 and len(lines) == 1, out
    assert f"is writing this store: pid {proc.pid} on host {socket.gethostname()!r}" in lines[0]


def test_a_holder_that_wrote_nothing_yet_is_another_process(tmp_path: Path, holder: SimpleNamespace) -> None:
    root = tmp_path / "store"
    holder.start(root, 60, raw=True)
    with pytest.raises(StoreError, match=r"writing this store: held by another process; pass --wait"), \
            store_lock(root):
        pass
    (root / ".lock").write_bytes(b'{"pid": "x", "host": 1}')
    assert holder_line(root / ".lock") == "held by another process", "a record of the wrong types says nothing"


def test_wait_takes_the_lock_when_the_holder_lets_go(tmp_path: Path, holder: SimpleNamespace) -> None:
    root = tmp_path / "store"
    holder.start(root, 1.0)
    t0 = time.monotonic()
    with store_lock(root, wait=True, poll_s=0.02):
        waited = time.monotonic() - t0
        assert (tmp_path / "releasing").exists(), "the lock was taken while the holder still had it"
        assert holder_line(root / ".lock").startswith(f"pid {os.getpid()} "), "the new holder records itself"
    assert 0.5 < waited < 30, waited


def test_the_lock_is_reentrant_within_a_process(tmp_path: Path) -> None:
    root = tmp_path / "store"
    (tmp_path / "alias").symlink_to(root.name)
    with store_lock(root):
        with store_lock(root), store_lock(tmp_path / "alias"):  # the same lock file, spelled another way
            assert not _free_elsewhere(root)
        assert not _free_elsewhere(root), "leaving the inner block released the outer one's lock"
        assert holder_line(root / ".lock").startswith(f"pid {os.getpid()} on host ")
    assert _free_elsewhere(root)
    assert (root / ".lock").read_bytes() == b"", "a released lock names no holder"


def _child_takes_lock(root: Path) -> None:
    try:
        with store_lock(root):
            os._exit(0)
    except StoreError as exc:
        os._exit(3 if f"pid {os.getppid()} " in str(exc) else 4)


def test_a_forked_child_does_not_inherit_the_reentry(tmp_path: Path) -> None:
    # A fork shares the parent's descriptor, so "this process holds it" must not carry over: the child is
    # another writer, and the parent's work is not its own.
    root = tmp_path / "store"
    with store_lock(root):
        child = multiprocessing.get_context("fork").Process(target=_child_takes_lock, args=(root,))
        child.start()
        child.join(timeout=60)
    assert child.exitcode == 3, f"the child took its parent's lock or failed otherwise (exit {child.exitcode})"


def test_a_killed_holder_leaves_no_stale_lock(tmp_path: Path, holder: SimpleNamespace) -> None:
    root = tmp_path / "store"
    proc = holder.start(root, 600)
    assert holder_line(root / ".lock").startswith(f"pid {proc.pid} ")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert holder_line(root / ".lock").startswith(f"pid {proc.pid} "), "the dead holder's record stays..."
    with store_lock(root):  # ...but the flock died with it
        assert holder_line(root / ".lock").startswith(f"pid {os.getpid()} "), "...and is replaced"


def test_a_failing_block_releases_the_lock(tmp_path: Path) -> None:
    root = tmp_path / "store"
    with pytest.raises(RuntimeError), store_lock(root):
        raise RuntimeError("boom")
    assert _free_elsewhere(root)
    with store_lock(root), store_lock(root):  # and this process may take it again
        pass


def test_a_bare_flock_elsewhere_really_blocks(tmp_path: Path) -> None:
    # The check the tests above rely on: _free_elsewhere sees a lock this process took without store_lock.
    root = tmp_path / "store"
    root.mkdir()
    with open(root / ".lock", "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        assert not _free_elsewhere(root)
    assert _free_elsewhere(root)


def test_ingest_waits_with_wait_and_refuses_without(tmp_path: Path, holder: SimpleNamespace,
                                                    store_kit: SimpleNamespace) -> None:
    # The lock message says "pass --wait"; ingest takes it as recompute does.
    root, logs = tmp_path / "store", store_kit.make_logs(tmp_path / "logs")
    holder.start(root, 60)
    code, out = store_kit.cli("ingest", str(logs), "--store", str(root))
    assert code == 1 and "pass --wait to wait for it" in out, out
    holder.start(tmp_path / "store2", 1.0)
    code, out = store_kit.cli("ingest", str(logs), "--store", str(tmp_path / "store2"), "--wait")
    assert code == 0 and (tmp_path / "releasing").exists(), out
