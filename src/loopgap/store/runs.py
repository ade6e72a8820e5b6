"""The run log: one JSON record per batch run under ``<root>/runs/`` (``loopgap status`` shows the last ones).

Each run writes its own file, ``<run_id>.json``, once, atomically (a temporary name in the same directory,
then a rename), so concurrent writers never share a file and a killed write leaves only a temporary, which no
reader's glob matches. Records are never rewritten; a file that does not parse is skipped by the readers.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson

from loopgap.store.io import atomic_write_bytes

__all__ = ["RUNS_DIR", "RunRecord", "append_run", "new_run_id", "read_runs", "runs_dir", "utc_stamp"]

RUNS_DIR = "runs"
#: Within one process the id's last part counts up from a random start: two runs in the same second get
#: different ids, and two hosts whose processes share a pid (containers) almost surely do too.
_SEQ = itertools.count(secrets.randbelow(1 << 16))


@dataclass(frozen=True, kw_only=True)
class RunRecord:
    """One run of the batch job, as ``<root>/runs/<run_id>.json`` holds it.

    Attributes:
        run_id: ``<start, compact UTC>-<pid>-<4 hex>`` (:func:`new_run_id`): unique, sorts by start.
        trigger: What started it: ``recompute``, ``schedule``, ``demo``...
        started_at: ISO-8601 UTC with ``Z`` (:func:`utc_stamp`).
        ended_at: Likewise.
        status: ``ok``, ``failed`` or ``stopped``.
        ran: The stages that ran, in order (``ingest``, ``match``, ``episode_metrics``, ``aggregate``,
            ``correlate``, ``report``).
        rows: Rows written per table (and ``report``: the files written).
        ingested: Files newly ingested.
        computed: Episodes computed.
        error: One line, for status ``failed``.
        host: Where it ran.
        pid: Its process.
    """

    run_id: str
    trigger: str
    started_at: str
    ended_at: str
    status: str
    ran: tuple[str, ...]
    rows: dict[str, int]
    ingested: int
    computed: int
    error: str | None
    host: str
    pid: int

    @property
    def seconds(self) -> float | None:
        """How long it ran (None when a time does not parse)."""
        try:
            return (_parse(self.ended_at) - _parse(self.started_at)).total_seconds()
        except ValueError:
            return None


def utc_stamp(t: datetime) -> str:
    """``t`` as ISO-8601 UTC with ``Z``, to the millisecond: ``2026-12-20T05:31:07.250Z`` (a naive ``t`` is
    taken as UTC)."""
    t = t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def _parse(stamp: str) -> datetime:
    t = datetime.fromisoformat(stamp)
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t


def new_run_id(started: datetime) -> str:
    """A new run's id: ``20261220T053107Z-4242-a3f0`` (its start to the second in UTC, the pid, 4 hex digits
    that differ between the runs of one process)."""
    t = started.replace(tzinfo=UTC) if started.tzinfo is None else started.astimezone(UTC)
    return f"{t.strftime('%Y%m%dT%H%M%SZ')}-{os.getpid()}-{next(_SEQ) & 0xFFFF:04x}"


def runs_dir(root: str | Path) -> Path:
    """Where a store's run records live."""
    return Path(root) / RUNS_DIR


def append_run(root: str | Path, record: RunRecord) -> Path:
    """Write ``<root>/runs/<run_id>.json`` atomically (temporary file, then ``os.replace``).

    Returns:
        The record's path.

    Raises:
        FileExistsError: A record of that id exists already: records are never rewritten.
        ValueError: The run id is not a plain file name.
    """
    if not record.run_id or os.sep in record.run_id or record.run_id.startswith("."):
        raise ValueError(f"run id {record.run_id!r} is not a file name")
    path = runs_dir(root) / f"{record.run_id}.json"
    if path.exists():
        raise FileExistsError(f"{path}: a run record of this id exists already")
    atomic_write_bytes(path, orjson.dumps(dataclasses.asdict(record), option=orjson.OPT_INDENT_2) + b"\n")
    return path


_TYPES: dict[str, Any] = {"run_id": str, "trigger": str, "started_at": str, "ended_at": str, "status": str,
                          "ingested": int, "computed": int, "host": str, "pid": int}


def _record(data: Any) -> RunRecord:
    """A record from its parsed JSON; ValueError when a field is missing or of the wrong type (a record of a
    later version may carry more fields, which are ignored)."""
    if not isinstance(data, dict):
        raise ValueError("not an object")
    for key, kind in _TYPES.items():
        if not isinstance(data.get(key), kind) or isinstance(data.get(key), bool):
            raise ValueError(f"field {key!r}")
    ran, rows, error = data.get("ran"), data.get("rows"), data.get("error")
    if not (isinstance(ran, list) and all(isinstance(s, str) for s in ran)):
        raise ValueError("field 'ran'")
    if not (isinstance(rows, dict) and all(isinstance(n, int) for n in rows.values())):
        raise ValueError("field 'rows'")
    if error is not None and not isinstance(error, str):
        raise ValueError("field 'error'")
    return RunRecord(**{k: data[k] for k in _TYPES}, ran=tuple(ran), rows=dict(rows), error=error)


def _load(path: Path) -> RunRecord | None:
    try:
        record = _record(orjson.loads(path.read_bytes()))
        _parse(record.started_at)
        _parse(record.ended_at)
    except (OSError, ValueError):  # orjson.JSONDecodeError is a ValueError
        return None
    return record


def read_runs(root: str | Path, limit: int | None = None) -> list[RunRecord]:
    """The store's run records, newest first (by start, then id); at most ``limit``.

    Files that do not parse as a record are skipped (a killed write leaves only a temporary anyway, which is
    not read). Only the newest files are read, so a long log costs a directory listing and ``limit`` files.
    """
    d = runs_dir(root)
    if (limit is not None and limit <= 0) or not d.is_dir():
        return []
    names = sorted((p.name for p in d.glob("*.json")), reverse=True)
    out: list[RunRecord] = []
    i = 0
    while i < len(names) and (limit is None or len(out) < limit):
        # A name starts with the second the run started (the id's first 16 characters); within one second,
        # ids of different pids do not sort by start, so a second is read whole and the sort below decides.
        j = i
        while j < len(names) and names[j][:16] == names[i][:16]:
            j += 1
        out.extend(r for r in (_load(d / n) for n in names[i:j]) if r is not None)
        i = j
    out.sort(key=lambda r: (_parse(r.started_at), r.run_id), reverse=True)
    return out[:limit] if limit is not None else out
