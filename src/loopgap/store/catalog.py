"""``<root>/catalog.duckdb``: one DuckDB view per table (and ``manifest``, and the views of
:mod:`loopgap.store.views`), so any DuckDB client can query the store
(``duckdb loopgap-store/catalog.duckdb -c "from detections limit 5"``).

* **Parts added later show up without a refresh**: a view reads its table through a glob. A table that has
  no part yet gets an empty view with the right column types (a glob that matches nothing is an error in
  DuckDB); ingest and recompute rebuild the catalog, under the store's lock, when that changes. The catalog
  is built under a temporary name and renamed into place, so a client holding the old file open never
  blocks a rebuild.
* **Older DuckDB clients open it**: it is written with ``storage_compatibility_version``
  :data:`STORAGE_COMPATIBILITY` (the oldest storage format this DuckDB can write that the previous stable
  line reads; the file holds view definitions only, so nothing newer is needed).
* **A moved or copied store never reads the original's files.** DuckDB resolves a relative path against
  the client's working directory, not the database file's, and a table function cannot compute its path
  (no subqueries in its arguments), so the views hold absolute paths. Each view therefore checks, with
  ``duckdb_databases()``, that this catalog is open from where it was built, and fails with a one-line
  error naming the fix otherwise. ``loopgap status``, ``ingest`` and ``recompute`` rebuild the catalog of a
  moved store for its new place (:func:`ensure_catalog`); ``loopgap query`` and :meth:`Store.sql` never write
  into a store, so they leave it as it is (they do not read it either).
* View DDL cannot take parameters, so paths are embedded as SQL string literals with quotes doubled, and
  escaped as globs (:func:`~loopgap.store.layout.glob_escape`), so a root like ``st[ab]`` reads only itself.
* Partition columns (``model``) live in the ``model=<m>`` directory names only (Hive's layout), which is what
  pandas, pyarrow, polars and DuckDB read by default; the views read them with ``hive_partitioning`` and the
  schema's types.

``loopgap query`` and :meth:`~loopgap.store.Store.sql` do not read the catalog: they build the same views in
memory over the files present (:mod:`loopgap.store.sandbox`), so a query never writes into a store.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

import duckdb
import orjson
import pyarrow as pa

from loopgap.routes import ROUTE_KEY_MACRO
from loopgap.store.io import atomic_write_bytes
from loopgap.store.layout import (
    CATALOG_FILE,
    CATALOG_STATE_FILE,
    README_FILE,
    catalog_temporaries,
    glob_escape,
    manifest_dir,
    manifest_files,
    table_files,
    table_glob,
    temp_path,
)
from loopgap.store.readme import store_readme
from loopgap.store.schemas import SCHEMA_VERSION, TABLES, spec
from loopgap.store.views import VIEWS

#: The storage format the catalog is written in: DuckDB 1.4 (LTS) and 1.5 read it, as does every newer one.
STORAGE_COMPATIBILITY = "v1.4.0"

_MANIFEST_COLUMNS = {
    "source_id": "VARCHAR", "kind": "VARCHAR", "path": "VARCHAR", "size_bytes": "BIGINT", "mtime_ns": "BIGINT",
    "schema_version": "INTEGER", "status": "VARCHAR", "error": "VARCHAR", "ingested_at": "VARCHAR",
    "model": "VARCHAR", "route_id": "VARCHAR", "repetition": "INTEGER", "rows": "JSON", "parts": "JSON",
    "replaces": "VARCHAR",
}


def duckdb_type(t: pa.DataType) -> str:
    """The DuckDB type of an Arrow type used in the schemas."""
    if pa.types.is_string(t):
        return "VARCHAR"
    if pa.types.is_float64(t):
        return "DOUBLE"
    if pa.types.is_int64(t):
        return "BIGINT"
    if pa.types.is_int32(t):
        return "INTEGER"
    if pa.types.is_boolean(t):
        return "BOOLEAN"
    if pa.types.is_timestamp(t):
        return "TIMESTAMPTZ" if t.tz else "TIMESTAMP"
    raise ValueError(f"no DuckDB type for {t}")


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


#: Where a view reads from: a glob (the catalog), a list of files (a query's snapshot), or nothing yet.
Source = str | Sequence[str] | None


def _paths_literal(source: str | Sequence[str]) -> str:
    if isinstance(source, str):
        return _literal(source)
    return "[" + ", ".join(_literal(p) for p in source) + "]"


def view_sql(table: str, source: Source, guard: str | None = None) -> str:
    """The SELECT behind a table's view.

    Args:
        table: Table name.
        source: An escaped glob (:func:`~loopgap.store.layout.table_glob`), a list of escaped file paths, or
            None for a table without parts (an empty, typed view).
        guard: A SQL boolean; where it is false the view raises instead of returning rows (the catalog's
            moved-store check).
    """
    s = spec(table)
    cols = ", ".join(_ident(f.name) for f in s.schema)
    if source is not None and (isinstance(source, str) or len(source)):
        if s.partition_by:
            types = ", ".join(f"{_literal(k)}: {_literal(duckdb_type(s.schema.field(k).type))}"
                              for k in s.partition_by)
            hive = f"hive_partitioning = true, hive_types = {{{types}}}"
        else:
            hive = "hive_partitioning = false"
        where = f" WHERE {guard}" if guard else ""
        # Not union_by_name: every part is conformed to the schema before it is written, so the files agree,
        # and merging schemas by name doubled a scan's cost over 576 parts (0.11 s -> 0.23 s). A store of an
        # older schema version is upgraded (by ingest or recompute) before it is read.
        return f"SELECT {cols} FROM read_parquet({_paths_literal(source)}, {hive}){where}"
    typed = ", ".join(f"CAST(NULL AS {duckdb_type(f.type)}) AS {_ident(f.name)}" for f in s.schema)
    return f"SELECT {typed} WHERE false"


def moved_guard(catalog: Path) -> str:
    """A SQL boolean, true only while the catalog at ``catalog`` is open from that path, else an error.

    Both the path as given and as resolved count, so a store reached through a symlink still reads.
    """
    paths = sorted({str(catalog.absolute()), str(catalog.resolve())})
    listed = ", ".join(_literal(p) for p in paths)
    message = (f"this catalog was built for {catalog.parent.resolve()}, and the store has moved or been copied; "
               "run `loopgap status --store <the store>` once where it is now, to rebuild its catalog")
    return (f"(CASE WHEN (SELECT count(*) FROM duckdb_databases() WHERE path IN ({listed})) > 0 THEN true "
            f"ELSE error({_literal(message)}) END)")


def _manifest_sql(source: Source, guard: str | None = None) -> str:
    if source is not None and (isinstance(source, str) or len(source)):
        cols = ", ".join(f"{_literal(k)}: {_literal(v)}" for k, v in _MANIFEST_COLUMNS.items())
        where = f" WHERE {guard}" if guard else ""
        return f"SELECT * FROM read_json({_paths_literal(source)}, format = 'auto', columns = {{{cols}}}){where}"
    typed = ", ".join(f"CAST(NULL AS {v}) AS {_ident(k)}" for k, v in _MANIFEST_COLUMNS.items())
    return f"SELECT {typed} WHERE false"


def _state(root: str | Path) -> dict[str, object]:
    present = {name: bool(table_files(root, name)) for name in TABLES}
    present["manifest"] = bool(manifest_files(root))
    return {"root": str(Path(root).resolve()), "schema_version": SCHEMA_VERSION, "present": present}


def create_views(con: duckdb.DuckDBPyConnection, sources: Mapping[str, Source],
                 only: Collection[str] | None = None, guard: str | None = None) -> None:
    """Create (or replace) the view of every table, ``manifest`` and the store's views on a connection, and
    (``only`` None) the ``route_key`` macro.

    Args:
        con: The connection.
        sources: Per table name, and ``manifest``, where its view reads from (see :func:`view_sql`); a name
            left out gets an empty view.
        only: Create these views only (default: all). A store view (:data:`~loopgap.store.views.VIEWS`)
            reads its tables' views, which must exist or be created with it.
        guard: See :func:`view_sql`.
    """
    for name in TABLES:
        if only is None or name in only:
            con.execute(f"CREATE OR REPLACE VIEW {_ident(name)} AS {view_sql(name, sources.get(name), guard)}")
    if only is None or "manifest" in only:
        con.execute(f"CREATE OR REPLACE VIEW manifest AS {_manifest_sql(sources.get('manifest'), guard)}")
    for view in VIEWS.values():
        if only is None or view.name in only:
            con.execute(f"CREATE OR REPLACE VIEW {_ident(view.name)} AS {view.sql}")
    if only is None:
        con.execute(ROUTE_KEY_MACRO)  # ORDER BY route_key(route_id): routes in natural order (loopgap.routes)


def catalog_sources(root: str | Path, present: Mapping[str, bool]) -> dict[str, Source]:
    """The catalog's sources: a glob per table that has parts, so parts added later show up."""
    root = Path(root)
    out: dict[str, Source] = {name: table_glob(root, name) if present[name] else None for name in TABLES}
    out["manifest"] = glob_escape(manifest_dir(root).resolve()) + "/*.json" if present["manifest"] else None
    return out


def refresh_catalog(root: str | Path) -> Path:
    """Rebuild ``catalog.duckdb`` from :data:`~loopgap.store.schemas.TABLES` and the parts present, and the
    store's ``README.md`` (:mod:`loopgap.store.readme`) if it is missing or out of date.

    Call it with the store's lock held (ingest and recompute do): it writes into the store. The temporaries
    of an earlier refresh that was killed (another pid's name, so never overwritten by this one) are swept
    first; under the lock no other refresh can be running.
    """
    root = Path(root)
    state = _state(root)
    final = root / CATALOG_FILE
    tmp = temp_path(final)
    for leftover in catalog_temporaries(root):
        leftover.unlink(missing_ok=True)
    # DuckDB names a database's WAL by inserting ".wal" before the first "?" of its path, so a root such as
    # "st?" cannot hold an open database: the catalog is then built elsewhere and copied in.
    outside = "?" in str(tmp.resolve())
    build = Path(tempfile.mkdtemp(prefix="loopgap-catalog-")) / CATALOG_FILE if outside else tmp
    try:
        con = duckdb.connect(str(build), config={"storage_compatibility_version": STORAGE_COMPATIBILITY})
        try:
            create_views(con, catalog_sources(root, state["present"]),  # type: ignore[arg-type]
                         guard=moved_guard(final))
            con.execute("CHECKPOINT")
        finally:
            con.close()
        Path(str(build) + ".wal").unlink(missing_ok=True)
        if outside:
            shutil.copyfile(build, tmp)
    finally:
        if outside:
            shutil.rmtree(build.parent, ignore_errors=True)
    tmp.replace(final)
    readme = root / README_FILE
    text = store_readme().encode()
    if not readme.is_file() or readme.read_bytes() != text:
        atomic_write_bytes(readme, text)
    atomic_write_bytes(root / CATALOG_STATE_FILE, orjson.dumps(state))
    return final


#: :func:`_recorded_state` of a store whose state file is missing or unreadable.
_UNRECORDED = object()


def _recorded_state(root: Path) -> object:
    """What the last refresh recorded (:func:`_state`), or :data:`_UNRECORDED`."""
    try:
        return orjson.loads((root / CATALOG_STATE_FILE).read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return _UNRECORDED


def catalog_is_current(root: str | Path) -> bool:
    """Whether ``catalog.duckdb`` exists and matches the store (same root, schema, tables with parts).

    A store that was moved, or a table that gained its first part outside ingest, makes it stale until the
    next ``loopgap ingest``, ``recompute`` or ``status`` (:func:`ensure_catalog`); queries never read
    it, so they are not affected.
    """
    root = Path(root)
    old = _recorded_state(root)
    return old is not _UNRECORDED and (root / CATALOG_FILE).is_file() and old == _state(root)


def catalog_moved(root: str | Path) -> bool:
    """Whether ``catalog.duckdb`` was built for another root (the store was moved or copied).

    Cheap (one small file read), unlike :func:`catalog_is_current`, which lists every part.
    """
    root = Path(root)
    old = _recorded_state(root)
    if old is _UNRECORDED:
        return (root / CATALOG_FILE).is_file()
    return not isinstance(old, dict) or old.get("root") != str(root.resolve())


def ensure_catalog(root: str | Path) -> bool:
    """Rebuild the catalog of a moved or copied store, if the store can be locked now.

    Best effort, for ``loopgap status``: a read-only store, or one another process is writing (that process
    refreshes the catalog itself), is left as it is; queries do not read the catalog.

    Returns:
        Whether the catalog was rebuilt.
    """
    from loopgap.errors import StoreError
    from loopgap.store.lock import store_lock

    root = Path(root)
    if not catalog_moved(root):
        return False
    try:
        with store_lock(root):
            if not catalog_moved(root):
                return False
            refresh_catalog(root)
            return True
    except (StoreError, OSError, duckdb.Error):
        return False
