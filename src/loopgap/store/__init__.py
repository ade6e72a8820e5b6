"""The Parquet store: schemas (the one source of truth), layout, atomic writes, manifest, DuckDB catalog.

Open a store with :func:`open_store`; read a table as a polars LazyFrame with :meth:`Store.table`, or run SQL
over the views with :meth:`Store.sql`. Later stages write with :func:`write_table`.
"""

from typing import TYPE_CHECKING, Any

from loopgap.store.io import write_table
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import BASE_TABLES, DERIVED_TABLES, SCHEMA_VERSION, TABLES, TableSpec, conform, spec

if TYPE_CHECKING:
    from loopgap.store.api import Store, open_store
    from loopgap.store.catalog import refresh_catalog
    from loopgap.store.sandbox import SandboxedConnection

# The reading side (polars, DuckDB) loads on first use, so that ingest workers start without it.
_LAZY = {"Store": "loopgap.store.api", "open_store": "loopgap.store.api",
         "refresh_catalog": "loopgap.store.catalog", "SandboxedConnection": "loopgap.store.sandbox"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'loopgap.store' has no attribute {name!r}")

__all__ = [
    "BASE_TABLES",
    "DERIVED_TABLES",
    "SCHEMA_VERSION",
    "TABLES",
    "Manifest",
    "ManifestEntry",
    "SandboxedConnection",
    "Store",
    "TableSpec",
    "conform",
    "open_store",
    "refresh_catalog",
    "spec",
    "write_table",
]
