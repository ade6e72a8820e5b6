"""Executors: where ingest's files and the per-episode stages' batches run (``[executor]``, ``--executor``).

One way in, :func:`open_executor`, for the two places that fan out work (:func:`loopgap.ingest.workers.run_workers`
per file, ``loopgap.pipeline.runner._execute`` per batch of episodes). It yields a :class:`Pool`: a
:class:`concurrent.futures.Executor` and how many tasks it runs at once.

- ``local``: :func:`loopgap._procs.process_pool`, ``jobs`` worker processes on this machine, as before.
- ``dask``: the workers of a Dask distributed cluster (``distributed.Client(scheduler)``), however many it has
  (``jobs`` is not used: the cluster decides the parallelism). Every worker must import the same loopgap and see
  the store at the same path (a shared filesystem); both are checked when the executor opens, so a cluster that
  cannot do the work is one line before any log is converted, not a quarantined file per log.

What is retried on a cluster (issue 15: "a corrupt log is terminal and is not retried; transient errors are"):

- a corrupt log is quarantined by the worker, which returns it as a result: it never raises, so it is never
  retried;
- a task that raises a :class:`~loopgap.errors.LoopgapError` (bad input or state: the same input fails the same
  way) is terminal too: it comes back as the error, without a retry;
- any other exception (an ``OSError`` of the shared filesystem, a ``MemoryError``) is retried, :data:`RETRIES`
  times, on any worker;
- a worker that dies mid-task (killed, out of memory, its machine gone) has its task rescheduled by the
  scheduler onto another worker; a task that took ``distributed.scheduler.allowed-failures`` (3) workers down
  with it fails as :class:`WorkerDied`, a :class:`concurrent.futures.BrokenExecutor` like the local pool's
  ``BrokenProcessPool``, so the callers' handling of a dead worker is the same for both.

The worker initializer (ingest's stored content hashes) is scattered to the cluster once and run in a worker
process before the first task of this run there, and again whenever another run's tasks set it in between (a
cluster may serve several stores); tasks of one run go on in parallel in a worker's threads.
"""

from __future__ import annotations

import importlib.metadata
import logging
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import BrokenExecutor, Executor, Future
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from loopgap._procs import process_pool
from loopgap.config import DASK_SCHEDULER_ENV, ExecutorConfig
from loopgap.errors import ConfigError, ExecutorError, LoopgapError

__all__ = ["CONNECT_TIMEOUT_S", "RETRIES", "Pool", "WorkerDied", "open_executor", "uses_cluster"]

#: Seconds to reach the scheduler and to wait for its first worker before giving up with one line.
CONNECT_TIMEOUT_S = 10.0
#: Retries of a task that raised an error other than a LoopgapError (module docstring).
RETRIES = 2


class WorkerDied(ExecutorError, BrokenExecutor):
    """A task whose workers kept dying under it (Dask's ``KilledWorker``): ingest reports its file as not
    converted (the next run tries it again); recompute fails with it, keeping what finished."""


@dataclass(frozen=True)
class Pool:
    """An open executor.

    Attributes:
        executor: Where tasks are submitted (functions and arguments must pickle: module-level functions).
        slots: How many tasks run at once (local: its processes; dask: the cluster's worker threads when it
            opened), for sizing batches and the number of tasks in flight.
        kind: ``local`` or ``dask``.
    """

    executor: Executor
    slots: int
    kind: str


def uses_cluster(cfg: ExecutorConfig | None) -> bool:
    """Whether the work goes to a cluster (then even one task, or ``--jobs 1``, runs there, not in this process)."""
    return cfg is not None and cfg.kind == "dask"


@contextmanager
def open_executor(cfg: ExecutorConfig | None, jobs: int, *, initializer: Callable[..., object] | None = None,
                  initargs: tuple[Any, ...] = (), preload: Sequence[str] = (), root: str | Path | None = None
                  ) -> Iterator[Pool]:
    """Open the executor ``cfg`` names (None: local) for one run, and close it after.

    Args:
        cfg: ``[executor]``.
        jobs: Local worker processes (>= 1); not used by ``dask``.
        initializer: Run in each worker before its first task of this run, as ``initializer(*initargs)``; a
            module-level function.
        initargs: Its arguments (sent once per worker, not per task).
        preload: Modules a local pool's forkserver imports first (:func:`loopgap._procs.process_pool`).
        root: The store the tasks write to: on a cluster, every worker must see it at this path.

    Yields:
        The pool.

    Raises:
        ConfigError: ``dask`` without a scheduler address, or without the ``distributed`` package.
        ExecutorError: The scheduler out of reach, no workers, or workers that cannot run loopgap or do not
            see the store.
    """
    if cfg is None or not uses_cluster(cfg):
        with process_pool(jobs, initializer=initializer, initargs=initargs, preload=preload) as pool:
            yield Pool(executor=pool, slots=jobs, kind="local")
        return
    with _dask_executor(cfg, initializer, initargs, root) as pool:
        yield pool


# --- dask -------------------------------------------------------------------------------------------------


@contextmanager
def _dask_executor(cfg: ExecutorConfig, initializer: Callable[..., object] | None, initargs: tuple[Any, ...],
                   root: str | Path | None) -> Iterator[Pool]:
    if not cfg.scheduler:
        raise ConfigError("executor.scheduler", f"executor 'dask' needs the scheduler's address: --scheduler "
                          f"tcp://HOST:8786, [executor] scheduler or ${DASK_SCHEDULER_ENV}")
    try:
        # Here, not at module level: it takes about a second to import, which `--executor local` need not pay.
        import distributed
    except ImportError:
        raise ConfigError("executor.kind", "executor 'dask' needs Dask distributed: pip install 'loopgap[dask]'"
                          ) from None
    where = f"dask scheduler {cfg.scheduler}"
    # The client logs a lost scheduler as tracebacks on stderr, while the run fails with the one line it should
    # (ExecutorError); the scheduler's and the workers' own logs keep the details.
    quiet = _Quiet("distributed")
    try:
        client = distributed.Client(cfg.scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        quiet.close()
        raise ExecutorError(where, f"cannot connect ({_first_line(exc)}); start one with `dask scheduler` and "
                                   "workers with `dask worker ADDRESS` (docs/scale-out.md)") from None
    try:
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except (TimeoutError, OSError):
            raise ExecutorError(where, f"no workers after {CONNECT_TIMEOUT_S:g} s; start some with `dask worker "
                                       f"{cfg.scheduler}`") from None
        _check_workers(client, where, None if root is None else str(root))
        init = None
        if initializer is not None:
            [shared] = client.scatter([initargs], broadcast=True, hash=False)
            init = (uuid.uuid4().hex, initializer, shared)
        slots = max(1, sum(client.nthreads().values()))
        yield Pool(executor=_DaskExecutor(client, where, init), slots=slots, kind="dask")
    finally:
        client.close()
        quiet.close()


class _Quiet:
    """A package's loggers raised to CRITICAL until :meth:`close`, which puts their levels back (Dask's logging
    configuration gives some of them, ``distributed.client`` among them, levels of their own)."""

    def __init__(self, package: str) -> None:
        names = [n for n in list(logging.root.manager.loggerDict) if n == package or n.startswith(package + ".")]
        self.levels = {n: logging.getLogger(n).level for n in {package, *names}}
        for n in self.levels:
            logging.getLogger(n).setLevel(logging.CRITICAL)

    def close(self) -> None:
        for n, level in self.levels.items():
            logging.getLogger(n).setLevel(level)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _worker_info(root: str | None) -> tuple[str, bool]:
    """On a worker: the loopgap it imports, and whether it sees the store."""
    return importlib.metadata.version("loopgap"), root is None or Path(root).is_dir()


def _check_workers(client: Any, where: str, root: str | None) -> None:
    """Every worker runs this loopgap and sees ``root`` (None: not checked)."""
    mine = importlib.metadata.version("loopgap")
    try:
        info: dict[str, tuple[str, bool]] = client.run(_worker_info, root)
    except Exception as exc:  # noqa: BLE001 - whatever a worker raises unpickling or running it, said in one line
        raise ExecutorError(where, f"a worker cannot run loopgap ({type(exc).__name__}: {_first_line(exc)}); "
                                   f"install loopgap {mine} on every worker") from None
    for worker, (version, sees) in sorted(info.items()):
        if version != mine:
            raise ExecutorError(where, f"worker {worker} runs loopgap {version}, this is {mine}; install the same "
                                       "version on every worker")
        if not sees:
            raise ExecutorError(where, f"worker {worker} does not see the store at {root}; every worker must reach "
                                       "it at the same path (a shared filesystem)")


class _Terminal:
    """A LoopgapError a task raised, carried back as its result so that Dask does not retry it.

    Exceptions are rebuilt from their class, message and attributes: a LoopgapError's ``__init__`` takes
    typed fields, not the message, so it does not unpickle as built-in exceptions do.
    """

    def __init__(self, exc: LoopgapError) -> None:
        self.cls = type(exc)
        self.args = exc.args
        self.state = dict(vars(exc))

    def exception(self) -> LoopgapError:
        exc = self.cls.__new__(self.cls)
        exc.args = self.args
        vars(exc).update(self.state)
        return exc


#: Per worker process: the run whose initializer ran last, and how many of its tasks are running.
_INIT = threading.Condition()
_CURRENT: dict[str, Any] = {"token": None, "running": 0}


def _run(init: tuple[str, Callable[..., object], tuple[Any, ...]] | None, fn: Callable[..., Any], *args: Any
         ) -> Any:
    """On a worker: the initializer if this run's has not run here last, then ``fn(*args)``."""
    if init is None:
        return _guarded(fn, args)
    token, initializer, initargs = init
    with _INIT:
        # Another run's tasks use what its initializer set: let them finish before this one sets its own.
        while _CURRENT["token"] != token and _CURRENT["running"]:
            _INIT.wait()
        if _CURRENT["token"] != token:
            initializer(*initargs)
            _CURRENT["token"] = token
        _CURRENT["running"] += 1
    try:
        return _guarded(fn, args)
    finally:
        with _INIT:
            _CURRENT["running"] -= 1
            _INIT.notify_all()


def _guarded(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    try:
        return fn(*args)
    except LoopgapError as exc:
        return _Terminal(exc)


class _DaskExecutor(Executor):
    """``submit`` on a Dask cluster: one task per call, never cached (``pure=False``), retried as the module
    docstring says; the returned future is a :class:`concurrent.futures.Future`."""

    def __init__(self, client: Any, where: str, init: tuple[str, Callable[..., object], Any] | None) -> None:
        self._client = client
        self._where = where
        self._init = init

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        """Run ``fn(*args)`` on a worker (keyword arguments are not supported)."""
        if kwargs:
            raise TypeError("keyword arguments are not supported; pass them positionally")
        name = getattr(fn, "__name__", "task")
        remote = self._client.submit(_run, self._init, fn, *args, key=f"loopgap-{name}-{uuid.uuid4().hex}",
                                     pure=False, retries=RETRIES)
        out: Future[Any] = Future()
        out.set_running_or_notify_cancel()
        remote.add_done_callback(lambda f: self._settle(f, out))
        return out

    def _settle(self, remote: Any, out: Future[Any]) -> None:
        """Hand a finished Dask future's outcome to ``out`` (in the client's callback thread)."""
        import distributed

        try:
            result = remote.result()
        except distributed.KilledWorker as exc:
            last = getattr(exc.last_worker, "address", exc.last_worker)
            out.set_exception(WorkerDied(self._where, f"{exc.allowed_failures + 1} workers died running one task "
                                                      f"(the last {last}; its log says why)"))
        except distributed.CancelledError:
            out.set_exception(ExecutorError(self._where, "a task was cancelled (the scheduler restarted or the "
                                                         "connection was lost); rerun to go on"))
        except BaseException as exc:  # noqa: BLE001 - the task's own error, raised by the caller's result()
            out.set_exception(exc)
        else:
            if isinstance(result, _Terminal):
                out.set_exception(result.exception())
            else:
                out.set_result(result)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Nothing to do: the client is closed by :func:`open_executor`."""

