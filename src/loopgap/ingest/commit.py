"""The parent's side of an ingest run: commit each worker's staged parts and its manifest entry.

Results are committed one at a time, in path order. For a log: the identity check ((model, route,
repetition) stored with other content is refused unless ``--replace``), then the parts are renamed into place
(``episodes`` last, so an episode is visible only once its rows are), then the manifest entry is written; a
replaced episode's old parts go after its successor's entry. A file that fails anywhere is quarantined: its
manifest entry records why. A crash between any two of these steps leaves what
:func:`loopgap.store.heal.heal` repairs on the next run.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa

from loopgap.errors import LoopgapError
from loopgap.ingest.leaderboard import (
    LeaderboardSummary,
    is_leaderboard,
    load_json,
    model_from_location,
    parse_leaderboard,
)
from loopgap.ingest.outcome import FileOutcome, vanished
from loopgap.ingest.workers import Work, now
from loopgap.store.heal import remove_parts as _remove_parts  # tests interrupt a --replace there
from loopgap.store.io import commit, discard, stage
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import SCHEMA_VERSION


def _entry(work: Work, status: str, error: str, rows: dict[str, int], parts: list[list[str]],
           replaces: str | None = None) -> ManifestEntry:
    return ManifestEntry(
        source_id=work.source_id or hashlib.sha256(work.path.encode()).hexdigest(), kind=work.kind,  # type: ignore[arg-type]
        path=work.path, size_bytes=work.size, mtime_ns=work.mtime_ns, schema_version=SCHEMA_VERSION,
        status=status, error=error, ingested_at=now().isoformat(), model=work.model,  # type: ignore[arg-type]
        route_id=work.route_id, repetition=work.repetition, rows=rows, parts=parts, replaces=replaces)


class Committer:
    """Commits worker results into the store, one at a time, in the parent process.

    Attributes:
        root: The store.
        manifest: Its manifest, updated as results are committed.
        replace: ``--replace``: a new content for a stored identity replaces the stored episode.
        changed: Whether anything the catalog shows was written.
    """

    def __init__(self, root: Path, manifest: Manifest, replace: bool) -> None:
        self.root = root
        self.manifest = manifest
        self.replace = replace
        self.changed = False

    def quarantine(self, work: Work, error: str) -> FileOutcome:
        """Discard the file's parts and record why it was refused."""
        discard(work.parts)
        if work.source_id:
            # A quarantined file is recorded under its content hash unless that content is stored already.
            existing = self.manifest.entries.get(work.source_id)
            if existing is None or existing.status == "quarantined":
                self.manifest.put(_entry(work, "quarantined", error, {}, []))
                self.changed = True
        return FileOutcome(work.path, "quarantined", work.kind, "quarantined", work.source_id, error,
                           size_bytes=work.size, model=work.model, route_id=work.route_id, notes=tuple(work.notes))

    def skip(self, work: Work) -> FileOutcome:
        """A file whose content is stored already."""
        entry = self.manifest.entries[work.source_id]
        if entry.path == work.path and entry.mtime_ns != work.mtime_ns:
            # Same content, touched file: remember the new mtime so the next run skips it without reading.
            self.manifest.put(ManifestEntry(**{**entry.__dict__, "mtime_ns": work.mtime_ns, "size_bytes": work.size}))
        return FileOutcome(work.path, "skipped", entry.kind, entry.status, entry.source_id, entry.error,
                           size_bytes=work.size, model=entry.model, route_id=entry.route_id)

    def commit_episode(self, work: Work) -> FileOutcome:
        """Commit one worker's result (or report why not)."""
        if work.vanished:
            return vanished(work.path, work.kind)
        if work.error:
            return self.quarantine(work, work.error)
        if work.skipped:
            return self.skip(work)
        ident = (work.model, work.route_id, work.repetition)
        old = self.manifest.by_identity().get(ident)  # type: ignore[arg-type]
        # A log stored truncated from this very path was caught while it was still being written (a batch
        # job listing the log directory mid-write): its finished content replaces it without --replace.
        grown = old is not None and old.path == work.path and old.status == "incomplete" and "truncated" in old.error
        if old is not None and old.source_id != work.source_id and not (self.replace or grown):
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
        """Read, parse and commit one leaderboard results file; also the bytes read."""
        work = Work(path=str(path), size=0, mtime_ns=0, kind="leaderboard")
        try:
            st = path.stat()
            work.size, work.mtime_ns = st.st_size, st.st_mtime_ns
            buf = path.read_bytes()
        except FileNotFoundError:
            return vanished(str(path), "leaderboard"), 0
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
            table, summary = parse_leaderboard(doc, str(path), work.model, work.source_id, work.mtime_ns)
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
