"""The Parquet store: schemas (the one source of truth), layout, atomic writes, manifest, DuckDB catalog.

Open a store with :func:`open_store`; read a table as a polars LazyFrame with :meth:`Store.table`, or run SQL
over the views with :meth:`Store.sql`. Later stages write with :func:`write_table`.
"""

from loopgap.store.api import Store, open_store
from loopgap.store.catalog import ensure_catalog, refresh_catalog
from loopgap.store.io import write_table
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import BASE_TABLES, DERIVED_TABLES, SCHEMA_VERSION, TABLES, TableSpec, conform, spec

__all__ = [
    "BASE_TABLES",
    "DERIVED_TABLES",
    "SCHEMA_VERSION",
    "TABLES",
    "Manifest",
    "ManifestEntry",
    "Store",
    "TableSpec",
    "conform",
    "ensure_catalog",
    "open_store",
    "refresh_catalog",
    "spec",
    "write_table",
]
