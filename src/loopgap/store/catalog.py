"""``<root>/catalog.duckdb``: one DuckDB view per table (and ``manifest``), so any DuckDB client can query
the store (``duckdb loopgap-store/catalog.duckdb -c "from detections limit 5"``).

Views read every part through a glob, so parts added later show up without a refresh. A table that has no
part yet gets an empty view with the right column types (a glob that matches nothing is an error in
DuckDB); :func:`ensure_catalog` rebuilds the catalog when that changes. The catalog is built under a
temporary name and renamed into place, so a client holding the old file open never blocks a rebuild.
View DDL cannot take parameters, so paths are embedded as SQL string literals with quotes doubled.
"""

from __future__ import annotations

import os
from pathlib import Path

import duckdb
import orjson
import pyarrow as pa

from loopgap.store.layout import CATALOG_FILE, TMP_SUFFIX, manifest_dir, table_files, table_glob
from loopgap.store.schemas import SCHEMA_VERSION, TABLES, spec

_STATE_FILE = ".catalog.json"
_MANIFEST_COLUMNS = {
    "source_id": "VARCHAR", "kind": "VARCHAR", "path": "VARCHAR", "size_bytes": "BIGINT", "mtime_ns": "BIGINT",
    "schema_version": "INTEGER", "status": "VARCHAR", "error": "VARCHAR", "ingested_at": "VARCHAR",
    "model": "VARCHAR", "route_id": "INTEGER", "repetition": "INTEGER", "rows": "JSON", "parts": "JSON",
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


def view_sql(root: str | Path, table: str, has_files: bool) -> str:
    """The SELECT behind a table's view."""
    s = spec(table)
    cols = ", ".join(_ident(f.name) for f in s.schema)
    if has_files:
        return (f"SELECT {cols} FROM read_parquet({_literal(table_glob(root, table))}, "
                "hive_partitioning = false, union_by_name = true)")
    typed = ", ".join(f"CAST(NULL AS {duckdb_type(f.type)}) AS {_ident(f.name)}" for f in s.schema)
    return f"SELECT {typed} WHERE false"


def _manifest_sql(root: str | Path, has_files: bool) -> str:
    if has_files:
        cols = ", ".join(f"{_literal(k)}: {_literal(v)}" for k, v in _MANIFEST_COLUMNS.items())
        glob = str(manifest_dir(root).resolve() / "*.json")
        return f"SELECT * FROM read_json({_literal(glob)}, format = 'auto', columns = {{{cols}}})"
    typed = ", ".join(f"CAST(NULL AS {v}) AS {_ident(k)}" for k, v in _MANIFEST_COLUMNS.items())
    return f"SELECT {typed} WHERE false"


def _state(root: str | Path) -> dict[str, object]:
    present = {name: bool(table_files(root, name)) for name in TABLES}
    present["manifest"] = any(manifest_dir(root).glob("*.json")) if manifest_dir(root).is_dir() else False
    return {"root": str(Path(root).resolve()), "schema_version": SCHEMA_VERSION, "present": present}


def create_views(con: duckdb.DuckDBPyConnection, root: str | Path, present: dict[str, bool]) -> None:
    """Create (or replace) the view of every table, and ``manifest``, on a connection."""
    for name in TABLES:
        con.execute(f"CREATE OR REPLACE VIEW {_ident(name)} AS {view_sql(root, name, present[name])}")
    con.execute(f"CREATE OR REPLACE VIEW manifest AS {_manifest_sql(root, present['manifest'])}")


def refresh_catalog(root: str | Path) -> Path:
    """Rebuild ``catalog.duckdb`` from :data:`~loopgap.store.schemas.TABLES` and the parts present."""
    root = Path(root)
    state = _state(root)
    final = root / CATALOG_FILE
    tmp = root / f".{CATALOG_FILE}.{os.getpid()}{TMP_SUFFIX}"
    tmp.unlink(missing_ok=True)
    con = duckdb.connect(str(tmp))
    try:
        create_views(con, root, state["present"])  # type: ignore[arg-type]
        con.execute("CHECKPOINT")
    finally:
        con.close()
    Path(str(tmp) + ".wal").unlink(missing_ok=True)
    tmp.replace(final)
    (root / _STATE_FILE).write_bytes(orjson.dumps(state))
    return final


def ensure_catalog(root: str | Path) -> Path:
    """The catalog, rebuilt first if it is missing or out of date (a table gained its first part)."""
    root = Path(root)
    final = root / CATALOG_FILE
    try:
        old = orjson.loads((root / _STATE_FILE).read_bytes())
    except (OSError, orjson.JSONDecodeError):
        old = None
    if not final.is_file() or old != _state(root):
        return refresh_catalog(root)
    return final
