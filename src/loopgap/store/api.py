"""The Python API of a store: ``open_store(path).table("detections")`` and ``.sql("select ...")``.

SQL runs in the sandbox of :mod:`loopgap.store.sandbox` (docs/security.md): one read-only statement over the
store's tables, with a timeout and a memory cap, and nothing written anywhere. A :class:`Store` keeps one
sandboxed connection for its :meth:`~Store.sql` calls (opening one costs more than most queries), and opens a
new one when parts were added or removed since (a directory listing's modification times say so).

::

    with loopgap.open_store("loopgap-store") as store:
        store.sql("select model, driving_score from outcome where route_id = $r", {"r": "RouteScenario_3"})
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from types import TracebackType

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from loopgap.config import QueryConfig
from loopgap.errors import StoreError
from loopgap.store.layout import CATALOG_FILE, PACK_INDEX_DIR, manifest_dir, table_dir
from loopgap.store.manifest import Manifest
from loopgap.store.packs import live_files
from loopgap.store.sandbox import SandboxedConnection
from loopgap.store.schemas import SCHEMA_VERSION, TABLES, polars_schema, spec


class Store:
    """A store root opened for reading.

    Args:
        root: The store root (must exist).
        query: Limits of :meth:`sql` and :meth:`connect` (the ``[query]`` section; default its defaults).
    """

    def __init__(self, root: str | Path, query: QueryConfig | None = None) -> None:
        self.root = Path(root)
        self.query = query or QueryConfig()
        self._con: SandboxedConnection | None = None
        self._con_state: tuple[tuple[str, int], ...] = ()
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    def __enter__(self) -> Store:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection :meth:`sql` keeps (the next call opens a new one)."""
        with self._lock:
            if self._con is not None:
                self._con.close()
                self._con = None

    def table(self, name: str) -> pl.LazyFrame:
        """A table as a polars LazyFrame with the schema's dtypes (empty if nothing was written yet).

        Raises:
            UnknownTableError: No such table (a ``KeyError``; the message lists the known ones).
            StoreError: The table's files are of store schema 2 or older (integer route ids), which this schema
                does not read; the next ingest or recompute upgrades them.
        """
        s = spec(name)
        schema = polars_schema(name)
        files = live_files(self.root, name)
        if not files:
            return pl.LazyFrame(schema=schema)
        # One footer: polars would otherwise fail on collect, with a traceback, on the first integer route id.
        first = pq.read_schema(files[0])
        if "route_id" in first.names and pa.types.is_integer(first.field("route_id").type):
            raise StoreError(self.root, f"{name}: integer route ids of store schema 2 or older (this loopgap "
                             f"reads schema {SCHEMA_VERSION}: string route ids); run `loopgap recompute` or "
                             "`loopgap ingest` to upgrade the store in place")
        # The files themselves, not a glob: a root such as ``st[ab]`` would glob another store's parts.
        # Partition columns come from the directory names; a part of an older store that also holds them
        # in the file reads the same (the file's copy is ignored).
        hive = {k: schema[k] for k in s.partition_by}
        stored = {k: v for k, v in schema.items() if k not in hive}
        return pl.scan_parquet([str(p) for p in files], hive_partitioning=bool(hive), hive_schema=hive or None,
                               schema=stored, glob=False, extra_columns="ignore",
                               missing_columns="insert").select(list(schema))

    def connect(self) -> SandboxedConnection:
        """A new sandboxed DuckDB connection over the tables present now (see :mod:`loopgap.store.sandbox`).

        The caller closes it (it is a context manager); :meth:`sql` keeps its own.

        Raises:
            QueryError: DuckDB cannot open the store's files.
        """
        return SandboxedConnection(self.root, self.query)

    def _layout_state(self) -> tuple[tuple[str, int], ...]:
        """The modification times of every directory that holds parts or manifest entries.

        Adding, replacing (a rename) or removing a part or a pack changes its directory's, and rewriting a
        pack index its folder's, so an unchanged state means the connection's file lists still hold.
        """
        dirs = [manifest_dir(self.root), manifest_dir(self.root) / PACK_INDEX_DIR]
        for name in TABLES:
            d = table_dir(self.root, name)
            dirs.append(d)
            if spec(name).partition_by and d.is_dir():
                dirs += [e for e in d.iterdir() if e.is_dir()]
        out = []
        for d in dirs:
            try:
                out.append((str(d), d.stat().st_mtime_ns))
            except OSError:
                out.append((str(d), -1))
        return tuple(out)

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
        with self._lock:
            state = self._layout_state()
            if self._con is None or state != self._con_state:
                if self._con is not None:
                    self._con.close()
                    self._con = None
                self._con = SandboxedConnection(self.root, self.query, cache_small=True)
                self._con_state = state
            return self._con.sql(query, params, timeout_s=timeout_s)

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

        return {name: sum(pq.ParquetFile(p).metadata.num_rows for p in live_files(self.root, name))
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
