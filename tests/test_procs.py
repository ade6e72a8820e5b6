"""``loopgap._procs.process_pool``: the one way loopgap makes a worker pool (issue 12)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from loopgap._procs import START_METHOD, process_pool

# A command that starts a one-worker pool, prints the worker's pid and waits to be killed.
_COMMAND = """
import os, sys, time
from loopgap._procs import process_pool
with process_pool(1) as pool:
    print(pool.submit(os.getpid).result(), flush=True)
    time.sleep(600)
"""


def test_workers_come_from_the_forkserver_and_run_the_initializer(tmp_path: Path) -> None:
    assert START_METHOD == "forkserver"
    with process_pool(2, initializer=os.chdir, initargs=(str(tmp_path),), preload=["loopgap._procs"]) as pool:
        parents = {pool.submit(os.getppid).result() for _ in range(4)}
        cwd = pool.submit(os.getcwd).result()
    assert os.getpid() not in parents, "a forked worker's parent would be this process"
    assert cwd == str(tmp_path)


def test_a_worker_exits_with_its_killed_command() -> None:
    with subprocess.Popen([sys.executable, "-c", _COMMAND], stdout=subprocess.PIPE, text=True) as proc:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
    deadline = time.monotonic() + 60  # the worker notices at once (pidfd); the bound only stops a hang
    while time.monotonic() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"worker {worker} outlived its command")
