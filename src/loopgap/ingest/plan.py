"""What to ingest: the walk of the input paths, sorted against the manifest before any file is read.

A file whose path, size and mtime match a stored manifest entry (of the current schema) is skipped without
being read; a path the walk refused is quarantined; a file gone since the walk is reported as vanished. The
rest are MCAP logs for the workers and JSON files for the parent. Files of one content are found here too
(:func:`copies`), so that only the first of them (in path order) is converted: one worker would otherwise
stage two copies of one content under one temporary name.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from loopgap.ingest.episode import HEAVY_TOPICS
from loopgap.ingest.outcome import FileOutcome, vanished
from loopgap.logs.reader import LogFile
from loopgap.logs.walk import Walk
from loopgap.logs.walk import walk as walk_paths
from loopgap.store.manifest import ManifestEntry
from loopgap.store.schemas import SCHEMA_VERSION

#: The names ingest looks for in a directory.
SUFFIXES = (".mcap", ".json")


def walk(paths: list[str | Path]) -> Walk:
    """The ``*.mcap`` and ``*.json`` files under the paths (see :func:`loopgap.logs.walk.walk`)."""
    return walk_paths(paths, SUFFIXES, done="ingested")


@dataclass(frozen=True)
class Inputs:
    """The walk's files, sorted by what ingest does with each.

    Attributes:
        settled: Outcomes known without reading a file, in walk order: refused paths (quarantined), files
            vanished since the walk, and files unchanged since they were stored (skipped).
        logs: Files to convert in the workers (every name but ``*.json``), in path order.
        boards: ``*.json`` files, read in the parent as leaderboard results, in path order.
        sizes: The size of each file of ``logs`` and ``boards``, in bytes (equal content needs equal size).
    """

    settled: list[FileOutcome]
    logs: list[Path]
    boards: list[Path]
    sizes: dict[Path, int]


def sort_inputs(found: Walk, by_path: Mapping[str, ManifestEntry]) -> Inputs:
    """Sort the walk's files against the manifest (one ``stat`` per file, no file read).

    Args:
        found: The walk.
        by_path: Manifest entries by the path they were ingested from.
    """
    settled = [FileOutcome(str(p), "quarantined", "", "quarantined", error=f"{p}: {problem}")
               for p, problem in found.refused]
    inputs = Inputs(settled, [], [], {})
    for f in found.files:
        entry = by_path.get(str(f))
        try:
            st = f.stat()
        except FileNotFoundError:
            settled.append(vanished(str(f), "mcap" if f.suffix == ".mcap" else "leaderboard"))
            continue
        inputs.sizes[f] = st.st_size
        if entry is not None and entry.status != "quarantined" and entry.schema_version == SCHEMA_VERSION \
                and entry.size_bytes == st.st_size and entry.mtime_ns == st.st_mtime_ns:
            settled.append(FileOutcome(str(f), "skipped", entry.kind, entry.status, entry.source_id, entry.error,
                                       size_bytes=st.st_size, model=entry.model, route_id=entry.route_id))
        elif f.suffix == ".json":
            inputs.boards.append(f)
        else:
            inputs.logs.append(f)
    return inputs


def log_id(path: Path) -> str | None:
    """The ``source_id`` a worker would give a log; the bytes' hash for a file that is not MCAP."""
    try:
        with LogFile(str(path), set(HEAVY_TOPICS)) as log:
            return log.source_id
    except Exception:  # noqa: BLE001, S110 - the worker says what is wrong with it; here only its identity counts
        pass
    return bytes_id(path)


def bytes_id(path: Path) -> str | None:
    """SHA-256 of a file's bytes (the ``source_id`` of a leaderboard file); None if it cannot be read."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def copies(files: list[Path], sizes: Mapping[Path, int], content_id: Callable[[Path], str | None],
           ) -> dict[Path, Path]:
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
