"""The per-file work of an ingest run: hash, convert and stage one log, in worker processes.

A worker reads one MCAP file, converts it (:func:`loopgap.ingest.episode.convert`) and writes its parts under
temporary names (:func:`loopgap.store.io.stage`): nothing is visible until the parent commits them
(:mod:`loopgap.ingest.commit`). A worker never raises for one file's sake: what went wrong travels back in
its :class:`Work`, so one bad file cannot end the batch.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from concurrent.futures import BrokenExecutor, Future
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa

from loopgap.config import ExecutorConfig, IngestConfig
from loopgap.errors import LoopgapError
from loopgap.executors import WorkerDied, open_executor, uses_cluster
from loopgap.ingest.episode import HEAVY_TOPICS, convert
from loopgap.ingest.outcome import with_recorded_at
from loopgap.logs.reader import LogFile
from loopgap.store.io import StagedPart, discard, stage
from loopgap.store.schemas import BASE_TABLES


@dataclass
class Work:
    """What a worker hands back to the parent (parts are staged, not committed)."""

    path: str
    size: int
    mtime_ns: int
    source_id: str = ""
    kind: str = "mcap"
    skipped: bool = False
    vanished: bool = False
    error: str = ""
    status: str = ""
    model: str | None = None
    route_id: str | None = None
    repetition: int | None = None
    parts: list[StagedPart] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def now() -> datetime:
    """The time recorded as ``ingested_at`` (UTC)."""
    return datetime.now(UTC)


def episode_provenance(t: pa.Table, path: str, size: int) -> pa.Table:
    """The ``episodes`` row with where it came from: ``source_path``, ``file_size_bytes``, ``ingested_at``."""
    return t.append_column("source_path", pa.array([path])).append_column(
        "file_size_bytes", pa.array([size], pa.int64())).append_column(
        "ingested_at", pa.array([now()], pa.timestamp("us", tz="UTC")))


def process(path: str, root: str, known: frozenset[str], adapter_topics: dict[str, str],
            limits: IngestConfig | None = None) -> Work:
    """Hash, convert and stage one log (leaderboard files are handled by the parent).

    Never raises for one file's sake: an error raised here would be re-raised in the parent and end the batch.

    Args:
        path: The log.
        root: Store root (parts are staged under it).
        known: Content hashes already stored: such a log is skipped once hashed.
        adapter_topics: ``[ingest] adapter_topics``.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).
    """
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return Work(path=path, size=0, mtime_ns=0, vanished=True)
    work = Work(path=path, size=st.st_size, mtime_ns=st.st_mtime_ns)
    try:
        with LogFile(path, set(HEAVY_TOPICS), limits) as log:
            work.source_id = log.source_id
            if work.source_id in known:
                work.skipped = True
                return work
            ep = convert(log, path, work.source_id, adapter_topics)
        work.model, work.route_id, work.repetition = ep.meta.model, ep.meta.route_id, ep.meta.repetition
        work.status = ep.status
        work.notes = list(ep.notes)
        if not ep.has_outcome and not ep.truncated:
            work.notes.append("no /episode/outcome message")
        partition = {"model": ep.meta.model}
        order = [t for t in BASE_TABLES if t != "episodes" and t in ep.tables] + ["episodes"]
        for table in order:
            data = ep.tables[table]
            if table == "episodes":
                data = episode_provenance(data, path, st.st_size)
            elif table == "outcomes":
                data = with_recorded_at(data, st.st_mtime_ns)
            work.parts.append(stage(root, table, data, name=work.source_id, partition=partition))
    except LoopgapError as exc:
        discard(work.parts)
        work.parts = []
        work.error = str(exc) if str(exc).startswith(path) else f"{path}: {exc}"
    except Exception as exc:  # noqa: BLE001 - one bad file must not stop the batch; its line says what broke
        discard(work.parts)
        work.parts = []
        work.error = f"{path}: cannot ingest ({type(exc).__name__}: {exc})"
    if work.error and not os.path.lexists(path):
        # Removed after the stat but before it could be opened: nothing was read, so nothing to quarantine.
        return Work(path=path, size=0, mtime_ns=0, vanished=True)
    if work.error and not work.source_id:
        # Not even MCAP: the manifest still records it, under the hash of its bytes.
        try:
            work.source_id = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        except OSError:
            work.source_id = ""
    return work


_KNOWN: frozenset[str] = frozenset()


def _init_worker(known: frozenset[str]) -> None:
    """Pool initializer: the stored content hashes, sent once per worker rather than once per file."""
    global _KNOWN  # noqa: PLW0603 - per-process constant of the worker
    _KNOWN = known


def _process_in_worker(path: str, root: str, adapter_topics: dict[str, str], limits: IngestConfig | None) -> Work:
    return process(path, root, _KNOWN, adapter_topics, limits)


def run_workers(logs: list[Path], root: Path, known: frozenset[str], adapter_topics: dict[str, str],
                jobs: int, limits: IngestConfig | None, executor: ExecutorConfig | None = None) -> Iterator[Work]:
    """Each log's :class:`Work`, in path order; at most ``2 * jobs`` files in flight (twice the cluster's worker
    threads on Dask), so memory is bounded.

    Args:
        logs: The logs, in path order.
        root: Store root.
        known: Content hashes already stored.
        adapter_topics: ``[ingest] adapter_topics``.
        jobs: Worker processes; 0 means one per core, 1 (or a single log) converts in this process (but on a
            Dask cluster, which decides the parallelism itself).
        limits: ``[ingest]`` limits.
        executor: ``[executor]``: local worker processes (None) or a Dask cluster.
    """
    jobs = jobs or (os.cpu_count() or 1)
    if not logs:
        return
    if not uses_cluster(executor) and (jobs <= 1 or len(logs) <= 1):
        for p in logs:
            yield process(str(p), str(root), known, adapter_topics, limits)
        return
    # The forkserver imports this module once (pyarrow, mcap; not polars or DuckDB) and forks each worker.
    with open_executor(executor, min(jobs, len(logs)), initializer=_init_worker, initargs=(known,),
                       preload=[__name__], root=root) as pool:
        pending: dict[int, Future[Work]] = {}
        nxt = 0
        window = 2 * pool.slots
        died = ""
        for i in range(len(logs)):
            if not died:
                try:
                    while len(pending) < window and nxt < len(logs):
                        pending[nxt] = pool.executor.submit(_process_in_worker, str(logs[nxt]), str(root),
                                                            adapter_topics, limits)
                        nxt += 1
                    work = pending.pop(i).result()
                except WorkerDied as exc:
                    # On a cluster only this file's task is lost (its workers kept dying under it: a file that
                    # takes every worker that opens it down); the others go on.
                    yield Work(path=str(logs[i]), size=0, mtime_ns=0,
                               error=f"{logs[i]}: not converted: {exc.problem}; retried on the next run")
                    continue
                except BrokenExecutor as exc:
                    # A worker killed (the OOM killer, a signal) takes the pool with it. What is committed stays;
                    # the files not converted yet are reported, recorded nowhere, and retried by the next run.
                    died = f"not converted: a worker process died ({exc}); retried on the next run"
                else:
                    yield work
                    continue
            yield Work(path=str(logs[i]), size=0, mtime_ns=0, error=f"{logs[i]}: {died}")
