"""Bring a store written by an older schema version up to this one, in place (ingest and recompute do it first).

The manifest says which entries are older (``schema_version``). Version 1 -> 2 added ``outcomes.recorded_at``,
the source file's modification time, which the ``outcome`` view's precedence rule orders by. A version-1
part has no such column; read as it is, it would give NULLs, which sort last and so silently change which
of several runs wins. Its manifest entry kept the file's ``mtime_ns`` from when it was ingested (the value a
version-2 ingest records), so each such part is rewritten with it, and only then is its entry marked as the
current version: a run killed in between leaves the entry old, and the next run rewrites the part again
with the same value. Nothing else changes; episode ids and fingerprints stay, so no episode is recomputed.

Commands that only read (``status``, ``report``, the store-wide stages) refuse an older store with a one-line
message instead (:func:`outdated_message`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from loopgap.errors import StoreError
from loopgap.ingest.outcome import with_recorded_at
from loopgap.store.io import commit, stage
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import SCHEMA_VERSION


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
            f"loopgap writes v{SCHEMA_VERSION}: outcomes.recorded_at); run `loopgap recompute` or `loopgap "
            "ingest` to upgrade the store in place")


def upgrade_store(root: str | Path, manifest: Manifest | None = None) -> int:
    """Upgrade every older entry's parts to :data:`SCHEMA_VERSION`; returns how many entries were upgraded.

    Call it with the store's lock held, after :func:`loopgap.store.heal.heal`.

    Args:
        root: Store root.
        manifest: Its manifest, if loaded already (updated in place).

    Raises:
        StoreError: An entry names a schema version newer than this loopgap's.
    """
    root = Path(root)
    manifest = manifest if manifest is not None else Manifest(root)
    newer = sorted(e.schema_version for e in manifest.entries.values() if e.schema_version > SCHEMA_VERSION)
    if newer:
        raise StoreError(root, f"written by store schema v{newer[-1]}, newer than this loopgap's "
                         f"v{SCHEMA_VERSION}; upgrade loopgap")
    old = outdated(manifest)
    if not old:
        return 0
    import polars as pl

    from loopgap.store.api import Store

    # Store(...) and not open_store: opening checks the catalog, whose outcome view needs the column added here.
    rows = Store(root).table("outcomes").collect()
    for entry in old:
        if any(table == "outcomes" for table, _ in entry.parts):
            part = rows.filter(pl.col("source_id") == entry.source_id).drop("recorded_at").to_arrow()
            model = next(m for t, m in entry.parts if t == "outcomes")
            commit([stage(root, "outcomes", with_recorded_at(part, entry.mtime_ns), name=entry.source_id,
                          partition={"model": model})])
        manifest.put(dataclasses.replace(entry, schema_version=SCHEMA_VERSION))
    return len(old)
