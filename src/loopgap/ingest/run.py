"""``ingest_paths``: walk, convert in parallel processes, commit atomically, report.

Order of a run, each step safe to interrupt with ``kill -9``:

1. Take ``<root>/.lock`` (one writer at a time) and :func:`heal` what a killed run left: temporary files,
   parts without a manifest entry (a run killed between its renames and its manifest write), and the old
   episode of a ``--replace`` that did not finish.
2. Walk the paths for ``*.mcap`` and ``*.json`` (a directory that cannot be listed, or an entry that is not a
   regular file, is reported). A file whose path, size and mtime match a manifest entry is skipped without
   being read; any other file is hashed (SHA-256 of its bytes = ``episode_id``), and skipped if that content
   is already stored. Files of equal size are hashed in the parent first: of several with one content, only
   the first in path order goes on, the others are reported as its duplicates.
3. Workers convert each file and write its parts under temporary names (nothing visible yet). A file
   removed since the walk is reported as vanished; the batch goes on.
4. The parent commits results in path order: identity check ((model, route, repetition) stored with other
   content is refused unless ``--replace``), rename the parts into place (``episodes`` last), then write the
   manifest entry. A file that fails anywhere is quarantined: its manifest entry records the reason and the
   batch goes on.
5. Refresh ``catalog.duckdb``.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Literal

import pyarrow as pa

from loopgap._procs import die_with
from loopgap.config import IngestConfig
from loopgap.errors import LoopgapError
from loopgap.ingest.episode import HEAVY_TOPICS, convert
from loopgap.ingest.leaderboard import (
    LeaderboardSummary,
    is_leaderboard,
    load_json,
    model_from_location,
    parse_leaderboard,
)
from loopgap.logs.reader import LogFile
from loopgap.logs.walk import Walk
from loopgap.logs.walk import walk as walk_paths
from loopgap.store.heal import heal
from loopgap.store.heal import remove_parts as _remove_parts  # the old name: tests interrupt a --replace there
from loopgap.store.io import StagedPart, commit, discard, stage
from loopgap.store.lock import store_lock
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import BASE_TABLES, SCHEMA_VERSION

#: What happened to one input file (:class:`FileOutcome` says what each means).
Action = Literal["ingested", "replaced", "skipped", "duplicate", "quarantined", "vanished", "ignored"]


@dataclass(frozen=True)
class FileOutcome:
    """One input file's result.

    Attributes:
        path: The file.
        action: ``ingested``, ``replaced``, ``skipped`` (already stored), ``duplicate`` (same content as an
            earlier file of this run, which ``error`` names), ``quarantined``, ``vanished`` (removed after the
            walk, before it was read) or ``ignored`` (a JSON file that is not a leaderboard results file).
        kind: ``mcap`` or ``leaderboard``.
        status: Stored status: ``ok``, ``incomplete`` or ``quarantined`` (empty when ignored).
        source_id: The content hash (``episode_id`` of a log); for a file skipped by the size/mtime check,
            the stored one.
        error: One line: why it was quarantined, is incomplete, a duplicate or vanished.
        rows: Rows written per table.
        size_bytes: File size.
        model: Episode or leaderboard model.
        route_id: Episode route.
        notes: Further remarks (adapters used, salvage, leaderboard global figures).
    """

    path: str
    action: Action
    kind: str
    status: str = ""
    source_id: str = ""
    error: str = ""
    rows: dict[str, int] = field(default_factory=dict)
    size_bytes: int = 0
    model: str | None = None
    route_id: int | None = None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class IngestReport:
    """The result of :func:`ingest_paths`.

    Attributes:
        files: What happened to every input file.
        empty: Directories without input files.
        seconds: Wall time.
        bytes_read: Bytes of the files read.
        root: The store.
        healed: Files :func:`heal` removed.
        unreadable: One line per directory that could not be listed (its files were not seen).
    """

    files: tuple[FileOutcome, ...]
    empty: tuple[str, ...]
    seconds: float
    bytes_read: int
    root: str
    healed: int = 0
    unreadable: tuple[str, ...] = ()

    def count(self, action: Action) -> int:
        """Files with that action."""
        return sum(f.action == action for f in self.files)

    @property
    def incomplete(self) -> int:
        """Files stored as incomplete in this run."""
        return sum(f.action in ("ingested", "replaced") and f.status == "incomplete" for f in self.files)

    @property
    def quarantined(self) -> int:
        """Files quarantined in this run."""
        return self.count("quarantined")

    @property
    def rows(self) -> dict[str, int]:
        """Rows written per table in this run."""
        out = dict.fromkeys(BASE_TABLES, 0)
        for f in self.files:
            for t, n in f.rows.items():
                out[t] = out.get(t, 0) + n
        return out

    @property
    def mb_per_s(self) -> float:
        """Bytes of the files read and converted in this run, per second of wall time (MB = 1e6 B)."""
        return self.bytes_read / 1e6 / self.seconds if self.seconds > 0 else 0.0

    @property
    def exit_code(self) -> int:
        """3 (a partial result) when a file was quarantined or vanished, or a directory could not be read; else 0.

        Like ``rsync`` and ``du``, a file or directory the run could not read makes the exit code non-zero,
        so a script notices what was left out.
        """
        return 3 if self.quarantined or self.count("vanished") or self.unreadable else 0


ProgressFn = Callable[[int, int, FileOutcome], None]


# --- walking ------------------------------------------------------------------------------------------------

def walk(paths: list[str | Path]) -> Walk:
    """The ``*.mcap`` and ``*.json`` files under the paths (see :func:`loopgap.logs.walk.walk`)."""
    return walk_paths(paths, (".mcap", ".json"), done="ingested")


# --- worker side --------------------------------------------------------------------------------------------


@dataclass
class _Work:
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
    route_id: int | None = None
    repetition: int | None = None
    parts: list[StagedPart] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _now() -> datetime:
    return datetime.now(UTC)


def _episode_provenance(t: pa.Table, path: str, size: int) -> pa.Table:
    return t.append_column("source_path", pa.array([path])).append_column(
        "file_size_bytes", pa.array([size], pa.int64())).append_column(
        "ingested_at", pa.array([_now()], pa.timestamp("us", tz="UTC")))


def _process(path: str, root: str, known: frozenset[str], adapter_topics: dict[str, str],
             limits: IngestConfig | None = None) -> _Work:
    """Worker: hash, convert and stage one log (leaderboard files are handled by the parent).

    Never raises for one file's sake: an error raised here would be re-raised in the parent and end the batch.
    """
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return _Work(path=path, size=0, mtime_ns=0, vanished=True)
    work = _Work(path=path, size=st.st_size, mtime_ns=st.st_mtime_ns)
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
                data = _episode_provenance(data, path, st.st_size)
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
        return _Work(path=path, size=0, mtime_ns=0, vanished=True)
    if work.error and not work.source_id:
        # Not even MCAP: the manifest still records it, under the hash of its bytes.
        try:
            work.source_id = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        except OSError:
            work.source_id = ""
    return work


# --- parent side --------------------------------------------------------------------------------------------


def _entry(work: _Work, status: str, error: str, rows: dict[str, int], parts: list[list[str]],
           replaces: str | None = None) -> ManifestEntry:
    return ManifestEntry(
        source_id=work.source_id or hashlib.sha256(work.path.encode()).hexdigest(), kind=work.kind,  # type: ignore[arg-type]
        path=work.path, size_bytes=work.size, mtime_ns=work.mtime_ns, schema_version=SCHEMA_VERSION,
        status=status, error=error, ingested_at=_now().isoformat(), model=work.model,  # type: ignore[arg-type]
        route_id=work.route_id, repetition=work.repetition, rows=rows, parts=parts, replaces=replaces)


class _Committer:
    """Commits worker results into the store, one at a time, in the parent process."""

    def __init__(self, root: Path, manifest: Manifest, replace: bool) -> None:
        self.root = root
        self.manifest = manifest
        self.replace = replace
        self.changed = False

    def quarantine(self, work: _Work, error: str) -> FileOutcome:
        discard(work.parts)
        if work.source_id:
            # A quarantined file is recorded under its content hash unless that content is stored already.
            existing = self.manifest.entries.get(work.source_id)
            if existing is None or existing.status == "quarantined":
                self.manifest.put(_entry(work, "quarantined", error, {}, []))
                self.changed = True
        return FileOutcome(work.path, "quarantined", work.kind, "quarantined", work.source_id, error,
                           size_bytes=work.size, model=work.model, route_id=work.route_id, notes=tuple(work.notes))

    def skip(self, work: _Work) -> FileOutcome:
        entry = self.manifest.entries[work.source_id]
        if entry.path == work.path and entry.mtime_ns != work.mtime_ns:
            # Same content, touched file: remember the new mtime so the next run skips it without reading.
            self.manifest.put(ManifestEntry(**{**entry.__dict__, "mtime_ns": work.mtime_ns, "size_bytes": work.size}))
        return FileOutcome(work.path, "skipped", entry.kind, entry.status, entry.source_id, entry.error,
                           size_bytes=work.size, model=entry.model, route_id=entry.route_id)

    def commit_episode(self, work: _Work) -> FileOutcome:
        if work.vanished:
            return _vanished(work.path, work.kind)
        if work.error:
            return self.quarantine(work, work.error)
        if work.skipped:
            return self.skip(work)
        ident = (work.model, work.route_id, work.repetition)
        old = self.manifest.by_identity().get(ident)  # type: ignore[arg-type]
        if old is not None and old.source_id != work.source_id and not self.replace:
            return self.quarantine(work, f"{work.path}: same episode identity (model {work.model}, route "
                                   f"{work.route_id}, repetition {work.repetition}) as the stored {old.path} but "
                                   "different content; kept the stored one (use --replace to replace it)")
        commit(work.parts)
        rows = {p.table: p.rows for p in work.parts}
        parts = [[p.table, work.model or ""] for p in work.parts]
        replaces = old.source_id if old is not None and old.source_id != work.source_id else None
        error = "; ".join(work.notes) if work.status == "incomplete" else ""
        self.manifest.put(_entry(work, work.status, error, rows, parts, replaces))
        if replaces is not None and old is not None:
            _remove_parts(self.root, old)
            self.manifest.remove(old.source_id)
        self.changed = True
        return FileOutcome(work.path, "replaced" if replaces else "ingested", "mcap", work.status, work.source_id,
                           error, rows, work.size, work.model, work.route_id, tuple(work.notes))

    def commit_leaderboard(self, path: Path, model: str | None) -> tuple[FileOutcome, int]:
        work = _Work(path=str(path), size=0, mtime_ns=0, kind="leaderboard")
        try:
            st = path.stat()
            work.size, work.mtime_ns = st.st_size, st.st_mtime_ns
            buf = path.read_bytes()
        except FileNotFoundError:
            return _vanished(str(path), "leaderboard"), 0
        except OSError as exc:
            return self.quarantine(work, f"{path}: cannot read ({exc.strerror})"), 0
        work.source_id = hashlib.sha256(buf).hexdigest()
        known = self.manifest.entries.get(work.source_id)
        if known is not None and known.status != "quarantined":
            return self.skip(work), len(buf)
        try:
            doc = load_json(buf, str(path))
            if not is_leaderboard(doc):
                return FileOutcome(str(path), "ignored", "json", size_bytes=st.st_size,
                                   notes=("not a CARLA leaderboard results file (no _checkpoint.records)",)), 0
            work.model = model or model_from_location(str(path))
            table, summary = parse_leaderboard(doc, str(path), work.model, work.source_id)
        except LoopgapError as exc:
            return self.quarantine(work, str(exc)), len(buf)
        table = self._match(table, work.model)
        staged = stage(self.root, "outcomes", table, name=work.source_id, partition={"model": work.model})
        commit([staged])
        work.notes = [_summary_note(summary), f"{int(table.column('episode_id').is_valid().to_numpy().sum())} "
                      f"of {table.num_rows} records matched an ingested episode"]
        self.manifest.put(_entry(work, "ok", "", {"outcomes": staged.rows}, [["outcomes", work.model]]))
        self.changed = True
        return FileOutcome(str(path), "ingested", "leaderboard", "ok", work.source_id, "",
                           {"outcomes": staged.rows}, st.st_size, work.model, None, tuple(work.notes)), len(buf)

    def _match(self, table: pa.Table, model: str) -> pa.Table:
        ids = self.manifest.by_identity()
        routes = table.column("route_id").to_pylist()
        reps = table.column("repetition").to_pylist()
        matched = [ids[(model, r, k)].source_id if (model, r, k) in ids else None
                   for r, k in zip(routes, reps, strict=True)]
        return table.set_column(0, "episode_id", pa.array(matched, pa.string()))


def _summary_note(s: LeaderboardSummary) -> str:
    return (f"{s.n_records} records: DS {s.driving_score:.3f}, RC {s.route_completion:.3f}, "
            f"IS {s.infraction_penalty:.3f}, {s.collisions} collisions over {s.km_driven:.3f} km "
            f"({s.collisions_per_km:.3f}/km), recomputed from the records")


def ingest_paths(
    paths: list[str | Path],
    root: str | Path,
    *,
    jobs: int = 1,
    replace: bool = False,
    model: str | None = None,
    adapter_topics: dict[str, str] | None = None,
    limits: IngestConfig | None = None,
    progress: ProgressFn | None = None,
) -> IngestReport:
    """Ingest MCAP episode logs and CARLA leaderboard results into a store.

    Args:
        paths: Files or directories (searched recursively for ``*.mcap`` and ``*.json``).
        root: Store root (created if missing).
        jobs: Worker processes; 0 means one per core.
        replace: Replace a stored episode whose identity (model, route, repetition) arrives with new content.
        model: Model of leaderboard results files (default: each file's directory name).
        adapter_topics: ``[ingest] adapter_topics``.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).
        progress: Called after each file as ``progress(done, total, outcome)``.

    Returns:
        What happened to every file.

    Raises:
        StoreError: Another process holds the store's lock.
    """
    t0 = time.perf_counter()
    root = Path(root)
    found = walk(paths)
    outcomes: list[FileOutcome] = []
    total = len(found.files) + len(found.refused)
    bytes_read = 0
    with store_lock(root):
        healed = heal(root)
        manifest = Manifest(root)
        committer = _Committer(root, manifest, replace)
        committer.changed = healed > 0

        def done(outcome: FileOutcome) -> FileOutcome:
            outcomes.append(outcome)
            if progress is not None:
                progress(len(outcomes), total, outcome)
            return outcome

        for p, problem in found.refused:
            done(FileOutcome(str(p), "quarantined", "", "quarantined", error=f"{p}: {problem}"))
        by_path = manifest.by_path()
        logs: list[Path] = []
        boards: list[Path] = []
        sizes: dict[Path, int] = {}
        for f in found.files:
            entry = by_path.get(str(f))
            try:
                st = f.stat()
            except FileNotFoundError:
                done(_vanished(str(f), "mcap" if f.suffix == ".mcap" else "leaderboard"))
                continue
            sizes[f] = st.st_size
            if entry is not None and entry.status != "quarantined" and entry.schema_version == SCHEMA_VERSION \
                    and entry.size_bytes == st.st_size and entry.mtime_ns == st.st_mtime_ns:
                done(FileOutcome(str(f), "skipped", entry.kind, entry.status, entry.source_id, entry.error,
                                 size_bytes=st.st_size, model=entry.model, route_id=entry.route_id))
            elif f.suffix == ".json":
                boards.append(f)
            else:
                logs.append(f)
        # One worker would stage two copies of one content under one temporary name, so copies never reach
        # the workers: the first (in path order) is ingested and the others are reported as its duplicates.
        # Should that first file vanish before it is read, its copies are tried in the next round.
        while logs:
            copies = _copies(logs, sizes, _log_id)
            known = frozenset(e.source_id for e in manifest.entries.values() if e.status != "quarantined")
            result: dict[str, FileOutcome] = {}
            for work in _run_workers([f for f in logs if f not in copies], root, known, dict(adapter_topics or {}),
                                     jobs, limits):
                if not work.skipped:
                    bytes_read += work.size
                result[work.path] = done(committer.commit_episode(work))
            logs = [f for f, first in copies.items() if result[str(first)].action == "vanished"]
            for f, first in copies.items():
                if f not in logs:
                    done(_duplicate(f, result[str(first)]))
        # Leaderboard files come after the logs of the same run, so that their records can match them.
        copies = _copies(boards, sizes, _bytes_id)
        result = {}
        for f in boards:
            if f in copies and result[str(copies[f])].action != "vanished":
                done(_duplicate(f, result[str(copies[f])]))
                continue
            outcome, n = committer.commit_leaderboard(f, model)
            bytes_read += n
            result[str(f)] = done(outcome)
        from loopgap.store.catalog import catalog_is_current, refresh_catalog  # DuckDB only in the parent

        if committer.changed or not catalog_is_current(root):
            refresh_catalog(root)
    return IngestReport(tuple(outcomes), tuple(found.empty), time.perf_counter() - t0,
                        bytes_read, str(root), healed, tuple(found.unreadable))


def _log_id(path: Path) -> str | None:
    """The ``source_id`` a worker would give a log; the bytes' hash for a file that is not MCAP."""
    try:
        with LogFile(str(path), set(HEAVY_TOPICS)) as log:
            return log.source_id
    except Exception:  # noqa: BLE001, S110 - the worker says what is wrong with it; here only its identity counts
        pass
    return _bytes_id(path)


def _bytes_id(path: Path) -> str | None:
    """SHA-256 of a file's bytes (the ``source_id`` of a leaderboard file); None if it cannot be read."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _copies(files: list[Path], sizes: dict[Path, int], content_id: Callable[[Path], str | None]) -> dict[Path, Path]:
    """Each file whose content equals that of an earlier one in ``files`` (path order) -> the earliest such file.

    Equal content means equal size, so only files that share their size with another are hashed.
    """
    by_size: dict[int, list[Path]] = {}
    for f in files:
        by_size.setdefault(sizes[f], []).append(f)
    out: dict[Path, Path] = {}
    for group in by_size.values():
        if len(group) < 2:
            continue
        first: dict[str, Path] = {}
        for f in group:
            sid = content_id(f)
            if sid is None:
                continue
            if sid in first:
                out[f] = first[sid]
            else:
                first[sid] = f
    return out


def _duplicate(path: Path, first: FileOutcome) -> FileOutcome:
    return FileOutcome(str(path), "duplicate", first.kind, first.status, first.source_id,
                       f"{path}: same content as {first.path} ({first.action} in this run); not ingested twice",
                       size_bytes=first.size_bytes, model=first.model, route_id=first.route_id)


def _vanished(path: str, kind: str) -> FileOutcome:
    return FileOutcome(path, "vanished", kind, error=f"{path}: vanished before it was read (removed or renamed "
                       "while ingest ran); skipped")


_KNOWN: frozenset[str] = frozenset()


def _init_worker(known: frozenset[str], command_pid: int) -> None:
    """Pool initializer: the stored content hashes, sent once per worker rather than once per file."""
    global _KNOWN  # noqa: PLW0603 - per-process constant of the worker
    _KNOWN = known
    die_with(command_pid)


def _process_in_worker(path: str, root: str, adapter_topics: dict[str, str], limits: IngestConfig | None) -> _Work:
    return _process(path, root, _KNOWN, adapter_topics, limits)


def _run_workers(logs: list[Path], root: Path, known: frozenset[str], adapter_topics: dict[str, str],
                 jobs: int, limits: IngestConfig | None) -> Iterator[_Work]:
    """Results in path order; at most ``jobs`` files in flight, so memory is bounded per file."""
    jobs = jobs or (os.cpu_count() or 1)
    if jobs <= 1 or len(logs) <= 1:
        for p in logs:
            yield _process(str(p), str(root), known, adapter_topics, limits)
        return
    # Not fork: the parent may hold polars/DuckDB thread pools, which do not survive a fork. A forkserver
    # imports the worker side once (pyarrow, mcap; not polars or DuckDB) and forks each worker from it.
    ctx = get_context("forkserver")
    ctx.set_forkserver_preload(["loopgap.ingest.run"])
    with ProcessPoolExecutor(max_workers=min(jobs, len(logs)), mp_context=ctx, initializer=_init_worker,
                             initargs=(known, os.getpid())) as pool:
        pending: dict[int, Future[_Work]] = {}
        nxt = 0
        window = 2 * jobs
        died = ""
        for i in range(len(logs)):
            if not died:
                try:
                    while len(pending) < window and nxt < len(logs):
                        pending[nxt] = pool.submit(_process_in_worker, str(logs[nxt]), str(root), adapter_topics,
                                                    limits)
                        nxt += 1
                    work = pending.pop(i).result()
                except BrokenProcessPool as exc:
                    # A worker killed (the OOM killer, a signal) takes the pool with it. What is committed stays;
                    # the files not converted yet are reported, recorded nowhere, and retried by the next run.
                    died = f"not converted: a worker process died ({exc}); retried on the next run"
                else:
                    yield work
                    continue
            yield _Work(path=str(logs[i]), size=0, mtime_ns=0, error=f"{logs[i]}: {died}")


