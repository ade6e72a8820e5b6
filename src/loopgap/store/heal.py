"""Repair what a killed writer left in a store: the manifest is the commit record, everything else is swept.

Writers (ingest, recompute) write under temporary names, rename into place, and record in the manifest
last, so after a ``kill -9`` a store can hold temporaries, parts that no manifest entry owns, and the
superseded episode of an unfinished ``--replace``. :func:`heal` removes those for the base tables (ingest
calls it first); :func:`heal_derived` sweeps the derived tables' and the pipeline state's temporaries
(recompute calls it first). Call both with the store lock held (:func:`loopgap.store.lock.store_lock`), or
they may remove a file another process is writing.
"""

from __future__ import annotations

from pathlib import Path

from loopgap.errors import StoreError
from loopgap.store import packs
from loopgap.store.io import sweep_temporaries
from loopgap.store.layout import (
    DERIVED_STATE_DIR,
    PACK_INDEX_DIR,
    TMP_SUFFIX,
    catalog_temporaries,
    manifest_dir,
)
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.runs import runs_dir
from loopgap.store.schemas import BASE_TABLES, DERIVED_TABLES


def remove_parts(root: Path, entry: ManifestEntry) -> None:
    """Delete the rows of every part a manifest entry records (the entry itself stays): its loose parts, or
    its members of packs (which are written again without them)."""
    for table in dict.fromkeys(table for table, _ in entry.parts):
        packs.drop(root, table, [entry.source_id])


def _sweep_dir(d: Path) -> int:
    n = 0
    if d.is_dir():
        for tmp in d.glob(f".*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)
            n += 1
    return n


def heal(root: str | Path) -> int:
    """Repair what a killed run left behind; returns how many files were removed.

    Removes temporary files (the catalog's too), parts of base tables that no manifest entry owns (loose,
    or members of packs), the superseded episode of an unfinished ``--replace``, and what a killed compaction
    left (:func:`loopgap.store.packs.heal`). Call it with the store lock held.

    Raises:
        StoreError: A manifest entry cannot be parsed: its parts would look like orphans, so nothing is removed.
    """
    root = Path(root)
    mdir = manifest_dir(root)
    manifest = Manifest(root)
    if manifest.damaged:
        path, why = min(manifest.damaged.items())
        raise StoreError(root, f"manifest entry {path.name} is damaged ({why}); nothing was changed: restore "
                         f"it, or move it out of {mdir} to have its file ingested again")
    n = sweep_temporaries(root, BASE_TABLES)
    for tmp in catalog_temporaries(root):
        tmp.unlink(missing_ok=True)
        n += 1
    n += _sweep_dir(mdir) + _sweep_dir(mdir / PACK_INDEX_DIR)
    for entry in list(manifest.entries.values()):
        old = manifest.entries.get(entry.replaces or "")
        if old is not None and old.source_id != entry.source_id:
            remove_parts(root, old)
            manifest.remove(old.source_id)
            n += 1
    owned = {e.source_id for e in manifest.entries.values() if e.status != "quarantined"}
    for table in BASE_TABLES:
        n += packs.heal(root, table, owned)
    return n


def heal_derived(root: str | Path) -> int:
    """Remove the temporaries a killed recompute left (derived tables, pipeline state, the run log); returns
    how many.

    Parts of the derived tables are not removed here, but for those a pack supersedes (a killed compaction):
    recompute replaces or removes them from its plan, and the fingerprints recorded after them say which are
    current. Call it with the store lock held.
    """
    root = Path(root)
    n = sweep_temporaries(root, DERIVED_TABLES) + _sweep_dir(manifest_dir(root) / DERIVED_STATE_DIR)
    n += _sweep_dir(manifest_dir(root) / PACK_INDEX_DIR) + _sweep_dir(runs_dir(root))
    return n + sum(packs.heal(root, table) for table in DERIVED_TABLES if table in packs.PACKED_TABLES)
