"""Bring a store written by an older schema version up to this one, in place (ingest and recompute do it first).

The manifest says which entries are older (``schema_version``). Version 1 -> 2 added ``outcomes.recorded_at``,
the source file's modification time, which the ``outcome`` view's precedence rule orders by. A version-1
part has no such column; read as it is, it would give NULLs, which sort last and so silently change which
of several runs wins. Its manifest entry kept the file's ``mtime_ns`` from when it was ingested (the value a
version-2 ingest records), so each such part is rewritten with it, and only then is its entry marked as the
current version: a run killed in between leaves the entry old, and the next run rewrites the part again
with the same value. Version 2 also keeps the partition column (``model``) out of the files, in the
``model=<m>`` directory names only, so every part that still holds it is rewritten without it (rows
unchanged). Version 2 -> 3 made route ids strings: every file of every table with an integer ``route_id``
is rewritten with the id the index reads as (``RouteScenario_N``, :mod:`loopgap.routes`), rows, row groups and
pack footers unchanged, and the manifest entries' integers read as the same ids. Nothing else changes; episode
ids and fingerprints stay, so no episode is recomputed.

Commands that only read (``status``, ``report``, the store-wide stages) refuse an older store with a one-line
message instead (:func:`outdated_message`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from loopgap.errors import StoreError
from loopgap.ingest.outcome import with_recorded_at
from loopgap.store.io import commit, rewrite_route_ids, rewrite_without_partitions, stage
from loopgap.store.layout import part_path, table_files
from loopgap.store.manifest import Manifest, ManifestEntry, outdated, outdated_message
from loopgap.store.schemas import DERIVED_TABLES, SCHEMA_VERSION, TABLES

__all__ = ["outdated", "outdated_message", "upgrade_store"]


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
    # Version 3: string route ids, in every file (loose or pack) first, since every later read conforms to the
    # current schema. Each file is rewritten atomically and skipped once done, so a killed run comes back here.
    for table in TABLES:
        for path in table_files(root, table):
            rewrite_route_ids(path, table)
    v1 = [e for e in old if e.schema_version < 2]
    if v1:
        _upgrade_v1(root, manifest, v1)
    for entry in old:
        if entry.schema_version >= 2:
            manifest.put(dataclasses.replace(entry, schema_version=SCHEMA_VERSION))
    return len(old)


def _upgrade_v1(root: Path, manifest: Manifest, v1: list[ManifestEntry]) -> None:
    """Version 1 -> 2 for these entries, each marked current once its parts are rewritten."""
    # Derived parts have no manifest entries: those of the older layout are rewritten first, while the
    # entries still say v1, so an interrupted upgrade comes back here.
    for table in DERIVED_TABLES:
        for path in table_files(root, table):
            rewrite_without_partitions(path, table)
    import polars as pl

    from loopgap.store.api import Store

    # Store(...) and not open_store: opening checks the catalog, whose outcome view needs the column added here.
    rows = Store(root).table("outcomes").collect()
    for entry in v1:
        if any(table == "outcomes" for table, _ in entry.parts):
            part = rows.filter(pl.col("source_id") == entry.source_id).drop("recorded_at").to_arrow()
            model = next(m for t, m in entry.parts if t == "outcomes")
            commit([stage(root, "outcomes", with_recorded_at(part, entry.mtime_ns), name=entry.source_id,
                          partition={"model": model})])
        # Version 2 also keeps partition columns (model) out of the files, in the directory names only.
        for table, model in entry.parts:
            path = part_path(root, table, entry.source_id, {"model": model})
            if path.is_file():
                rewrite_without_partitions(path, table)
        manifest.put(dataclasses.replace(entry, schema_version=SCHEMA_VERSION))
