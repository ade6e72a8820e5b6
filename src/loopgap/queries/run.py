"""Run one SQL statement over a store's views and render the result.

The connection is DuckDB's read-only mode on ``catalog.duckdb``, so a query cannot create, change or drop
anything in the catalog. Errors come back as one line (DuckDB's first line) in a
:class:`~loopgap.errors.QueryError`.
"""

from __future__ import annotations

import io
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq

from loopgap.errors import QueryError
from loopgap.store import open_store

FORMATS = ("table", "csv", "json", "parquet")


def run_query(root: str | Path | None, sql: str) -> pa.Table:
    """Run ``sql`` over the store at ``root`` (default ``$LOOPGAP_STORE`` or ``./loopgap-store``).

    Raises:
        StoreError: No store there.
        QueryError: The query failed.
    """
    if not sql.strip():
        raise QueryError("empty query")
    return open_store(root).sql(sql)


def render(table: pa.Table, fmt: str) -> bytes:
    """The result as ``csv``, ``json`` (a list of row objects) or ``parquet`` bytes.

    ``table`` format is rendered by the CLI with rich.

    Raises:
        ValueError: Unknown format.
    """
    if fmt == "csv":
        buf = io.BytesIO()
        pcsv.write_csv(table, buf)
        return buf.getvalue()
    if fmt == "json":
        return orjson.dumps(table.to_pylist(), option=orjson.OPT_NAIVE_UTC | orjson.OPT_SERIALIZE_NUMPY,
                            default=str) + b"\n"
    if fmt == "parquet":
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        return sink.getvalue().to_pybytes()
    raise ValueError(f"unknown format {fmt!r} (known: {', '.join(FORMATS)})")
