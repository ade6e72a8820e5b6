"""What an ingest run reports: one :class:`FileOutcome` per input file, gathered in an :class:`IngestReport`;
and the provenance every ``outcomes`` row carries (:func:`with_recorded_at`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pyarrow as pa

from loopgap.store.schemas import BASE_TABLES

#: The type of ``outcomes.recorded_at``.
RECORDED_AT_TYPE = pa.timestamp("us", tz="UTC")


def with_recorded_at(rows: pa.Table, mtime_ns: int) -> pa.Table:
    """``outcomes`` rows with ``recorded_at``: the modification time of the file they came from.

    Neither a log's ``/episode/outcome`` nor a CARLA leaderboard checkpoint carries a time of its own (the
    checkpoint is rewritten after every route), so the file's mtime is when its outcome was last written:
    the newest of several runs of one (model, route, repetition) is the one the ``outcome`` view keeps.

    Args:
        rows: The rows, without ``recorded_at``.
        mtime_ns: ``st_mtime_ns`` of the file, taken when it was ingested.
    """
    stamp = pa.array([mtime_ns // 1000] * rows.num_rows, pa.int64()).cast(RECORDED_AT_TYPE)
    return rows.append_column("recorded_at", stamp)

#: What happened to one input file.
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
    route_id: str | None = None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class IngestReport:
    """The result of :func:`~loopgap.ingest.run.ingest_paths`.

    Attributes:
        files: What happened to every input file.
        empty: Directories without input files.
        seconds: Wall time.
        bytes_read: Bytes of the files read.
        root: The store.
        healed: Files :func:`~loopgap.store.heal.heal` removed.
        unreadable: One line per directory that could not be listed (its files were not seen).
    """

    files: tuple[FileOutcome, ...]
    empty: tuple[str, ...]
    seconds: float
    bytes_read: int
    root: str
    healed: int = 0
    unreadable: tuple[str, ...] = ()

    def count(self, action: str) -> int:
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


#: ``progress(done, total, outcome)``, called after each file.
ProgressFn = Callable[[int, int, FileOutcome], None]


def duplicate(path: Path, first: FileOutcome) -> FileOutcome:
    """The outcome of a file whose content equals that of ``first``, an earlier file of the same run."""
    return FileOutcome(str(path), "duplicate", first.kind, first.status, first.source_id,
                       f"{path}: same content as {first.path} ({first.action} in this run); not ingested twice",
                       size_bytes=first.size_bytes, model=first.model, route_id=first.route_id)


def vanished(path: str, kind: str) -> FileOutcome:
    """The outcome of a file removed (or renamed) after the walk, before it was read."""
    return FileOutcome(path, "vanished", kind, error=f"{path}: vanished before it was read (removed or renamed "
                       "while ingest ran); skipped")
