"""The one MCAP reader of episode logs: ``loopgap validate``, :func:`read_log` and ingest all read through it.

A file is held in memory (memory-mapped by :class:`LogFile`) and its records are walked with ``struct`` on a
memoryview, which costs about a third of what mcap's own readers spend building a record object per message
(``benchmarks/bench_ingest.py``, ``bench_logs.py``). Two ways through a file, chosen from its footer and
summary alone (:func:`_plan`):

* **Through the chunk index**, for a whole file whose summary holds everything (its CRC matches; chunk,
  metadata and message indexes; every channel and schema): only the chunks that hold a wanted channel are
  decompressed. Chunks that hold only a heavy (LiDAR) channel are never decompressed: each message's byte
  size comes from the chunk's MessageIndex (the distance between consecutive message offsets), from which
  :func:`loopgap.logs.writer.lidar_points_from_size` infers its point count, checked once per file against
  one decoded message. A topic-filtered :func:`read_log` of a LiDAR log so skips every cloud.
* **Through the data section in file order** (:func:`_scan`), schemas and channels taken from the records
  there, for every other file and whenever the caller asks (``scan=True``: ``loopgap validate`` holds the data
  section to the contract without trusting the summary). An unchunked file, a summary without indexes or
  without the channels (``repeat_channels=False``, which the MCAP spec allows) is read whole and is complete.

The one salvage: a file is ``truncated`` only when it is not whole (no valid footer, or a data section that
ends before its DataEnd record); every complete chunk before the cut is kept. A summary whose CRC does not
match or that does not parse is not used, but the file is not truncated for it: its data section is read
instead, and ``summary_problem`` says why. A chunk CRC or data-section CRC mismatch, or a chunk that does not
decompress, is an error (:class:`~loopgap.errors.LogReadError`), not a salvage.

Memory is bounded by the file, not by what it declares: a chunk may declare at most ``[ingest]
max_chunk_ratio`` times the file's size (and ``max_chunk_uncompressed_mb``) uncompressed, and is decompressed
through a stream that stops one byte past its declared size (:func:`chunk_limit`, :func:`chunk_records`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cached_property
from operator import attrgetter
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, ChunkIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from loopgap.config import IngestConfig
from loopgap.errors import LogReadError
from loopgap.logs.contract import METADATA_NAME

MCAP_MAGIC = MCAP0_MAGIC
# Plain ints for the record walk: an IntEnum member costs an attribute lookup per comparison.
_FOOTER_OP = int(Opcode.FOOTER)
_SCHEMA = int(Opcode.SCHEMA)
_CHANNEL = int(Opcode.CHANNEL)
_MESSAGE = int(Opcode.MESSAGE)
_CHUNK = int(Opcode.CHUNK)
_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_METADATA = int(Opcode.METADATA)
_DATA_END = int(Opcode.DATA_END)
# Message record: opcode (1) + length (8) + channel id (2) + sequence (4) + log time (8) + publish time (8).
_MESSAGE_HEADER = 31
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
# Footer record (opcode, length, summary start, summary offset start, summary CRC) and the closing magic.
_FOOTER = struct.Struct("<BQQQI")
_TAIL = _FOOTER.size + len(MCAP_MAGIC)
# DataEnd record (opcode, length, data section CRC), right before the summary (or the footer).
_DATA_END_REC = struct.Struct("<BQI")
_SUMMARY_ERRORS = (McapError, CRCValidationError, ValueError, EOFError, MemoryError, struct.error, OSError)
_RECORD_ERRORS = (McapError, ValueError, EOFError, struct.error)


def chunk_limit(file_size: int, limits: IngestConfig | None = None) -> int:
    """The largest uncompressed size a chunk of a file of ``file_size`` bytes may declare."""
    limits = limits or IngestConfig()
    return min(limits.max_chunk_uncompressed_mb << 20, limits.max_chunk_ratio * file_size)


def chunk_size_problem(usize: int, cap: int) -> str:
    """Why a chunk declaring ``usize`` bytes uncompressed is refused under the limit ``cap``, or ''."""
    if usize <= cap:
        return ""
    return (f"declares {usize} bytes uncompressed, more than this file may hold ({cap} bytes: [ingest] "
            "max_chunk_ratio times the file's size, at most max_chunk_uncompressed_mb)")


def decompress(compression: str, data: bytes | memoryview, usize: int) -> bytes:
    """A chunk's records, never more than one byte past its declared uncompressed size ``usize``.

    The streams stop at ``usize + 1`` bytes: a frame that declares (or holds) more than its chunk says is cut
    there whatever its own header claims, so the caller sees the excess without allocating it.

    Raises:
        UnsupportedCompressionError: Neither zstd, lz4 nor none. The decompressors' own errors (which share no
            base class) pass through.
    """
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().stream_reader(data).read(usize + 1)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=usize + 1)
    if compression == "":
        return bytes(data)
    raise UnsupportedCompressionError(compression)


class ChunkProblem(Exception):
    """What is wrong with a chunk (a phrase: the caller names the file and the chunk).

    Attributes:
        corrupt: The chunk is damaged (it does not decompress to what it declares, or fails its CRC), as
            opposed to refused (over the size limit, or an unsupported compression).
    """

    def __init__(self, problem: str, *, corrupt: bool) -> None:
        super().__init__(problem)
        self.corrupt = corrupt

    def describe(self, where: str = "") -> str:
        """The one-line error: ``chunk<where>: <problem>``, prefixed "corrupt" when the chunk is damaged."""
        return f"{'corrupt ' if self.corrupt else ''}chunk{where}: {self}"


def chunk_records(compression: str, data: bytes | memoryview, usize: int, crc: int, cap: int, *,
                  validate_crcs: bool) -> bytes:
    """A chunk's uncompressed records: held to the size limit ``cap``, decompressed with a bound, and checked
    against the declared size ``usize`` and (when ``validate_crcs`` and ``crc`` is not 0) the CRC.

    Raises:
        ChunkProblem: Why the records cannot be had.
    """
    if problem := chunk_size_problem(usize, cap):
        raise ChunkProblem(problem, corrupt=False)
    try:
        records = decompress(compression, data, usize)
    except UnsupportedCompressionError:
        raise ChunkProblem(f"unsupported compression {compression!r}", corrupt=False) from None
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors share no base class
        raise ChunkProblem(f"{type(exc).__name__}: {exc}", corrupt=True) from None
    if len(records) != usize:
        held = "more than" if len(records) > usize else f"{len(records)} bytes, not"
        raise ChunkProblem(f"holds {held} the {usize} bytes it declares", corrupt=True)
    if validate_crcs and crc:
        actual = zlib.crc32(records)
        if actual != crc:
            raise ChunkProblem(f"CRC mismatch (expected {crc:#010x}, got {actual:#010x})", corrupt=True)
    return records


@dataclass(frozen=True)
class ChannelInfo:
    """A channel with its schema."""

    id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass
class RawLog:
    """What :func:`read_raw` got out of a file.

    Attributes:
        metadata: The ``loopgap.episode`` record's map, or None.
        channels: Channels by topic.
        payloads: Message bytes per topic, in file order.
        log_times: Log times per topic, parallel to ``payloads``.
        publish_times: Publish times per topic, parallel to ``payloads``.
        sequences: Sequence numbers per topic, parallel to ``payloads``.
        sizes: For skipped (heavy) topics: log times and data sizes of their messages, from the indexes.
        truncated: The file is not whole (cut before its DataEnd record, or its footer is damaged): what its
            complete chunks held was salvaged.
        stop_reason: Why a salvage stopped, or why the file was salvaged.
        summary_problem: Why the summary was not used though the file ends in an intact footer (a summary
            CRC mismatch, or a summary that does not parse); the data section was read instead.
        heavy_sample: One decoded payload of each skipped topic, to check size-based inference against.
        start_ns: The earliest log time of any message (from the statistics, the chunk indexes or the chunks).
        end_ns: The latest.
        orphan_channel: The channel id of the first message met in the data section before its channel
            record (a message no reader can attribute), or None; the read goes on without it.
    """

    metadata: dict[str, str] | None
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    payloads: dict[str, list[bytes]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    publish_times: dict[str, list[int]] = field(default_factory=dict)
    sequences: dict[str, list[int]] = field(default_factory=dict)
    sizes: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)
    truncated: bool = False
    stop_reason: str = ""
    summary_problem: str = ""
    heavy_sample: dict[str, bytes] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    orphan_channel: int | None = None

    def _add_topic(self, topic: str) -> None:
        self.payloads.setdefault(topic, [])
        self.log_times.setdefault(topic, [])
        self.publish_times.setdefault(topic, [])
        self.sequences.setdefault(topic, [])


def _new_raw(topics: set[str] | None, heavy: set[str]) -> RawLog:
    """An empty raw log with a list for every wanted topic (with ``topics`` None, added as channels appear)."""
    raw = RawLog(metadata=None)
    for t in topics or ():
        raw._add_topic(t)
    for t in heavy:
        raw.sizes[t] = ([], [])
    return raw


@dataclass(frozen=True)
class _Plan:
    """How to read a file, decided from its footer and summary alone.

    ``summary`` is set when the file can be read through its chunk index; otherwise the data section is read
    in file order, and ``salvage`` (when set) says why the file does not count as whole even if that read
    reaches the DataEnd record.
    """

    summary: Summary | None
    salvage: str = ""
    data_end: int | None = None
    data_crc: int = 0
    #: Why the summary was not used though the footer is intact (its CRC, or it does not parse): the file is
    #: not truncated, so reaching the DataEnd record makes its data section whole.
    summary_problem: str = ""


def _indexable(summary: Summary) -> bool:
    """The summary alone says where every message is and what its channel and schema are."""
    if not summary.chunk_indexes:
        return False
    ids: set[int] = set()
    unindexed = False
    for ci in summary.chunk_indexes:
        ids.update(ci.message_index_offsets)
        unindexed = unindexed or not ci.message_index_offsets
    stats = summary.statistics
    if not ids <= summary.channels.keys():
        return False
    if unindexed and (stats is None or stats.channel_count > len(summary.channels)):
        return False  # a chunk without a MessageIndex may hold channels the summary does not repeat
    if not summary.metadata_indexes and (stats is None or stats.metadata_count):
        return False  # the metadata records are only found by reading the data section
    return all(ch.schema_id == 0 or ch.schema_id in summary.schemas for ch in summary.channels.values())


def _plan(buf: bytes | mmap.mmap, validate_crcs: bool, get_summary: Callable[[], Summary | None]) -> _Plan:
    n = len(buf)
    if n < len(MCAP_MAGIC) + _TAIL or buf[n - len(MCAP_MAGIC):] != MCAP_MAGIC:
        return _Plan(None, "no footer")
    opcode, length, start, _offsets, crc = _FOOTER.unpack_from(buf, n - _TAIL)
    if opcode != _FOOTER_OP or length != _FOOTER.size - 9 or start > n - _TAIL or 0 < start < len(MCAP_MAGIC):
        return _Plan(None, "footer record damaged")
    data_end, data_crc = None, 0
    end_of_data = start or n - _TAIL
    if end_of_data >= len(MCAP_MAGIC) + _DATA_END_REC.size:
        op, dlen, dcrc = _DATA_END_REC.unpack_from(buf, end_of_data - _DATA_END_REC.size)
        if op == _DATA_END and dlen == 4:
            data_end, data_crc = end_of_data - _DATA_END_REC.size, dcrc
    if validate_crcs and crc:
        # The CRC covers the summary and the footer up to its own field (the spec's summary_crc).
        with memoryview(buf) as mv:
            actual = zlib.crc32(mv[end_of_data:n - len(MCAP_MAGIC) - 4])
        if actual != crc:
            return _Plan(None, "", data_end, data_crc,
                         f"summary CRC mismatch (expected {crc:#010x}, got {actual:#010x})")
    if start == 0:
        return _Plan(None, "", data_end, data_crc)
    try:
        summary = get_summary()
    except _SUMMARY_ERRORS as exc:
        return _Plan(None, "", data_end, data_crc, f"summary unreadable ({type(exc).__name__})")
    if summary is None or not _indexable(summary):
        return _Plan(None, "", data_end, data_crc)
    return _Plan(summary, "", data_end, data_crc)


def _channels(summary: Summary) -> dict[int, ChannelInfo]:
    out = {}
    for ch in summary.channels.values():
        sc = summary.schemas.get(ch.schema_id)
        out[ch.id] = ChannelInfo(ch.id, ch.topic, ch.message_encoding, dict(ch.metadata),
                                 sc.name if sc else "", sc.encoding if sc else "", sc.data if sc else b"")
    return out


@dataclass(frozen=True)
class _Chunk:
    """A chunk record's header fields and its (still compressed) records."""

    offset: int
    start: int
    end: int
    usize: int
    crc: int
    compression: str
    data_offset: int
    data: memoryview


def _chunk(buf: memoryview, off: int, path: str) -> _Chunk:
    try:
        opcode, length = _REC.unpack_from(buf, off)
        if opcode != _CHUNK:
            raise LogReadError(path, f"chunk index points at offset {off}, which holds no chunk")
        start, end, usize, crc = _CHUNK_HEAD.unpack_from(buf, off + 9)
        p = off + 9 + _CHUNK_HEAD.size
        (clen,) = _U32.unpack_from(buf, p)
        compression = bytes(buf[p + 4:p + 4 + clen]).decode()
        p += 4 + clen
        (rlen,) = _U64.unpack_from(buf, p)
    except (struct.error, UnicodeDecodeError) as exc:
        raise LogReadError(path, f"corrupt chunk at offset {off}: {exc}") from None
    if p + 8 + rlen > min(off + 9 + length, len(buf)):
        raise LogReadError(path, f"corrupt chunk at offset {off}: its records run past the chunk's end")
    return _Chunk(off, start, end, usize, crc, compression, p + 8, buf[p + 8:p + 8 + rlen])


def _check_size(offset: int, usize: int, path: str, cap: int) -> None:
    if problem := chunk_size_problem(usize, cap):
        raise LogReadError(path, ChunkProblem(problem, corrupt=False).describe(f" at offset {offset}"))


def _records(c: _Chunk, path: str, validate_crcs: bool, cap: int) -> bytes:
    """The uncompressed records of a chunk, never more than its declared size (itself at most ``cap``)."""
    try:
        return chunk_records(c.compression, c.data, c.usize, c.crc, cap, validate_crcs=validate_crcs)
    except ChunkProblem as exc:
        raise LogReadError(path, exc.describe(f" at offset {c.offset}")) from None


def _decompress(buf: memoryview, ci: ChunkIndex, path: str, validate_crcs: bool) -> bytes:
    """The uncompressed records of the chunk a chunk index points at.

    The index's size was held to the file's limit (:func:`_read_indexed`); the chunk must declare the same.
    """
    c = _chunk(buf, ci.chunk_start_offset, path)
    if c.usize != ci.uncompressed_size:
        raise LogReadError(path, f"corrupt chunk at offset {c.offset}: declares {c.usize} bytes uncompressed, "
                              f"its index {ci.uncompressed_size}")
    return _records(c, path, validate_crcs, ci.uncompressed_size)


class _Found:
    """Schemas and channels met in the data section, when the summary does not hold them.

    ``topics`` None wants every topic; ``ids`` holds every channel id met, wanted or not, so that a message on
    any other id is known to come before its channel record.
    """

    def __init__(self, raw: RawLog, topics: set[str] | None, heavy: set[str], wanted: dict[int, str],
                 heavy_ids: dict[int, str]) -> None:
        self.raw, self.topics, self.heavy = raw, topics, heavy
        self.wanted, self.heavy_ids = wanted, heavy_ids
        self.schemas: dict[int, Schema] = {}
        self.ids: set[int] = set()

    def record(self, opcode: int, data: bytes) -> None:
        stream = ReadDataStream(io.BytesIO(data))
        if opcode == _SCHEMA:
            schema = Schema.read(stream)
            self.schemas[schema.id] = schema
            return
        ch = Channel.read(stream)
        if ch.id in self.ids:
            return  # a channel repeated in a later chunk
        self.ids.add(ch.id)
        sc = self.schemas.get(ch.schema_id)
        self.raw.channels.setdefault(ch.topic, ChannelInfo(
            ch.id, ch.topic, ch.message_encoding, dict(ch.metadata), sc.name if sc else "",
            sc.encoding if sc else "", sc.data if sc else b""))
        if self.topics is None or ch.topic in self.topics:
            self.wanted[ch.id] = ch.topic
            self.raw._add_topic(ch.topic)
        elif ch.topic in self.heavy:
            self.heavy_ids[ch.id] = ch.topic


def _walk(records: bytes, wanted: dict[int, str], raw: RawLog, path: str,
          heavy: dict[int, str] | None = None, found: _Found | None = None) -> bool:
    """Append every wanted message of a chunk's records to ``raw`` (and measure the heavy ones).

    Returns whether the records hold any message (of any channel).

    ``records`` is the decompressed ``bytes``: slicing it copies a payload in one step, where a memoryview
    slice and ``tobytes`` took two (about 1 ms per 400-frame episode). With ``found``, the chunk's schema
    and channel records add to ``wanted`` and ``heavy`` as they come (the summary did not repeat them).
    """
    if heavy is None:
        heavy = {}  # not ``heavy or {}``: channels found in this chunk must land in the caller's dict
    n = len(records)
    p = 0
    unpack_rec = _REC.unpack_from
    unpack_msg = _MSG.unpack_from
    messages = False
    while p < n:
        if p + 9 > n:
            raise LogReadError(path, "corrupt chunk: record header runs past the chunk's end")
        opcode, length = unpack_rec(records, p)
        end = p + 9 + length
        if end > n:
            raise LogReadError(path, "corrupt chunk: record runs past the chunk's end")
        if opcode == _MESSAGE:
            messages = True
            cid, seq, log_time, pub = unpack_msg(records, p + 9)
            topic = wanted.get(cid)
            if topic is not None:
                raw.payloads[topic].append(records[p + _MESSAGE_HEADER:end])
                raw.log_times[topic].append(log_time)
                raw.publish_times[topic].append(pub)
                raw.sequences[topic].append(seq)
            elif cid in heavy:
                times, sizes = raw.sizes[heavy[cid]]
                times.append(log_time)
                sizes.append(end - p - _MESSAGE_HEADER)
                raw.heavy_sample.setdefault(heavy[cid], records[p + _MESSAGE_HEADER:end])
            elif found is not None and raw.orphan_channel is None and cid not in found.ids:
                raw.orphan_channel = cid
        elif found is not None and opcode in (_SCHEMA, _CHANNEL):
            try:
                found.record(opcode, records[p + 9:end])
            except (McapError, struct.error, UnicodeDecodeError) as exc:
                raise LogReadError(path, f"corrupt chunk: bad schema or channel record ({exc})") from None
        p = end
    return messages


def _index_entries(buf: memoryview, ci: ChunkIndex, cid: int) -> tuple[int, ...] | None:
    """A channel's MessageIndex entries in a chunk, flat (log time, offset, log time, offset, ...)."""
    off = ci.message_index_offsets[cid]
    opcode, _length = _REC.unpack_from(buf, off)
    if opcode != _MESSAGE_INDEX:
        return None
    (nbytes,) = _U32.unpack_from(buf, off + 9 + 2)
    return struct.unpack_from(f"<{2 * (nbytes // 16)}Q", buf, off + 9 + 2 + 4)


def _index_sizes(buf: memoryview, ci: ChunkIndex, cid: int, times: list[int], sizes: list[int]) -> None:
    """Log times and data sizes of one channel's messages in a chunk, from its MessageIndex only."""
    entries = _index_entries(buf, ci, cid)
    if entries is None:
        return
    # Message offsets within the uncompressed chunk, plus the chunk's end; a message's record spans from its
    # offset to the next record. Other channels' records may sit between, so take the next offset of *any*
    # channel: with one channel per chunk (how EpisodeWriter writes clouds) that is this channel's next one.
    offsets = sorted(entries[1::2])
    ends = {o: e for o, e in zip(offsets, [*offsets[1:], ci.uncompressed_size], strict=True)}
    for i in range(len(entries) // 2):
        t, o = entries[2 * i], entries[2 * i + 1]
        times.append(t)
        sizes.append(ends[o] - o - _MESSAGE_HEADER)


def _first_message(buf: memoryview, ci: ChunkIndex, cid: int, path: str, cap: int) -> bytes | None:
    """The payload of a channel's first message in a chunk, decompressing only the chunk's head.

    The sample cloud checks the size rule; decompressing its whole ~4 MiB chunk (and checking the CRC) cost
    as much as ingesting a small episode, and LiDAR-only chunks are otherwise never read at all.
    """
    entries = _index_entries(buf, ci, cid)
    if not entries:
        return None
    start = min(entries[1::2])
    c = _chunk(buf, ci.chunk_start_offset, path)
    _check_size(c.offset, c.usize, path, cap)
    if start + _MESSAGE_HEADER > c.usize:
        return None
    try:
        if c.compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(c.data)
            parts = [reader.read(start + 9)]
            (length,) = _U64.unpack_from(parts[0], start + 1)
            want, have = min(start + 9 + length, c.usize), len(parts[0])
            while have < want and (more := reader.read(want - have)):
                parts.append(more)
                have += len(more)
            records = b"".join(parts)
        elif c.compression == "":
            records = bytes(c.data)
        else:
            records = _records(c, path, True, cap)
    except LogReadError:
        raise
    except Exception as exc:  # zstd errors share no base class
        raise LogReadError(path, f"corrupt chunk at offset {c.offset}: {type(exc).__name__}: {exc}") from None
    if len(records) < start + _MESSAGE_HEADER or records[start] != _MESSAGE:
        return None
    (length,) = _U64.unpack_from(records, start + 1)
    end = start + 9 + length
    return records[start + _MESSAGE_HEADER:end] if end <= len(records) else None


class LogFile:
    """An MCAP file opened for reading: memory-mapped, its summary parsed; its content hash on first use.

    The hash (:attr:`source_id`, ingest's episode id) is SHA-256 over the file's bytes, except that the
    compressed records of a chunk holding only heavy (LiDAR) messages are stood for by that chunk's header,
    which carries the CRC-32 of the uncompressed records; so a LiDAR log is identified without reading its
    clouds. A file read through its data section (or a heavy chunk without a CRC) is hashed byte for byte.

    Args:
        path: The file.
        heavy: Topics whose chunks are not read when they hold nothing else.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).

    Raises:
        LogReadError: Cannot open, empty, or not MCAP.
    """

    def __init__(self, path: str | Path, heavy: Iterable[str] = (), limits: IngestConfig | None = None) -> None:
        path = str(path)
        self.path = path
        self.heavy = set(heavy)
        try:
            self._fh = open(path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LogReadError(path, f"cannot open ({exc.strerror})") from None
        self._mm: mmap.mmap | None = None
        try:
            size = os.fstat(self._fh.fileno()).st_size
            if size == 0:
                raise LogReadError(path, "empty file")
            self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
            if self._mm[:len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise LogReadError(path, "not an MCAP file (bad magic bytes)")
            self._cap = chunk_limit(size, limits)
            self._reader = SeekingReader(self._fh)
            self._plan = _plan(self._mm, True, self._reader.get_summary)
            self.summary = self._plan.summary
        except BaseException:
            self.close()
            raise

    def _heavy_chunks(self) -> list[ChunkIndex]:
        if self.summary is None:
            return []
        ids = {cid for cid, ch in self.summary.channels.items() if ch.topic in self.heavy}
        return [ci for ci in self.summary.chunk_indexes
                if ci.message_index_offsets and set(ci.message_index_offsets) <= ids]

    @cached_property
    def source_id(self) -> str:
        """SHA-256 of the file, a heavy-only chunk's compressed records stood for by its header (see above).

        Computed on first use (``read_log`` and ``loopgap validate`` never need it), while the file is open.
        """
        if self._mm is None:
            raise LogReadError(self.path, "closed before its content hash was taken")
        h = hashlib.sha256()
        with memoryview(self._mm) as mv:
            pos = 0
            for ci in sorted(self._heavy_chunks(), key=lambda c: c.chunk_start_offset):
                c = _chunk(mv, ci.chunk_start_offset, self.path)
                if c.crc == 0 or c.offset < pos:
                    continue
                h.update(mv[pos:c.data_offset])
                pos = c.data_offset + len(c.data)
            h.update(mv[pos:])
        return h.hexdigest()

    def read(self, topics: set[str] | None, *, validate_crcs: bool = True, scan: bool = False) -> RawLog:
        """The messages of ``topics`` (None: every topic) and the sizes of the heavy topics (see :func:`read_raw`)."""
        assert self._mm is not None  # noqa: S101 - set in __init__
        plan = self._plan if validate_crcs else _plan(self._mm, False, self._reader.get_summary)
        with memoryview(self._mm) as mv:
            return _read(mv, plan, self.path, topics, self.heavy, validate_crcs, self._cap, scan)

    def close(self) -> None:
        """Release the mapping and the file."""
        if self._mm is not None:
            with contextlib.suppress(BufferError):  # a view is still alive; the mapping goes with it
                self._mm.close()
            self._mm = None
        self._fh.close()

    def __enter__(self) -> LogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_raw(buf: bytes, path: str, topics: set[str] | None, heavy: Iterable[str] = (), *,
             validate_crcs: bool = True, limits: IngestConfig | None = None, scan: bool = False) -> RawLog:
    """Read the messages of ``topics`` and the sizes of ``heavy`` topics from an MCAP file in memory.

    Args:
        buf: The file's bytes.
        path: For error messages.
        topics: Topics whose payloads are wanted; None for every topic.
        heavy: Topics whose messages are only measured (their chunks are not decompressed when they hold
            nothing else).
        validate_crcs: Check the summary, data section and chunk CRCs.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).
        scan: Read the data section in file order even where the chunk index could be used.

    Returns:
        The raw log.

    Raises:
        LogReadError: Not an MCAP file, a corrupt chunk, a chunk declaring more than the limits allow, or a
            chunk or data section CRC mismatch.
    """
    if buf[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise LogReadError(path, "empty file" if not buf else "not an MCAP file (bad magic bytes)")
    cap = chunk_limit(len(buf), limits)
    plan = _plan(buf, validate_crcs, lambda: SeekingReader(io.BytesIO(buf)).get_summary())
    return _read(memoryview(buf), plan, path, topics, set(heavy), validate_crcs, cap, scan)


def _read(mv: memoryview, plan: _Plan, path: str, topics: set[str] | None, heavy: set[str], validate_crcs: bool,
          cap: int, scan: bool) -> RawLog:
    if topics is not None:
        heavy = heavy - topics  # a topic asked for is read, not measured
    if scan or plan.summary is None:
        return _scan(mv, plan, path, topics, heavy, validate_crcs, cap)
    return _read_indexed(mv, plan, path, topics, heavy, validate_crcs, cap)


def _read_indexed(mv: memoryview, plan: _Plan, path: str, topics: set[str] | None, heavy: set[str],
                  validate_crcs: bool, cap: int) -> RawLog:
    summary = plan.summary
    assert summary is not None  # noqa: S101 - the plan chose the index
    by_id = _channels(summary)
    if topics is None:
        topics, heavy = {ch.topic for ch in by_id.values()}, set()
    raw = _new_raw(topics, heavy)
    raw.metadata = _metadata(mv, summary)
    raw.channels = {ch.topic: ch for ch in by_id.values()}
    wanted = {cid: ch.topic for cid, ch in by_id.items() if ch.topic in topics}
    heavy_ids = {cid: ch.topic for cid, ch in by_id.items() if ch.topic in heavy}
    stats = summary.statistics
    if stats is not None and stats.message_count:
        raw.start_ns, raw.end_ns = stats.message_start_time, stats.message_end_time
    elif stats is None:
        raw.start_ns = min(ci.message_start_time for ci in summary.chunk_indexes)
        raw.end_ns = max(ci.message_end_time for ci in summary.chunk_indexes)
    skipped = False
    try:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            cids = set(ci.message_index_offsets)
            if cids & wanted.keys() or not cids:
                # A heavy message that shares a chunk with wanted ones is measured while walking.
                _check_size(ci.chunk_start_offset, ci.uncompressed_size, path, cap)
                _walk(_decompress(mv, ci, path, validate_crcs), wanted, raw, path, heavy_ids)
                continue
            skipped = True
            for cid in cids & heavy_ids.keys():
                topic = heavy_ids[cid]
                _index_sizes(mv, ci, cid, *raw.sizes[topic])
                if topic not in raw.heavy_sample:
                    # One cloud per file is decoded, to check the size-based point count against.
                    sample = _first_message(mv, ci, cid, path, cap)
                    if sample is not None:
                        raw.heavy_sample[topic] = sample
    except (struct.error, IndexError) as exc:
        raise LogReadError(path, f"corrupt index: {exc}") from None
    if validate_crcs and plan.data_crc and plan.data_end is not None and not skipped:
        # Checked only where every chunk was read anyway: a LiDAR log's clouds are never touched.
        _check_data_crc(mv, plan.data_end, plan.data_crc, path)
    return raw


def _check_data_crc(mv: memoryview, data_end: int, expected: int, path: str) -> None:
    actual = zlib.crc32(mv[:data_end])
    if actual != expected:
        raise LogReadError(path, f"data section CRC mismatch (expected {expected:#010x}, got {actual:#010x})")


def _episode_metadata(mv: memoryview, offset: int, end: int) -> dict[str, str] | None:
    """The map of the Metadata record whose content spans ``offset + 9`` to ``end``, if it is the episode's.

    The one metadata reader, of the data section's records and of those the summary's index points at.

    Raises:
        McapError, ValueError, EOFError, struct.error: The record does not parse.
    """
    record = Metadata.read(ReadDataStream(io.BytesIO(bytes(mv[offset + 9:end]))))
    return dict(record.metadata) if record.name == METADATA_NAME else None


def _metadata(mv: memoryview, summary: Summary) -> dict[str, str] | None:
    """The episode's metadata through the summary's metadata index; None when absent or unreadable."""
    try:
        for mi in summary.metadata_indexes:
            opcode, length = _REC.unpack_from(mv, mi.offset)
            end = mi.offset + 9 + length
            if opcode != _METADATA or end > len(mv):
                return None
            meta = _episode_metadata(mv, mi.offset, end)
            if meta is not None:
                return meta
    except _RECORD_ERRORS:
        return None
    return None


def _scan(mv: memoryview, plan: _Plan, path: str, topics: set[str] | None, heavy: set[str], validate_crcs: bool,
          cap: int) -> RawLog:
    """Read the data section in file order, up to its DataEnd record or to where the file is cut: the salvage."""
    raw = _new_raw(topics, heavy)
    wanted: dict[int, str] = {}
    heavy_ids: dict[int, str] = {}
    found = _Found(raw, topics, heavy, wanted, heavy_ids)
    n = len(mv)
    p = len(MCAP_MAGIC)
    stop = ""
    while True:
        if p + 9 > n:
            stop = f"the file ends inside a record header at offset {p}"
            break
        opcode, length = _REC.unpack_from(mv, p)
        end = p + 9 + length
        if end > n:
            stop = f"the record at offset {p} runs past the end of the file"
            break
        if opcode == _DATA_END:
            if validate_crcs:
                (crc,) = _U32.unpack_from(mv, p + 9) if length >= 4 else (0,)
                if crc:
                    _check_data_crc(mv, p, crc, path)
            break
        if opcode == _FOOTER_OP:
            stop = f"no DataEnd record before the footer at offset {p}"
            break
        try:
            if opcode == _CHUNK:
                c = _chunk(mv, p, path)
                # A chunk's declared times count only if it holds messages: one of schemas and channels
                # declares 0 and 0. Messages logged at time 0 make a real chunk declare 0 too.
                if _walk(_records(c, path, validate_crcs, cap), wanted, raw, path, heavy_ids, found):
                    raw.start_ns = c.start if raw.start_ns is None else min(raw.start_ns, c.start)
                    raw.end_ns = c.end if raw.end_ns is None else max(raw.end_ns, c.end)
            elif opcode == _MESSAGE:
                # An unchunked file: the records of one chunk, laid out in the data section.
                _walk(bytes(mv[p:end]), wanted, raw, path, heavy_ids, found)
                (log_time,) = _U64.unpack_from(mv, p + 9 + 6)
                raw.start_ns = log_time if raw.start_ns is None else min(raw.start_ns, log_time)
                raw.end_ns = log_time if raw.end_ns is None else max(raw.end_ns, log_time)
            elif opcode in (_SCHEMA, _CHANNEL):
                _walk(bytes(mv[p:end]), wanted, raw, path, heavy_ids, found)
            elif opcode == _METADATA and raw.metadata is None:
                raw.metadata = _episode_metadata(mv, p, end)
        except (McapError, struct.error, UnicodeDecodeError) as exc:
            stop = f"bad record at offset {p}: {type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            break
        p = end
    raw.truncated = bool(stop or plan.salvage)
    raw.stop_reason = stop or plan.salvage
    raw.summary_problem = plan.summary_problem
    return raw




@dataclass(frozen=True)
class RawMessage:
    """One message, undecoded."""

    topic: str
    log_time: int
    data: bytes
    schema_name: str
    schema_data: bytes


@dataclass
class LogContents:
    """What :func:`read_log` got out of a log: its messages in log-time order, one record each.

    Attributes:
        path: The file.
        metadata: The ``loopgap.episode`` record's map, or None.
        messages: Every message of the topics read, sorted by log time (stable: file order within a topic).
        truncated: The file is not whole; what its complete chunks held was salvaged.
        stop_reason: Why reading stopped early, or why the file counts as cut (no footer).
        schemas: ``(schema name, schema data)`` of every topic's channel, whatever topics were read.
        summary_problem: Why the summary was not used (its CRC, or it does not parse); the data section was
            read instead.
    """

    path: str
    metadata: dict[str, str] | None
    messages: list[RawMessage] = field(default_factory=list)
    truncated: bool = False
    stop_reason: str = ""
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    summary_problem: str = ""


def read_log(path: str | Path, topics: Iterable[str] | None = None, *, validate_crcs: bool = True,
             limits: IngestConfig | None = None) -> LogContents:
    """Read a log's metadata and messages (optionally only some topics), salvaging a truncated file.

    Without ``topics`` the data section is read in file order, as ``loopgap validate`` needs; with them, a
    whole file is read through its chunk index and only the chunks holding a wanted topic are decompressed
    (``/events`` of a LiDAR log touches no cloud).

    Args:
        path: The MCAP file.
        topics: Keep only these topics.
        validate_crcs: Check chunk and data-section CRCs; a mismatch is an error, not a salvage.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).

    Returns:
        The contents; ``truncated`` is set when the file had to be salvaged.

    Raises:
        LogReadError: Cannot be read, empty, not an MCAP file, a corrupt chunk (CRC mismatch, bad compression,
            over the limit), or a message before its channel record.
    """
    path = str(path)
    wanted = None if topics is None else set(topics)
    with LogFile(path, (), limits) as log:
        raw = log.read(wanted, validate_crcs=validate_crcs, scan=wanted is None)
    if raw.orphan_channel is not None:
        raise LogReadError(path, f"message on channel {raw.orphan_channel} before its channel record")
    messages = []
    for topic, payloads in raw.payloads.items():
        ch = raw.channels.get(topic)
        name, data = (ch.schema_name, ch.schema_data) if ch is not None else ("", b"")
        messages += [RawMessage(topic, t, d, name, data)
                     for t, d in zip(raw.log_times[topic], payloads, strict=True)]
    messages.sort(key=attrgetter("log_time"))
    return LogContents(path=path, metadata=raw.metadata, messages=messages, truncated=raw.truncated,
                       stop_reason=raw.stop_reason,
                       schemas={t: (ch.schema_name, ch.schema_data) for t, ch in raw.channels.items()},
                       summary_problem=raw.summary_problem)
