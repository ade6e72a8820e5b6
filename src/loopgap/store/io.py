"""Atomic Parquet writes with the store's writer settings.

A part is written to a hidden temporary name in its final directory and renamed into place (``os.replace``
is atomic on POSIX), so a reader sees either nothing or the whole file, and a process killed mid-write leaves
only a ``.tmp`` file that :func:`sweep_temporaries` removes. Writer settings (measured best for these tables):
zstd, byte-stream-split for floats, delta encoding for integers, dictionaries only on categorical columns,
large row groups. Pyarrow sets up a fresh zstd context for every column chunk, so compression is kept where
it pays (the timings are in docs/ingest.md, Performance):

* a part of at most one row (an episode's ``episodes`` and ``outcomes`` rows, an empty ``events``) is not
  compressed: zstd cannot shrink one value per column (the files even come out a few bytes smaller);
* in a base table's part (one episode), ``episode_id``, ``model`` and ``route_id`` hold one value, which the
  dictionary or delta encoding already stores in a few bytes, so they are not compressed either;
* zstd runs at level -1 (its fastest standard mode): faster to encode than level 1, for files of about the
  same size.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from loopgap import routes
from loopgap.store.layout import TMP_SUFFIX, part_path, partition_values, table_dir, temp_path
from loopgap.store.schemas import TABLES, conform, spec

#: Rows per Parquet row group: one group per episode file in practice.
ROW_GROUP_SIZE = 1 << 20
COMPRESSION_LEVEL = -1
#: Parts with at most this many rows are written uncompressed.
UNCOMPRESSED_MAX_ROWS = 1
#: Columns holding one value in every part of a base table (one part per episode).
PER_EPISODE_CONSTANT = ("episode_id", "model", "route_id")


def _encodings(table: str) -> tuple[list[str], dict[str, str], dict[str, str], dict[str, int]]:
    s = spec(table)
    categorical = set(s.categorical)
    encodings: dict[str, str] = {}
    for f in s.schema:
        if f.name in categorical:
            continue
        if pa.types.is_floating(f.type):
            encodings[f.name] = "BYTE_STREAM_SPLIT"
        elif pa.types.is_integer(f.type) or pa.types.is_timestamp(f.type):
            encodings[f.name] = "DELTA_BINARY_PACKED"
    constant = set(PER_EPISODE_CONSTANT) if s.kind == "base" else set()
    compression = {n: "none" if n in constant else "zstd" for n in s.schema.names}
    levels = {n: COMPRESSION_LEVEL for n, c in compression.items() if c == "zstd"}
    return sorted(categorical), encodings, compression, levels


_SETTINGS = {name: _encodings(name) for name in TABLES}


def _write(data: pa.Table, sink: Path | pa.NativeFile, table: str) -> None:
    dictionary, encodings, compression, levels = _SETTINGS[table]
    small = data.num_rows <= UNCOMPRESSED_MAX_ROWS
    pq.write_table(data, sink, compression="none" if small else compression,
                   compression_level=None if small else levels,
                   use_dictionary=dictionary, column_encoding=encodings, row_group_size=ROW_GROUP_SIZE,
                   write_statistics=True)


def open_writer(path: Path, table: str, schema: pa.Schema) -> pq.ParquetWriter:
    """A Parquet writer with the store's settings, for a file written in pieces (a pack's row groups)."""
    dictionary, encodings, compression, levels = _SETTINGS[table]
    names = set(schema.names)
    return pq.ParquetWriter(path, schema, compression={k: v for k, v in compression.items() if k in names},
                            compression_level={k: v for k, v in levels.items() if k in names},
                            use_dictionary=[c for c in dictionary if c in names],
                            column_encoding={k: v for k, v in encodings.items() if k in names},
                            write_statistics=True)


def write_parquet(data: pa.Table, path: Path, table: str) -> None:
    """Write a conformed table to ``path`` with the store's settings (not atomic; see :func:`write_table`)."""
    _write(data, path, table)


def encode_parquet(data: pa.Table, table: str) -> pa.Buffer:
    """The bytes :func:`write_parquet` would write, in memory (for other sinks, and to time the encoder)."""
    sink = pa.BufferOutputStream()
    _write(data, sink, table)
    return sink.getvalue()


def _without_partition(data: pa.Table, table: str, partition: Mapping[str, str] | None) -> pa.Table:
    """The rows without the table's partition columns, which the directory name holds (Hive's layout).

    A column that is both in the file and in the path makes pandas and ``pyarrow.parquet`` refuse the table
    folder ("Unable to merge: Field model has incompatible types"), so it is stored once, in the path. The
    rows must agree with the path's value; a part that did not would read back with another value.

    Raises:
        ValueError: A row's partition value differs from ``partition``'s.
    """
    keys = spec(table).partition_by
    if not keys:
        return data
    values = dict(partition or {})
    for key in keys:
        col = data.column(key)
        if data.num_rows and (col.null_count or pc.any(pc.not_equal(col, pa.scalar(values[key]))).as_py()):
            raise ValueError(f"table {table}: rows of {key} other than the partition's {values[key]!r}")
    return data.drop_columns(list(keys))


def read_part(path: str | Path, table: str, columns: Sequence[str] | None = None,
              rows: Sequence[tuple[int, int]] | None = None) -> pa.Table:
    """Read one part with its partition columns put back from the path (``model=<m>`` directories).

    A part written before the partition columns moved out of the files still holds them; it reads the same.

    Args:
        path: The part's file (or pack), under its table's directory.
        table: Table name.
        columns: Read only these (default: every column of the table's schema, in its order).
        rows: Only these row ranges ``[start, stop)`` of the file, concatenated in this order (a member of a
            pack), reading only the row groups that hold them.

    Returns:
        The rows, with the schema's types.
    """
    s = spec(table)
    wanted = list(columns) if columns is not None else s.schema.names
    part = pq.ParquetFile(path)
    stored = part.schema_arrow.names
    read = [c for c in wanted if c in stored]
    if rows is None:
        data = part.read(columns=read, use_threads=False)
    else:
        data = read_rows(part, rows, read)
    return with_partition_columns(data, path, table, wanted)


def read_rows(part: pq.ParquetFile, rows: Sequence[tuple[int, int]], columns: Sequence[str]) -> pa.Table:
    """Row ranges ``[start, stop)`` of an open Parquet file, in the given order, decoding only the row groups
    that hold them (each once)."""
    starts = group_starts(part.metadata)
    groups = sorted({g for a, b in rows for g in row_groups_of(starts, a, b)})
    if not groups:
        return part.schema_arrow.empty_table().select(list(columns))
    data = part.read_row_groups(groups, columns=list(columns), use_threads=False)
    # Row r of the file is row at[r's group] + r - starts[r's group] of ``data``.
    at = dict(zip(groups, np.cumsum([0] + [starts[g + 1] - starts[g] for g in groups[:-1]]).tolist(), strict=True))
    pieces = [data.slice(at[gs[0]] + a - starts[gs[0]], b - a)
              for a, b in rows if (gs := row_groups_of(starts, a, b))]
    return pa.concat_tables(pieces) if pieces else data.slice(0, 0)


def group_starts(meta: pq.FileMetaData) -> list[int]:
    """The file row each row group starts at, and the file's row count last (``num_row_groups + 1`` values)."""
    return np.cumsum([0] + [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]).tolist()


def row_groups_of(starts: Sequence[int], start: int, stop: int) -> range:
    """The row groups holding rows ``[start, stop)``, given :func:`group_starts`; empty for an empty range."""
    if stop <= start:
        return range(0)
    first = bisect.bisect_right(starts, start) - 1
    last = bisect.bisect_left(starts, stop) - 1
    return range(first, last + 1)


def key_runs(data: pa.Table, keys: Sequence[str]) -> list[tuple[tuple[object, ...], int, int]]:
    """The maximal runs of rows with equal ``keys`` values: ``(values, start, stop)`` in row order."""
    n = data.num_rows
    if n == 0:
        return []
    change = np.zeros(n, dtype=bool)
    change[0] = True
    for k in keys:
        col = data.column(k)
        # A null beside anything counts as a change: runs of nulls are then one row each, and still exact.
        differs = pc.fill_null(pc.not_equal(col.slice(1), col.slice(0, n - 1)), True)
        change[1:] |= differs.to_numpy(zero_copy_only=False).astype(bool)
    starts = np.flatnonzero(change).tolist()
    cols = [data.column(k) for k in keys]
    return [(tuple(c[a].as_py() for c in cols), a, b) for a, b in zip(starts, [*starts[1:], n], strict=True)]


def with_partition_columns(data: pa.Table, path: str | Path, table: str, wanted: Sequence[str]) -> pa.Table:
    """``data`` (read from ``path``) with the partition columns taken from the path, in ``wanted``'s order."""
    s = spec(table)
    values = partition_values(path, table)
    for key in s.partition_by:
        if key in wanted and key not in data.column_names:
            data = data.append_column(s.schema.field(key),
                                      pa.array([values[key]] * data.num_rows, s.schema.field(key).type))
    return data.select(list(wanted))


def stored_partition_columns(path: str | Path, table: str) -> list[str]:
    """The partition columns a part holds in the file itself (written before they moved to the path)."""
    stored = set(pq.ParquetFile(path).schema_arrow.names)
    return [k for k in spec(table).partition_by if k in stored]


def rewrite_without_partitions(path: str | Path, table: str) -> bool:
    """Rewrite one part of an older layout atomically without the partition columns in the file.

    Its rows are unchanged (read back by :func:`read_part`, they are the same). Call it with the lock of
    whoever writes the table held.

    Returns:
        Whether the part had to be rewritten.
    """
    path = Path(path)
    if not stored_partition_columns(path, table):
        return False
    data = conform(pq.read_table(path, use_threads=False), table)
    values = {k: data.column(k)[0].as_py() if data.num_rows else partition_values(path, table)[k]
              for k in spec(table).partition_by}
    tmp = temp_path(path)
    try:
        write_parquet(_without_partition(data, table, values), tmp, table)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return True


def rewrite_route_ids(path: str | Path, table: str) -> bool:
    """Rewrite one file of store schema 2 or older, whose ``route_id`` is an integer index, atomically with the
    string id it reads as (:func:`loopgap.routes.route_id`: N is ``RouteScenario_N``).

    Only that column changes: every other column (an older layout's too), the row groups (a clustered pack's
    segments) and the footer's key-value metadata (a pack's members) are kept. Call it with the lock of
    whoever writes the table held.

    Returns:
        Whether the file had to be rewritten.
    """
    path = Path(path)
    part = pq.ParquetFile(path)
    schema = part.schema_arrow
    i = schema.get_field_index("route_id")
    if i < 0 or not pa.types.is_integer(schema.field(i).type):
        return False
    field = schema.field(i).with_type(pa.string())
    new_schema = schema.set(i, field)
    extra = {k: v for k, v in (part.metadata.metadata or {}).items() if k != b"ARROW:schema"}
    tmp = temp_path(path)
    try:
        writer = open_writer(tmp, table, new_schema)
        try:
            for g in range(part.metadata.num_row_groups):
                data = part.read_row_group(g, use_threads=False)
                # Each distinct index through the one rule (loopgap.routes), then a take: a group holds a few.
                index = data.column(i)
                distinct = pc.unique(index)
                names = pa.array([routes.route_id(v) for v in distinct.to_pylist()], pa.string())
                ids = names.take(pc.index_in(index, value_set=distinct))
                writer.write_table(data.set_column(i, field, ids), row_group_size=max(data.num_rows, 1))
            if extra:
                writer.add_key_value_metadata(extra)
        finally:
            writer.close()
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return True


@dataclass(frozen=True)
class StagedPart:
    """A part written under a temporary name, waiting for :func:`commit`."""

    table: str
    tmp: Path
    final: Path
    rows: int


def stage(root: str | Path, table: str, data: pa.Table, *, name: str,
          partition: Mapping[str, str] | None = None) -> StagedPart:
    """Conform and write a part under a temporary name next to its final place.

    Args:
        root: Store root.
        table: Table name.
        data: The rows.
        name: Part name (file stem), e.g. the episode id.
        partition: Partition values, e.g. ``{"model": "pointpillars@80h"}``.

    Returns:
        The staged part; nothing is visible until :func:`commit`.

    Raises:
        SchemaMismatchError: The rows do not match the table's schema.
    """
    conformed = _without_partition(conform(data, table), table, partition)
    final = part_path(root, table, name, partition)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(final)
    try:
        write_parquet(conformed, tmp, table)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return StagedPart(table, tmp, final, conformed.num_rows)


def commit(parts: Iterable[StagedPart]) -> list[Path]:
    """Rename staged parts into place, in the given order."""
    out = []
    for p in parts:
        p.tmp.replace(p.final)
        out.append(p.final)
    return out


def discard(parts: Iterable[StagedPart]) -> None:
    """Remove staged parts that will not be committed."""
    for p in parts:
        p.tmp.unlink(missing_ok=True)


def write_table(root: str | Path, table: str, data: pa.Table, *, name: str,
                partition: Mapping[str, str] | None = None) -> Path:
    """Atomically write one part of a table (used by ingest and by every later stage).

    Args:
        root: Store root.
        table: Table name from :data:`~loopgap.store.schemas.TABLES`.
        data: The rows; checked by :func:`~loopgap.store.schemas.conform`.
        name: Part name (file stem): an episode id for per-episode parts, any stable key otherwise.
        partition: Partition values for the table's ``partition_by`` columns.

    Returns:
        The final path of the part.

    Raises:
        SchemaMismatchError: The rows do not match the schema.
    """
    return commit([stage(root, table, data, name=name, partition=partition)])[0]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write a small file atomically: a temporary name in the same directory, then a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        tmp.write_bytes(data)
        tmp.replace(path)  # fails, e.g., where ``path`` is a directory: the temporary must not stay behind
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def sweep_temporaries(root: str | Path, tables: Iterable[str] = TABLES) -> int:
    """Remove temporary files left by killed writers of ``tables``; returns how many.

    Call it only while holding the lock of whoever writes those tables (ingest holds ``<root>/.lock`` for the
    base tables), or it may remove a part that is being written.
    """
    n = 0
    for name in tables:
        d = table_dir(root, name)
        if not d.is_dir():
            continue
        for tmp in d.rglob(f".*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)
            n += 1
    return n
