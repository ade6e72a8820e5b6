"""The Python API of a store: ``open_store(path).table("detections")`` and ``.sql("select ...")``.

SQL runs in the sandbox of :mod:`loopgap.store.sandbox` (docs/security.md): one read-only statement over the
store's tables, with a timeout and a memory cap, and nothing written anywhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import polars as pl
import pyarrow as pa

from loopgap.config import QueryConfig
from loopgap.errors import StoreError
from loopgap.store.layout import CATALOG_FILE, manifest_dir, table_files
from loopgap.store.manifest import Manifest
from loopgap.store.sandbox import SandboxedConnection
from loopgap.store.schemas import TABLES, polars_schema, spec


class Store:
    """A store root opened for reading.

    Args:
        root: The store root (must exist).
        query: Limits of :meth:`sql` and :meth:`connect` (the ``[query]`` section; default its defaults).
    """

    def __init__(self, root: str | Path, query: QueryConfig | None = None) -> None:
        self.root = Path(root)
        self.query = query or QueryConfig()

    def table(self, name: str) -> pl.LazyFrame:
        """A table as a polars LazyFrame with the schema's dtypes (empty if nothing was written yet).

        Raises:
            SchemaMismatchError: Unknown table.
        """
        spec(name)
        schema = polars_schema(name)
        files = table_files(self.root, name)
        if not files:
            return pl.LazyFrame(schema=schema)
        # The files themselves, not a glob: a root such as ``st[ab]`` would glob another store's parts.
        return pl.scan_parquet([str(p) for p in files], hive_partitioning=False, schema=schema, glob=False)

    def connect(self) -> SandboxedConnection:
        """A sandboxed DuckDB connection over the tables present now (see :mod:`loopgap.store.sandbox`).

        Raises:
            QueryError: DuckDB cannot open the store's files.
        """
        return SandboxedConnection(self.root, self.query)

    def sql(self, query: str, params: dict[str, object] | None = None, *,
            timeout_s: float | None = None) -> pa.Table:
        """Run one read-only SQL statement over the table views, in the sandbox.

        Args:
            query: One SQL statement; tables are named as in :data:`~loopgap.store.schemas.TABLES`.
            params: DuckDB named parameters (``$name`` in the query).
            timeout_s: Overrides ``[query] timeout_s`` for this call.

        Returns:
            The result as an Arrow table.

        Raises:
            QueryError: The query was refused, failed, timed out or ran out of memory (one line).
        """
        with self.connect() as con:
            return con.sql(query, params, timeout_s=timeout_s)

    def sql_polars(self, query: str, params: dict[str, object] | None = None, *,
                   timeout_s: float | None = None) -> pl.DataFrame:
        """:meth:`sql` as a polars DataFrame."""
        return pl.DataFrame(self.sql(query, params, timeout_s=timeout_s))

    def manifest(self) -> Manifest:
        """The manifest, loaded now."""
        return Manifest(self.root)

    def row_counts(self) -> dict[str, int]:
        """Rows per table (from Parquet footers, without reading data)."""
        import pyarrow.parquet as pq

        return {name: sum(pq.ParquetFile(p).metadata.num_rows for p in table_files(self.root, name))
                for name in TABLES}


def default_root() -> str:
    """``$LOOPGAP_STORE`` or ``./loopgap-store``."""
    from loopgap.config import STORE_ENV, StoreConfig

    return os.environ.get(STORE_ENV) or StoreConfig().root


def open_store(path: str | Path | None = None, query: QueryConfig | None = None) -> Store:
    """Open an existing store.

    Args:
        path: Store root; default ``$LOOPGAP_STORE`` or ``./loopgap-store``.
        query: Limits of its SQL (the ``[query]`` section).

    Returns:
        The store.

    Raises:
        StoreError: No store at that path.
    """
    root = Path(path if path is not None else default_root())
    markers = (manifest_dir(root), root / "tables", root / "derived", root / CATALOG_FILE)
    if not (root.is_dir() and any(m.exists() for m in markers)):
        raise StoreError(root, "no store here (run `loopgap ingest LOGS --store PATH` first)")
    return Store(root, query)
