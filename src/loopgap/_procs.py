"""Worker processes: one way to start a pool, and workers that do not outlive the command that started them.

:func:`process_pool` is the one place a pool is made (ingest, recompute, simulate). Its start method is
``forkserver``, whatever the caller: ``fork`` copies the parent's threads' locks but not the threads, so a
child forked from a parent that has used polars, DuckDB, pyarrow or torch (each keeps a thread pool) can
deadlock on the first lock a dead thread held. A library caller cannot know what the parent has already run,
so no caller gets fork. The forkserver imports the ``preload`` modules once and forks each worker from that
clean, single-threaded process, so the workers start with those modules imported; the price is the server's
own start (one interpreter and the preloaded imports), paid once per command (measured in docs/ingest.md,
"Worker processes": about one import of the simulator for ``simulate --jobs``).

A ``kill -9`` of ``loopgap ingest`` or ``loopgap recompute`` left its pool running for good: the workers are
children of the forkserver, not of the command, and each holds the write end of its own task queue and of the
forkserver's "alive" pipe, so none of them ever sees the command go. They also kept the command's stderr open,
so a caller waiting on that pipe hung. Each worker therefore watches the command's pid itself
(:func:`die_with`, run by every pool's initializer) and exits with it; the forkserver and the resource tracker
then see their pipes close and exit too.
"""

from __future__ import annotations

import os
import select
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import forkserver, get_context, resource_tracker
from typing import Any

#: How often a worker looks for its command where the kernel cannot tell it (no pidfd), in s.
_POLL_S = 0.25

#: The start method of every pool (see the module docstring).
START_METHOD = "forkserver"


def die_with(pid: int) -> None:
    """Pool initializer: exit this process as soon as process ``pid`` (the command) has ended.

    Args:
        pid: The command's pid, taken in the command (``os.getpid()``) when the pool is made.
    """
    try:
        fd: int | None = os.pidfd_open(pid)  # readable once the process has ended (Linux >= 5.3)
    except (AttributeError, OSError):
        fd = None

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while True:
                try:
                    os.kill(pid, 0)
                except (ProcessLookupError, PermissionError):
                    break  # gone, or the pid now belongs to another user's process: the command has ended
                time.sleep(_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="loopgap-die-with-command", daemon=True).start()


def _start_worker(command_pid: int, initializer: Callable[..., object] | None, initargs: tuple[Any, ...]) -> None:
    # Ctrl-C reaches the terminal's whole process group, and systemd's stop signals the whole service: a worker
    # that died of it broke the pool, so the command failed where it should have stopped after its current
    # stage (loopgap schedule). The command decides; a worker ends with it (die_with) or with SIGKILL.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    die_with(command_pid)
    if initializer is not None:
        initializer(*initargs)


def process_pool(jobs: int, *, initializer: Callable[..., object] | None = None, initargs: tuple[Any, ...] = (),
                 preload: Sequence[str] = ()) -> ProcessPoolExecutor:
    """A pool of ``jobs`` worker processes, started by a forkserver, that exit when this process ends.

    Args:
        jobs: Worker processes (>= 1).
        initializer: Run once in each worker after :func:`die_with`, as ``initializer(*initargs)``; a
            module-level function (it is pickled by reference).
        initargs: Its arguments (pickled once per worker).
        preload: Modules the forkserver imports before it forks the first worker, so that workers start with
            them imported: the modules whose functions the workers run. The forkserver is one per process and
            takes the preload of the first pool that starts it; a later pool with other modules still works,
            its workers import what they miss.

    Returns:
        The pool; use it as a context manager.
    """
    ctx = get_context(START_METHOD)
    ctx.set_forkserver_preload(list(preload))
    _start_servers()
    return _Pool(max_workers=jobs, mp_context=ctx, initializer=_start_worker,
                 initargs=(os.getpid(), initializer, initargs))


def _start_servers() -> None:
    """Start the forkserver and the resource tracker (once per command) with SIGINT and SIGTERM ignored.

    They are exec'd children of the command, in its process group: Ctrl-C or systemd's stop killed them with
    the command's own signal, and with them the pool (BrokenProcessPool), although the command was meant to
    stop after its current stage. An ignored disposition survives exec (a Python handler does not), and the
    workers the forkserver forks inherit it; every one of them still ends with the command (:func:`die_with`,
    the forkserver's and the tracker's pipes).
    """
    if threading.current_thread() is not threading.main_thread():
        return  # signal.signal works only there; a pool made elsewhere keeps the default dispositions
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        resource_tracker.ensure_running()
        forkserver.ensure_running()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


class _Pool(ProcessPoolExecutor):
    """A pool that, left by an exception (Ctrl-C in the command), cancels the tasks not started yet instead of
    running every queued one first; the running ones finish (their workers ignore the signal)."""

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.shutdown(wait=True, cancel_futures=exc_type is not None)
