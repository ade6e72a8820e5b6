"""Packs: the parts of one partition merged into one file, so that a query opens tens of files, not thousands.

Ingest writes one part per input file and recompute one per episode (``<id>.parquet``, a *loose* part). A
Longest6-scale store (576 episodes) then has 576 files per table, and opening them dominated the named
queries: ``collision_actor_detections`` took 1.21 s over loose parts and 0.59 s over one file per model
(``benchmarks/bench_named_queries.py``). :func:`compact`, run at the end of every recompute (for base and
derived tables alike), merges a partition's loose parts and its pack into one new pack,
``pack-<digest>.parquet``:

* each member's rows in one contiguous range, members in id order, so one member is read back by decoding
  only the row groups that hold its range (:func:`read`);
* row groups of about :data:`TARGET_GROUP_ROWS` rows, cut only between members (a member larger than the
  store's row group size is split as any part is). Smaller groups cost the queries: one group per member
  took 0.76 s for the query above.

A table with ``cluster_by`` columns (``matches``: protocol and distance bin) is packed *clustered*: the pack
holds one segment per value of those columns, each segment the members' rows of that value in id order, and
no row group spans two segments, so DuckDB skips the row groups of every value a query does not ask for
(every query of ``matches`` names one protocol and one bin, a twelfth of the rows). A member is then one
range per run of equal values in its part, and reads back as its part was, runs in their order. Its groups
are smaller (:data:`TARGET_GROUP_ROWS` over the segments, at least :data:`MIN_CLUSTERED_GROUP_ROWS`), so
that reading the members in order, which keeps one decoded group per segment, holds about as many rows as
an unclustered pack's reader. On the Longest6-scale store the three queries over ``matches`` took 0.34-0.45
s clustered, 0.57-0.71 s not.

A partition is packed again once its loose parts number :data:`MIN_LOOSE`, or an eighth of its pack's
members if that is more, so that a store growing one episode at a time rewrites each pack about every
eighth of its size, not on every ingest. A pack of another layout than its table's is packed again at once:
a store packed before ``matches`` was clustered is clustered by its next recompute.

The pack index, ``manifest/packs/<table>.json`` (``{partition: {"file": name, "cluster_by": [column, ...],
"members": {id: [[start, stop], ...]}}}``, ``cluster_by`` only where the pack is clustered; an index of one
``[start, stop]`` per member, as older stores hold, reads the same), is the commit record. It is written
after the new pack is in place and before the files the pack supersedes are removed, so at any moment, a
killed run included:

* a pack the index does not name is what a killed compaction left, and is not read;
* a loose part whose id is a member of its partition's pack is superseded, and is not read.

:func:`live_files` is the table minus those; every reader in loopgap goes through it, so none sees a row
twice. The catalog's views (for other DuckDB clients) glob the folders, so for the few milliseconds between
the index write and the removals, or after a ``kill -9`` there until the next ingest or recompute heals the
store (:func:`heal`), they can see a member twice. A damaged or missing index with packs present is refused,
never read as "no packs": that would make every packed row look like an orphan.

Writes happen with the store's lock held (ingest, recompute), like every other write.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict, deque
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.ipc
import pyarrow.parquet as pq

from loopgap.errors import StoreError
from loopgap.store.io import (
    ROW_GROUP_SIZE,
    atomic_write_bytes,
    group_starts,
    key_runs,
    open_writer,
    read_part,
    row_groups_of,
    with_partition_columns,
)
from loopgap.store.layout import PACK_PREFIX, is_pack, pack_index_path, table_dir, table_files, temp_path
from loopgap.store.schemas import TABLES, spec

#: Rows a pack's row group holds at least (but the last), cut between members: measured on a Longest6-scale
#: store, 2**18 kept the named queries at 0.49-0.60 s where one group per member took 0.72-0.76 s.
TARGET_GROUP_ROWS = 1 << 18
#: The least rows of a clustered pack's row group (but a segment's last): its target is TARGET_GROUP_ROWS over
#: the segments (``matches``: 12), which for a Longest6 store would be about one member's run per group.
#: Measured there: groups of 2**15 rows took 0.41-0.45 s for the matches queries, of 2**18 0.33-0.40 s.
MIN_CLUSTERED_GROUP_ROWS = 1 << 16
#: A partition is packed once it holds this many loose parts ...
MIN_LOOSE = 4
#: ... or once its loose parts number its pack's members divided by this, whichever is more.
GROWTH_DIVISOR = 8
#: Tables that can be packed: the partitioned ones (the others are one file each).
PACKED_TABLES = tuple(name for name in TABLES if spec(name).partition_by)
#: Key of a pack's members in its Parquet footer, so that a pack describes itself without the index.
FOOTER_KEY = b"loopgap.pack.members"


#: A member's rows in its pack: ranges ``(start, stop)`` of the file's rows, in the member's own row order.
Ranges = tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Pack:
    """One partition's pack.

    Attributes:
        file: Its file name in the partition's directory.
        members: Per member id, its rows in the file (one range, or one per run of a clustered pack).
        cluster_by: The columns it is clustered by (empty: not clustered).
    """

    file: str
    members: Mapping[str, Ranges]
    cluster_by: tuple[str, ...] = ()


@dataclass(frozen=True)
class Location:
    """Where one member's rows are: a loose part (``rows`` None) or ranges of a pack."""

    path: Path
    rows: Ranges | None = None


def _ranges(value: object) -> Ranges:
    """A member's ranges as the index or a footer holds them: ``[[a, b], ...]``, or an older ``[a, b]``."""
    items = list(value)  # type: ignore[call-overload]
    if len(items) == 2 and all(isinstance(v, int) for v in items):
        return ((int(items[0]), int(items[1])),)
    return tuple((int(a), int(b)) for a, b in items)


# --- the index --------------------------------------------------------------------------------------------


def read_index(root: str | Path, table: str) -> dict[str, Pack]:
    """A table's pack index, by partition directory name (``model=<m>``, as on disk).

    Raises:
        StoreError: The index is damaged, or missing while the table holds packs.
    """
    path = pack_index_path(root, table)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        packs = _pack_files(root, table)
        if packs:
            raise StoreError(root, f"{path} is missing but {len(packs)} pack(s) of {table} are present (e.g. "
                             f"{packs[0]}); nothing was read or changed: restore the index") from None
        return {}
    except OSError as exc:
        raise StoreError(root, f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = orjson.loads(raw)
        return {str(part): Pack(str(p["file"]), {str(k): _ranges(v) for k, v in p["members"].items()},
                                tuple(str(c) for c in p.get("cluster_by", ())))
                for part, p in data.items()}
    except (orjson.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError, IndexError):
        raise StoreError(root, f"{path} is damaged (not a pack index); nothing was read or changed: restore "
                         "it") from None


def _write_index(root: str | Path, table: str, index: Mapping[str, Pack]) -> None:
    data = {part: {"file": p.file, **({"cluster_by": list(p.cluster_by)} if p.cluster_by else {}),
                   "members": {k: [list(r) for r in v] for k, v in sorted(p.members.items())}}
            for part, p in sorted(index.items())}
    atomic_write_bytes(pack_index_path(root, table), orjson.dumps(data, option=orjson.OPT_INDENT_2))


def _pack_files(root: str | Path, table: str) -> list[Path]:
    return [f for f in table_files(root, table) if is_pack(f)]


# --- reading ----------------------------------------------------------------------------------------------


def _split(root: str | Path, table: str, files: list[Path] | None = None
           ) -> tuple[dict[str, Pack], list[Path], list[Path]]:
    """The index, the live files and the superseded ones (packs the index does not name, loose members)."""
    files = table_files(root, table) if files is None else files
    if not any(is_pack(f) for f in files) and not pack_index_path(root, table).exists():
        return {}, files, []
    index = read_index(root, table)
    live: list[Path] = []
    stale: list[Path] = []
    for f in files:
        pack = index.get(f.parent.name)
        if is_pack(f):
            (live if pack is not None and pack.file == f.name else stale).append(f)
        else:
            (stale if pack is not None and f.stem in pack.members else live).append(f)
    return index, live, stale


def live_files(root: str | Path, table: str) -> list[Path]:
    """Every file of a table that holds current rows: the table's files but those a pack supersedes.

    Raises:
        StoreError: The table's pack index is damaged, or missing while it holds packs.
    """
    return _split(root, table)[1]


def locations(root: str | Path, table: str) -> dict[str, Location]:
    """Where each member of a table is, by id (an episode id, or the source id a part is named by)."""
    index, live, _ = _split(root, table)
    out: dict[str, Location] = {}
    for f in live:
        if is_pack(f):
            out.update({m: Location(f, rows) for m, rows in index[f.parent.name].members.items()})
        else:
            out[f.stem] = Location(f)
    return out


class Reader:
    """Reads members one after another, keeping each pack's footer open and its last decoded row groups, so
    that reading a pack's members in id order decodes each row group once (a clustered pack's members in
    order walk all its segments at once: the reader keeps a group per segment).

    Args:
        table: Table name.
        columns: Columns to read (default: the schema's), partition columns included.
    """

    def __init__(self, table: str, columns: Iterable[str] | None = None) -> None:
        self.table = table
        self.columns = list(columns) if columns is not None else spec(table).schema.names
        self._files: dict[Path, tuple[pq.ParquetFile, list[int]]] = {}
        self._groups: OrderedDict[tuple[Path, int], pa.Table] = OrderedDict()
        self._keep = 3

    def read(self, loc: Location) -> pa.Table:
        """One member's rows."""
        if loc.rows is None:
            return read_part(loc.path, self.table, self.columns)
        opened = self._files.get(loc.path)
        if opened is None:
            part = pq.ParquetFile(loc.path)
            opened = self._files[loc.path] = (part, group_starts(part.metadata))
        part, starts = opened
        stored = [c for c in self.columns if c in part.schema_arrow.names]
        pieces = []
        behind: list[tuple[Path, int]] = []
        for a, b in loc.rows:
            groups = row_groups_of(starts, a, b)
            for g in groups:
                data = self._group(loc.path, part, g, stored)
                lo, hi = max(a, starts[g]), min(b, starts[g + 1])
                pieces.append(data.slice(lo - starts[g], hi - lo))
            # A range's groups before its last hold no later member's rows (members lie in id order).
            behind += [(loc.path, g) for g in groups[:-1]]
        for key in behind:
            self._groups.pop(key, None)
        # What is left: the last group of each range, where the next member's rows begin; and a bound.
        self._keep = max(self._keep, len(loc.rows) + 1)
        while len(self._groups) > self._keep:
            self._groups.popitem(last=False)
        data = pa.concat_tables(pieces) if pieces else part.schema_arrow.empty_table().select(stored)
        return with_partition_columns(data, loc.path, self.table, self.columns)

    def _group(self, path: Path, part: pq.ParquetFile, g: int, columns: list[str]) -> pa.Table:
        key = (path, g)
        data = self._groups.get(key)
        if data is None:
            data = self._groups[key] = part.read_row_group(g, columns=columns, use_threads=True)
        self._groups.move_to_end(key)
        return data


def storage_order(member: str, loc: Location | None) -> tuple[str, str]:
    """A sort key that lists members file by file, a pack's in the order they lie in it (id order): read in
    that order through one :class:`Reader`, every row group is decoded once."""
    return ("" if loc is None else str(loc.path), member)


def read(loc: Location, table: str, columns: Iterable[str] | None = None) -> pa.Table:
    """One member's rows, with the partition columns (see :class:`Reader` to read many)."""
    return read_part(loc.path, table, list(columns) if columns is not None else None, loc.rows)


# --- writing ----------------------------------------------------------------------------------------------


def _stored_schema(table: str) -> pa.Schema:
    s = spec(table)
    return pa.schema([f for f in s.schema if f.name not in s.partition_by])


def _pack_name(members: Mapping[str, int], cluster_by: Sequence[str] = ()) -> str:
    # The layout is part of the name: a pack written again clustered must not take its old name, which the
    # index still describes with the old ranges until it is written.
    h = hashlib.sha256(f"cluster_by:{','.join(cluster_by)}\n".encode() if cluster_by else b"")
    for m, n in sorted(members.items()):
        h.update(f"{m}:{n}\n".encode())
    return f"{PACK_PREFIX}{h.hexdigest()[:16]}.parquet"


def _write_pack(root: str | Path, directory: Path, table: str, sources: Mapping[str, Location], reader: Reader) -> Pack:
    """Write one pack of ``sources`` (by member id) into ``directory``, atomically; returns it.

    Loose parts are decoded in a small thread pool, a few ahead of the writer (pyarrow decodes without the
    GIL); a pack's members are read in the calling thread, through ``reader``'s row-group cache.
    """
    schema = _stored_schema(table)
    keys = spec(table).cluster_by
    order = sorted(sources)
    tmp = temp_path(directory / f"{PACK_PREFIX}new.parquet")
    try:
        writer = open_writer(tmp, table, schema)
        try:
            rows = _read_ahead(order, sources, reader, schema.names)
            members = (_write_clustered(writer, rows, schema, keys, directory) if keys
                       else _write_plain(writer, rows, schema))
            writer.add_key_value_metadata({FOOTER_KEY: orjson.dumps({k: [list(r) for r in v]
                                                                     for k, v in members.items()})})
        finally:
            writer.close()
        name = _pack_name({m: sum(b - a for a, b in v) for m, v in members.items()}, keys)
        tmp.replace(directory / name)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return Pack(name, members, keys)


def _write_plain(writer: pq.ParquetWriter, rows: Iterator[tuple[str, pa.Table]], schema: pa.Schema
                 ) -> dict[str, Ranges]:
    """Each member's rows in one range, in ``rows``' order, row groups cut between members."""
    members: dict[str, Ranges] = {}
    buffered: list[pa.Table] = []
    n = offset = 0
    for m, data in rows:
        members[m] = ((offset, offset + data.num_rows),)
        offset += data.num_rows
        buffered.append(data if data.schema.equals(schema) else data.cast(schema))
        n += data.num_rows
        if n >= TARGET_GROUP_ROWS:
            writer.write_table(pa.concat_tables(buffered), row_group_size=ROW_GROUP_SIZE)
            buffered, n = [], 0
    if buffered:
        writer.write_table(pa.concat_tables(buffered), row_group_size=ROW_GROUP_SIZE)
    return members


def _segment_order(value: tuple[object, ...]) -> tuple[tuple[bool, str], ...]:
    return tuple((v is None, "" if v is None else str(v)) for v in value)


def _write_clustered(writer: pq.ParquetWriter, rows: Iterator[tuple[str, pa.Table]], schema: pa.Schema,
                     keys: Sequence[str], directory: Path) -> dict[str, Ranges]:
    """One segment per value of ``keys``, each the members' runs of that value in ``rows``' order.

    The runs are spilled to one Arrow IPC file per value (hidden temporaries beside the pack), so that a
    pack is written in one pass over its members without holding them in memory.
    """
    spills: dict[tuple[object, ...], tuple[Path, pa.ipc.RecordBatchFileWriter]] = {}
    layout: dict[tuple[object, ...], list[tuple[str, int, int]]] = {}  # value -> (member, run, rows)
    runs_of: dict[str, int] = {}
    options = pa.ipc.IpcWriteOptions(compression=_SPILL_COMPRESSION)
    try:
        for m, data in rows:
            data = data if data.schema.equals(schema) else data.cast(schema)
            found = key_runs(data, keys)
            runs_of[m] = len(found)
            for i, (value, a, b) in enumerate(found):
                if value not in spills:
                    path = temp_path(directory / f"{PACK_PREFIX}segment-{len(spills)}.arrow")
                    spills[value] = (path, pa.ipc.new_file(path, schema, options=options))
                spills[value][1].write_table(data.slice(a, b - a))
                layout.setdefault(value, []).append((m, i, b - a))
        for _, w in spills.values():
            w.close()
        ranges: dict[str, list[tuple[int, int]]] = {m: [(0, 0)] * n for m, n in runs_of.items()}
        target = max(TARGET_GROUP_ROWS // max(len(spills), 1), MIN_CLUSTERED_GROUP_ROWS)
        offset = 0
        for value in sorted(spills, key=_segment_order):
            with pa.memory_map(str(spills[value][0])) as source:
                segment = pa.ipc.open_file(source).read_all()
            at = n = 0
            for m, i, k in layout[value]:
                ranges[m][i] = (offset, offset + k)
                offset += k
                n += k
                if n >= target:
                    writer.write_table(segment.slice(at, n), row_group_size=ROW_GROUP_SIZE)
                    at, n = at + n, 0
            if n:
                writer.write_table(segment.slice(at, n), row_group_size=ROW_GROUP_SIZE)
            del segment
    finally:
        for path, w in spills.values():
            with contextlib.suppress(OSError, pa.ArrowInvalid):  # closed already, or its disk failed
                w.close()
            path.unlink(missing_ok=True)
    # A member with no rows has no runs: an empty range keeps it a member.
    return {m: tuple(r) if r else ((offset, offset),) for m, r in sorted(ranges.items())}


#: Compression of the segments a clustered pack spills while it is written: none, since they are read back at
#: once, memory-mapped. One Longest6 model's matches (36 episodes, 5 M rows) packed in 3.9-4.2 s so, 4.7-5.4 s
#: with lz4 (plain, unclustered: 2.3-2.9 s); the price is their uncompressed size on disk while it runs.
_SPILL_COMPRESSION: str | None = None

#: Loose parts decoded ahead of the pack writer (bounds the memory a compaction holds).
_READ_AHEAD = 4


def _read_ahead(order: list[str], sources: Mapping[str, Location], reader: Reader,
                columns: list[str]) -> Iterator[tuple[str, pa.Table]]:
    """Each member's rows (without partition columns), in ``order``."""
    def loose(path: Path) -> pa.Table:
        return pq.ParquetFile(path).read(columns=columns, use_threads=False)

    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: deque[tuple[str, Future[pa.Table] | None]] = deque()
        it = iter(order)
        for m in it:
            pending.append((m, pool.submit(loose, sources[m].path) if sources[m].rows is None else None))
            if len(pending) >= _READ_AHEAD:
                break
        while pending:
            m, fut = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(loose, sources[nxt].path) if sources[nxt].rows is None else None))
            yield m, fut.result() if fut is not None else reader.read(sources[m])


def _threshold(pack: Pack | None) -> int:
    return max(MIN_LOOSE, len(pack.members) // GROWTH_DIVISOR if pack is not None else 0)


def compact(root: str | Path, tables: Iterable[str] = PACKED_TABLES, *, min_loose: int | None = None) -> int:
    """Pack every partition with enough loose parts (see the module's docstring); returns the packs written.

    Args:
        root: Store root (its lock held).
        tables: Tables to consider (default: every partitioned table).
        min_loose: Pack a partition holding at least this many loose parts (default: the growth rule;
            1 packs every loose part).

    Raises:
        StoreError: A pack index is damaged, or a part reads back with another row count than its footer's.
    """
    written = 0
    for table in tables:
        index, live, stale = _split(root, table)
        loose: dict[str, list[Path]] = {}
        for f in live:
            if not is_pack(f):
                loose.setdefault(f.parent.name, []).append(f)
        # A pack of another layout than its table's (written before the table was clustered) is packed again.
        relayout = {part for part, pack in index.items() if pack.cluster_by != spec(table).cluster_by}
        for part in relayout:
            loose.setdefault(part, [])
        new_index = dict(index)
        superseded = list(stale)
        reader = Reader(table, _stored_schema(table).names)
        for part, files in sorted(loose.items()):
            old = index.get(part)
            if len(files) < (min_loose if min_loose is not None else _threshold(old)) and part not in relayout:
                continue
            if not pack_index_path(root, table).exists():
                # An index first, even empty: a pack written before its table had one would otherwise be
                # found, after a kill, with no index at all, which is refused rather than read as "no packs".
                _write_index(root, table, {})
            directory = files[0].parent if files else table_dir(root, table) / part
            sources = {m: Location(directory / old.file, rows) for m, rows in old.members.items()} if old else {}
            sources.update({f.stem: Location(f) for f in files})
            pack = _write_pack(root, directory, table, sources, reader)
            new_index[part] = pack
            superseded += files
            if old is not None and old.file != pack.file:
                superseded.append(directory / old.file)
            written += 1
        if new_index != index:
            _write_index(root, table, new_index)
        for f in superseded:
            f.unlink(missing_ok=True)
    return written


def drop(root: str | Path, table: str, ids: Collection[str]) -> int:
    """Remove the rows of these members (loose parts or pack members); returns the files removed or rewritten.

    A pack holding any of them is written again without them (or removed, if nothing else is left in it).
    """
    wanted = set(ids)
    if not wanted:
        return 0
    index, live, stale = _split(root, table)
    changed = 0
    new_index = dict(index)
    superseded: list[Path] = []
    reader = Reader(table, _stored_schema(table).names)
    for f in live:
        if not is_pack(f):
            if f.stem in wanted:
                superseded.append(f)
            continue
        old = index[f.parent.name]
        gone = wanted & old.members.keys()
        if not gone:
            continue
        keep = {m: Location(f, rows) for m, rows in old.members.items() if m not in gone}
        if keep:
            new_index[f.parent.name] = _write_pack(root, f.parent, table, keep, reader)
        else:
            del new_index[f.parent.name]
        superseded.append(f)
    if new_index != index:
        _write_index(root, table, new_index)
    for f in superseded:
        f.unlink(missing_ok=True)
        changed += 1
    return changed


def heal(root: str | Path, table: str, owned: Collection[str] | None = None) -> int:
    """Remove what a killed compaction or drop left, and, with ``owned``, every member not in it; returns
    how many files were removed or rewritten. Call it with the store's lock held.

    Raises:
        StoreError: The table's pack index is damaged, or missing while it holds packs.
    """
    index, live, stale = _split(root, table)
    for f in stale:
        f.unlink(missing_ok=True)
    n = len(stale)
    if owned is not None:
        keep = set(owned)
        orphans = {m for f in live for m in (index[f.parent.name].members if is_pack(f) else (f.stem,))} - keep
        n += drop(root, table, orphans)
    return n


def file_counts(root: str | Path) -> dict[str, tuple[int, int]]:
    """Per table, (packs, loose parts) among the files its readers open (``loopgap status``)."""
    out = {}
    for table in TABLES:
        live = live_files(root, table)
        packs = sum(1 for f in live if is_pack(f))
        out[table] = (packs, len(live) - packs)
    return out
