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


# A command whose pool worker reports its pid and then works for a while; the command waits for the result.
_GROUP = """
import os, sys, time
from loopgap._procs import process_pool
with process_pool(1) as pool:
    print(pool.submit(os.getpid).result(), flush=True)
    fut = pool.submit(time.sleep, 2.0)
    time.sleep(0.3)
    fut.result()
    print("done", flush=True)
"""


def test_a_signal_to_the_process_group_leaves_the_workers_to_the_command() -> None:
    # Ctrl-C signals the terminal's process group, systemd's stop the whole service. A worker that died of
    # it broke the pool (BrokenProcessPool), so `loopgap schedule` failed instead of stopping after its
    # stage. Here the command has a handler of its own, as schedule has (a Python handler, not SIG_IGN: an
    # ignored signal would stay ignored across the forkserver's exec and hide the bug), and its task completes.
    code = "import signal; signal.signal(signal.SIGINT, lambda *a: None); signal.signal(signal.SIGTERM, " \
           "lambda *a: None)\n" + _GROUP
    with subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as proc:
        assert proc.stdout is not None
        int(proc.stdout.readline())
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and out.strip() == "done", err


def test_leaving_the_pool_by_an_exception_cancels_the_queued_tasks(tmp_path: Path) -> None:
    # Ctrl-C of an ingest with 500 queued files must not run all 500 first: only the running task finishes.
    marks = tmp_path / "marks"
    marks.mkdir()
    t0 = time.monotonic()
    try:
        with process_pool(1) as pool:
            futures = [pool.submit(_mark_after, str(marks / str(i)), 0.2) for i in range(20)]
            futures[0].result()
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert len(list(marks.iterdir())) < 5 and time.monotonic() - t0 < 3.0


def _mark_after(path: str, delay: float) -> None:
    time.sleep(delay)
    Path(path).touch()
