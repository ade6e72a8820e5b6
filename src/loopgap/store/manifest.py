"""The manifest: one JSON entry per ingested (or quarantined) input file.

An entry says what was ingested (kind, episode identity), from where (path, size, mtime), its content hash
(``source_id``: SHA-256 of the bytes, which is also the ``episode_id`` of a log), the store schema version,
the status (``ok``, ``incomplete`` or ``quarantined``) with the error, when, and which parts it wrote. Each
entry is its own file, ``<root>/manifest/<source_id>.json``, written atomically *after* the parts it
describes, so the manifest is the commit record: parts without an entry are orphans of a killed run, which
:func:`loopgap.store.heal.heal` removes.

The pipeline's state lives here too (:class:`DerivedState`): per stage, the fingerprint of every episode's
part, ``<root>/manifest/derived/<stage>.json``, written after the parts it describes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import orjson

from loopgap import routes
from loopgap.store.io import atomic_write_bytes
from loopgap.store.layout import derived_state_path, manifest_dir, manifest_files
from loopgap.store.schemas import SCHEMA_VERSION

Status = Literal["ok", "incomplete", "quarantined"]
Kind = Literal["mcap", "leaderboard"]


@dataclass(frozen=True)
class ManifestEntry:
    """One ingested input file.

    Attributes:
        source_id: SHA-256 (hex) of the file's bytes; the ``episode_id`` of a log.
        kind: ``mcap`` or ``leaderboard``.
        path: Absolute path when it was ingested.
        size_bytes: File size.
        mtime_ns: Modification time, for the fast unchanged-file check.
        schema_version: Store schema version it was written with.
        status: ``ok``, ``incomplete`` (truncated or no outcome) or ``quarantined`` (nothing written).
        error: Why it is incomplete or quarantined (one line), else empty.
        ingested_at: ISO-8601 UTC time.
        model: Episode model (or leaderboard model).
        route_id: Episode route (None for a leaderboard file).
        repetition: Episode repetition (None for a leaderboard file).
        rows: Rows written per table.
        parts: ``[table, model]`` of every part written, so the entry's data can be found and removed.
        replaces: ``source_id`` of an entry this one replaced (``--replace``).
    """

    source_id: str
    kind: Kind
    path: str
    size_bytes: int
    mtime_ns: int
    schema_version: int
    status: Status
    error: str = ""
    ingested_at: str = ""
    model: str | None = None
    route_id: str | None = None
    repetition: int | None = None
    rows: dict[str, int] = field(default_factory=dict)
    parts: list[list[str]] = field(default_factory=list)
    replaces: str | None = None

    @property
    def identity(self) -> tuple[str, str, int] | None:
        """(model, route_id, repetition) of an episode, else None."""
        if self.kind != "mcap" or self.model is None or self.route_id is None or self.repetition is None:
            return None
        return (self.model, self.route_id, self.repetition)

    def to_json(self) -> bytes:
        """The entry's file content."""
        return orjson.dumps(dataclasses.asdict(self), option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS)

    @classmethod
    def from_json(cls, data: bytes) -> ManifestEntry:
        """Parse an entry file (unknown keys are ignored, for forward compatibility)."""
        raw: dict[str, Any] = orjson.loads(data)
        names = {f.name for f in dataclasses.fields(cls)}
        # An entry of store schema 2 or older holds the route as an integer index (loopgap.routes).
        if isinstance(raw.get("route_id"), int):
            raw["route_id"] = routes.route_id(raw["route_id"])
        return cls(**{k: v for k, v in raw.items() if k in names})


def _reason(exc: BaseException) -> str:
    if isinstance(exc, orjson.JSONDecodeError):
        return "not JSON"
    if isinstance(exc, OSError):
        return f"cannot read ({exc.strerror or exc})"
    if isinstance(exc, AttributeError):
        return "not a JSON object"
    return f"not a manifest entry ({str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})"


class Manifest:
    """The manifest of one store, loaded into memory.

    Args:
        root: Store root.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.dir = manifest_dir(root)
        self.entries: dict[str, ManifestEntry] = {}
        #: Entry files that cannot be parsed, with why. Readers skip them; :func:`loopgap.store.heal.heal` refuses
        #: to run while there are any, since it would take that entry's parts for orphans and delete them.
        self.damaged: dict[Path, str] = {}
        for p in manifest_files(root):
            try:
                entry = ManifestEntry.from_json(p.read_bytes())
            except (OSError, ValueError, TypeError, AttributeError) as exc:
                self.damaged[p] = _reason(exc)
                continue
            if entry.source_id != p.stem:
                self.damaged[p] = f"it names source_id {str(entry.source_id)[:80]!r}, not its file name"
                continue
            self.entries[entry.source_id] = entry
        self._identities = {e.identity: e for e in self.entries.values()
                            if e.identity is not None and e.status != "quarantined"}

    def by_path(self) -> dict[str, ManifestEntry]:
        """Entries by the path they were ingested from (the newest wins)."""
        out: dict[str, ManifestEntry] = {}
        for e in sorted(self.entries.values(), key=lambda e: e.ingested_at):
            out[e.path] = e
        return out

    def by_identity(self) -> dict[tuple[str, str, int], ManifestEntry]:
        """Stored (not quarantined) episodes by (model, route_id, repetition); kept up to date by put/remove."""
        return self._identities

    def put(self, entry: ManifestEntry) -> None:
        """Write an entry atomically (temporary name, then rename)."""
        atomic_write_bytes(self.dir / f"{entry.source_id}.json", entry.to_json())
        self.entries[entry.source_id] = entry
        if entry.identity is not None and entry.status != "quarantined":
            self._identities[entry.identity] = entry

    def remove(self, source_id: str) -> None:
        """Drop an entry (its parts must already be gone)."""
        (self.dir / f"{source_id}.json").unlink(missing_ok=True)
        old = self.entries.pop(source_id, None)
        if old is not None and old.identity is not None and self._identities.get(old.identity) is old:
            del self._identities[old.identity]


class DerivedState:
    """Fingerprints of the pipeline's per-episode parts, one file per stage (``{episode_id: fingerprint}``).

    A fingerprint is recorded after the part it describes is written, so a part without one (a run killed
    in between) is recomputed; a damaged or missing file reads as empty, which recomputes that stage.

    Args:
        root: Store root.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def read(self, stage: str) -> dict[str, str]:
        """The fingerprints recorded for a stage."""
        try:
            data = orjson.loads(derived_state_path(self.root, stage).read_bytes())
        except (OSError, orjson.JSONDecodeError):
            return {}
        return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}

    def write(self, stage: str, fingerprints: dict[str, str]) -> None:
        """Replace a stage's fingerprints atomically."""
        atomic_write_bytes(derived_state_path(self.root, stage),
                           orjson.dumps(dict(sorted(fingerprints.items())), option=orjson.OPT_INDENT_2))


def outdated(manifest: Manifest) -> list[ManifestEntry]:
    """The stored (not quarantined) entries written by an older schema version, in source_id order."""
    return sorted((e for e in manifest.entries.values()
                   if e.status != "quarantined" and e.schema_version < SCHEMA_VERSION), key=lambda e: e.source_id)


def outdated_message(manifest: Manifest) -> str:
    """One line saying the store must be upgraded first (empty when it is current)."""
    old = outdated(manifest)
    if not old:
        return ""
    versions = ", ".join(f"v{v}" for v in sorted({e.schema_version for e in old}))
    return (f"{len(old)} manifest entr{'y' if len(old) == 1 else 'ies'} written by store schema {versions} (this "
            f"loopgap writes v{SCHEMA_VERSION}: string route ids, outcomes.recorded_at, model in directory names "
            "only); run `loopgap recompute` or `loopgap ingest` to upgrade the store in place")
