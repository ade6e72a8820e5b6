"""The Python API of a store: ``open_store(path).table("detections")`` and ``.sql("select ...")``."""

from __future__ import annotations

import os
from pathlib import Path

import duckdb
import polars as pl
import pyarrow as pa

from loopgap.errors import QueryError, StoreError
from loopgap.store.catalog import ensure_catalog
from loopgap.store.layout import CATALOG_FILE, manifest_dir, table_files, table_glob
from loopgap.store.manifest import Manifest
from loopgap.store.schemas import TABLES, polars_schema, spec


class Store:
    """A store root opened for reading.

    Args:
        root: The store root (must exist).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def table(self, name: str) -> pl.LazyFrame:
        """A table as a polars LazyFrame with the schema's dtypes (empty if nothing was written yet).

        Raises:
            SchemaMismatchError: Unknown table.
        """
        spec(name)
        schema = polars_schema(name)
        if not table_files(self.root, name):
            return pl.LazyFrame(schema=schema)
        return pl.scan_parquet(table_glob(self.root, name), hive_partitioning=False, schema=schema)

    def connect(self) -> duckdb.DuckDBPyConnection:
        """A read-only DuckDB connection to ``catalog.duckdb`` (rebuilt first if out of date)."""
        catalog = ensure_catalog(self.root)
        try:
            return duckdb.connect(str(catalog), read_only=True)
        except duckdb.Error as exc:
            raise StoreError(self.root, f"cannot open {catalog.name}: {_first_line(exc)}") from None

    def sql(self, query: str, params: dict[str, object] | None = None) -> pa.Table:
        """Run SQL over the table views on a read-only connection.

        Args:
            query: One SQL statement; tables are named as in :data:`~loopgap.store.schemas.TABLES`.
            params: DuckDB named parameters (``$name`` in the query).

        Returns:
            The result as an Arrow table.

        Raises:
            QueryError: The query failed (message: DuckDB's first line).
        """
        con = self.connect()
        try:
            rel = con.sql(query, params=params) if params else con.sql(query)
            result = rel.to_arrow_table() if rel is not None else pa.table({})
        except duckdb.Error as exc:
            raise QueryError(_first_line(exc)) from None
        finally:
            con.close()
        return result

    def sql_polars(self, query: str, params: dict[str, object] | None = None) -> pl.DataFrame:
        """:meth:`sql` as a polars DataFrame."""
        return pl.DataFrame(self.sql(query, params))

    def manifest(self) -> Manifest:
        """The manifest, loaded now."""
        return Manifest(self.root)

    def row_counts(self) -> dict[str, int]:
        """Rows per table (from Parquet footers, without reading data)."""
        import pyarrow.parquet as pq

        return {name: sum(pq.ParquetFile(p).metadata.num_rows for p in table_files(self.root, name))
                for name in TABLES}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def default_root() -> str:
    """``$LOOPGAP_STORE`` or ``./loopgap-store``."""
    from loopgap.config import STORE_ENV, StoreConfig

    return os.environ.get(STORE_ENV) or StoreConfig().root


def open_store(path: str | Path | None = None) -> Store:
    """Open an existing store.

    Args:
        path: Store root; default ``$LOOPGAP_STORE`` or ``./loopgap-store``.

    Returns:
        The store.

    Raises:
        StoreError: No store at that path.
    """
    root = Path(path if path is not None else default_root())
    markers = (manifest_dir(root), root / "tables", root / "derived", root / CATALOG_FILE)
    if not (root.is_dir() and any(m.exists() for m in markers)):
        raise StoreError(root, "no store here (run `loopgap ingest LOGS --store PATH` first)")
    return Store(root)
