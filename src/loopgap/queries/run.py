"""Run one SQL statement over a store's views and render the result.

The query runs in the store's sandbox (:mod:`loopgap.store.sandbox`, docs/security.md): one read-only
statement over the store's own tables, with a timeout and a memory cap. Errors and refusals come back as one
line in a :class:`~loopgap.errors.QueryError`.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq

from loopgap.config import QueryConfig
from loopgap.errors import LoopgapError, QueryError
from loopgap.store import open_store
from loopgap.store.io import atomic_write_bytes

FORMATS = ("table", "csv", "json", "parquet")


def run_query(root: str | Path | None, sql: str, cfg: QueryConfig | None = None,
              timeout_s: float | None = None, params: Mapping[str, object] | None = None) -> pa.Table:
    """Run ``sql`` over the store at ``root`` (default ``$LOOPGAP_STORE`` or ``./loopgap-store``).

    Args:
        root: Store root.
        sql: One read-only statement.
        cfg: Limits (the ``[query]`` section).
        timeout_s: Overrides ``cfg.timeout_s``.
        params: DuckDB named parameters (``$name`` in ``sql``).

    Raises:
        StoreError: No store there.
        QueryError: The query was refused or failed.
    """
    if not sql.strip():
        raise QueryError("empty query")
    # One query on its own connection, closed here: a CLI process that exited with its DuckDB connection open
    # aborted now and then, and Store.sql's kept connection copies small tables for the queries after it.
    with open_store(root, cfg).connect() as con:
        return con.sql(sql, dict(params) if params else None, timeout_s=timeout_s)


def write_result(data: bytes, out: str | Path) -> None:
    """Write a rendered result to ``out`` atomically (a hidden temporary name beside it, then a rename).

    Raises:
        LoopgapError: The directory is missing or not writable, or ``out`` is a directory (one line).
    """
    out = Path(out)
    if not out.parent.is_dir():  # checked first: a missing directory is the user's typo, not to be created
        raise LoopgapError(f"{out}: cannot write: directory {out.parent} does not exist")
    try:
        atomic_write_bytes(out, data)
    except OSError as exc:
        raise LoopgapError(f"{out}: cannot write ({exc.strerror or exc})") from None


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
