"""Reading the raw messages ingest needs out of an MCAP file held in memory, as fast as Python allows.

A whole file (one with a summary) is read through its chunk index: only the chunks that hold a wanted channel
are decompressed, and their records are walked with ``struct`` on a memoryview, which costs about a third of
what mcap's own ``iter_messages`` spends building a record object per message. Chunks that hold only the
LiDAR channel are never decompressed: each message's byte size comes from the chunk's MessageIndex (the
distance between consecutive message offsets) and its point count is inferred from that size (see
:func:`lidar_points_from_size`), checked once per file against one decoded message.

A file without a summary (the recorder crashed) is salvaged with mcap's non-seeking reader in file order:
every message of every complete chunk is kept, reading stops at the first broken record, and the caller
sorts. A CRC mismatch or a chunk that does not decompress is an error, not a salvage.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field

import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import ChunkIndex
from mcap.stream_reader import CRCValidationError
from mcap.summary import Summary

from loopgap.errors import CorruptLogError
from loopgap.logs.contract import METADATA_NAME

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
# Message record: opcode (1) + length (8) + channel id (2) + sequence (4) + log time (8) + publish time (8).
_MESSAGE_HEADER = 31
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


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
        sizes: For skipped (heavy) topics: log times and data sizes of their messages, from the indexes.
        truncated: No summary: the file was salvaged.
        stop_reason: Why a salvage stopped.
        heavy_sample: One decoded payload of each skipped topic, to check size-based inference against.
    """

    metadata: dict[str, str] | None
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    payloads: dict[str, list[bytes]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    sizes: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)
    truncated: bool = False
    stop_reason: str = ""
    heavy_sample: dict[str, bytes] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None


def _summary(buf: bytes, path: str) -> Summary | None:
    try:
        summary = SeekingReader(io.BytesIO(buf)).get_summary()
    except (McapError, CRCValidationError, ValueError, EOFError, MemoryError, struct.error):
        return None
    if summary is None or not summary.chunk_indexes:
        return None
    return summary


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
    usize: int
    crc: int
    compression: str
    data_offset: int
    data: memoryview


def _chunk(buf: memoryview, ci: ChunkIndex, path: str) -> _Chunk:
    off = ci.chunk_start_offset
    opcode, _length = _REC.unpack_from(buf, off)
    if opcode != _OP_CHUNK:
        raise CorruptLogError(path, f"chunk index points at offset {off}, which holds no chunk")
    start, _end, usize, crc = _CHUNK_HEAD.unpack_from(buf, off + 9)
    p = off + 9 + _CHUNK_HEAD.size
    (clen,) = _U32.unpack_from(buf, p)
    compression = bytes(buf[p + 4:p + 4 + clen]).decode()
    p += 4 + clen
    (rlen,) = _U64.unpack_from(buf, p)
    return _Chunk(off, start, usize, crc, compression, p + 8, buf[p + 8:p + 8 + rlen])


def _decompress(buf: memoryview, ci: ChunkIndex, path: str, validate_crcs: bool) -> tuple[bytes, int]:
    """The uncompressed records of a chunk, and the chunk's message start time."""
    c = _chunk(buf, ci, path)
    off, usize, crc, compression, data = c.offset, c.usize, c.crc, c.compression, c.data
    try:
        if compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            records = lz4.frame.decompress(data)
        elif compression == "":
            records = bytes(data)
        else:
            raise CorruptLogError(path, f"chunk at offset {off}: unsupported compression {compression!r}")
    except CorruptLogError:
        raise
    except Exception as exc:  # zstd/lz4 errors share no base class
        raise CorruptLogError(path, f"corrupt chunk at offset {off}: {type(exc).__name__}: {exc}") from None
    if len(records) != usize:
        raise CorruptLogError(path, f"corrupt chunk at offset {off}: {len(records)} bytes, expected {usize}")
    if validate_crcs and crc != 0 and zlib.crc32(records) != crc:
        raise CorruptLogError(path, f"corrupt chunk at offset {off}: CRC mismatch")
    return records, c.start


def _walk(records: bytes, wanted: dict[int, str], raw: RawLog, path: str,
          heavy: dict[int, str] | None = None) -> None:
    """Append every wanted message of a chunk's records to ``raw`` (and measure the heavy ones).

    ``records`` is the decompressed ``bytes``: slicing it copies a payload in one step, where a memoryview
    slice and ``tobytes`` took two (about 1 ms per 400-frame episode).
    """
    heavy = heavy or {}
    n = len(records)
    p = 0
    unpack_rec = _REC.unpack_from
    unpack_msg = _MSG.unpack_from
    while p < n:
        if p + 9 > n:
            raise CorruptLogError(path, "corrupt chunk: record header runs past the chunk's end")
        opcode, length = unpack_rec(records, p)
        end = p + 9 + length
        if end > n:
            raise CorruptLogError(path, "corrupt chunk: record runs past the chunk's end")
        if opcode == _OP_MESSAGE:
            cid, _seq, log_time, _pub = unpack_msg(records, p + 9)
            topic = wanted.get(cid)
            if topic is not None:
                raw.payloads[topic].append(records[p + _MESSAGE_HEADER:end])
                raw.log_times[topic].append(log_time)
            elif cid in heavy:
                times, sizes = raw.sizes[heavy[cid]]
                times.append(log_time)
                sizes.append(end - p - _MESSAGE_HEADER)
                raw.heavy_sample.setdefault(heavy[cid], records[p + _MESSAGE_HEADER:end])
        p = end


def _index_entries(buf: memoryview, ci: ChunkIndex, cid: int) -> tuple[int, ...] | None:
    """A channel's MessageIndex entries in a chunk, flat (log time, offset, log time, offset, ...)."""
    off = ci.message_index_offsets[cid]
    opcode, _length = _REC.unpack_from(buf, off)
    if opcode != _OP_MESSAGE_INDEX:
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


def _first_message(buf: memoryview, ci: ChunkIndex, cid: int, path: str) -> bytes | None:
    """The payload of a channel's first message in a chunk, decompressing only the chunk's head.

    The sample cloud checks the size rule; decompressing its whole ~4 MiB chunk (and checking the CRC) cost
    as much as ingesting a small episode, and LiDAR-only chunks are otherwise never read at all.
    """
    entries = _index_entries(buf, ci, cid)
    if not entries:
        return None
    start = min(entries[1::2])
    c = _chunk(buf, ci, path)
    try:
        if c.compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(c.data)
            parts = [reader.read(start + 9)]
            (length,) = _U64.unpack_from(parts[0], start + 1)
            want, have = start + 9 + length, len(parts[0])
            while have < want and (more := reader.read(want - have)):
                parts.append(more)
                have += len(more)
            records = b"".join(parts)
        elif c.compression == "":
            records = bytes(c.data)
        else:
            records, _ = _decompress(buf, ci, path, validate_crcs=True)
    except CorruptLogError:
        raise
    except Exception as exc:  # zstd errors share no base class
        raise CorruptLogError(path, f"corrupt chunk at offset {c.offset}: {type(exc).__name__}: {exc}") from None
    if len(records) < start + _MESSAGE_HEADER or records[start] != _OP_MESSAGE:
        return None
    (length,) = _U64.unpack_from(records, start + 1)
    end = start + 9 + length
    return records[start + _MESSAGE_HEADER:end] if end <= len(records) else None


class LogFile:
    """An MCAP file opened for ingest: memory-mapped, its summary parsed, its content hash computed.

    The hash is SHA-256 over the file's bytes, except that the compressed records of a chunk holding only
    heavy (LiDAR) messages are stood for by that chunk's header, which carries the CRC-32 of the
    uncompressed records; so a LiDAR log is identified without reading its clouds. A file without a summary
    (or a heavy chunk without a CRC) is hashed byte for byte.

    Args:
        path: The file.
        heavy: Topics whose chunks are not read when they hold nothing else.

    Raises:
        CorruptLogError: Cannot open, empty, or not MCAP.
    """

    def __init__(self, path: str, heavy: set[str]) -> None:
        self.path = path
        self.heavy = heavy
        try:
            self._fh = open(path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise CorruptLogError(path, f"cannot open ({exc.strerror})") from None
        self._mm: mmap.mmap | None = None
        try:
            size = os.fstat(self._fh.fileno()).st_size
            if size == 0:
                raise CorruptLogError(path, "empty file")
            self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
            if self._mm[:len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise CorruptLogError(path, "not an MCAP file (bad magic bytes)")
            self._reader = SeekingReader(self._fh)
            try:
                summary = self._reader.get_summary()
            except (McapError, CRCValidationError, ValueError, EOFError, MemoryError, struct.error):
                summary = None
            self.summary = summary if summary is not None and summary.chunk_indexes else None
            self.source_id = self._hash()
        except BaseException:
            self.close()
            raise

    def _heavy_chunks(self) -> list[ChunkIndex]:
        if self.summary is None:
            return []
        ids = {cid for cid, ch in self.summary.channels.items() if ch.topic in self.heavy}
        return [ci for ci in self.summary.chunk_indexes
                if ci.message_index_offsets and set(ci.message_index_offsets) <= ids]

    def _hash(self) -> str:
        assert self._mm is not None  # noqa: S101 - set in __init__ before hashing
        h = hashlib.sha256()
        with memoryview(self._mm) as mv:
            pos = 0
            for ci in sorted(self._heavy_chunks(), key=lambda c: c.chunk_start_offset):
                c = _chunk(mv, ci, self.path)
                if c.crc == 0 or c.offset < pos:
                    continue
                h.update(mv[pos:c.data_offset])
                pos = c.data_offset + len(c.data)
            h.update(mv[pos:])
        return h.hexdigest()

    def read(self, topics: set[str], *, validate_crcs: bool = True) -> RawLog:
        """The messages of ``topics`` and the sizes of the heavy topics (see :func:`read_raw`)."""
        assert self._mm is not None  # noqa: S101 - set in __init__
        if self.summary is None:
            return _salvage(self._mm[:], self.path, topics, self.heavy, validate_crcs)
        metadata = None
        try:
            for record in self._reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
                    break
        except (McapError, ValueError, EOFError, struct.error):
            metadata = None
        with memoryview(self._mm) as mv:
            return _read_indexed(mv, self.summary, metadata, self.path, topics, self.heavy, validate_crcs)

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


def read_raw(buf: bytes, path: str, topics: set[str], heavy: set[str], *, validate_crcs: bool = True) -> RawLog:
    """Read the messages of ``topics`` and the sizes of ``heavy`` topics from an MCAP file in memory.

    Args:
        buf: The file's bytes.
        path: For error messages.
        topics: Topics whose payloads are wanted.
        heavy: Topics whose messages are only measured (their chunks are not decompressed when they hold
            nothing else).
        validate_crcs: Check chunk CRCs.

    Returns:
        The raw log.

    Raises:
        CorruptLogError: Not an MCAP file, a corrupt chunk, or a CRC mismatch.
    """
    if buf[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise CorruptLogError(path, "empty file" if not buf else "not an MCAP file (bad magic bytes)")
    summary = _summary(buf, path)
    if summary is None:
        return _salvage(buf, path, topics, heavy, validate_crcs)
    return _read_indexed(memoryview(buf), summary, _metadata(buf), path, topics, heavy, validate_crcs)


def _read_indexed(mv: memoryview, summary: Summary, metadata: dict[str, str] | None, path: str, topics: set[str],
                  heavy: set[str], validate_crcs: bool) -> RawLog:
    raw = RawLog(metadata=metadata)
    by_id = _channels(summary)
    raw.channels = {ch.topic: ch for ch in by_id.values()}
    wanted = {cid: ch.topic for cid, ch in by_id.items() if ch.topic in topics}
    heavy_ids = {cid: ch.topic for cid, ch in by_id.items() if ch.topic in heavy}
    for t in topics:
        raw.payloads[t] = []
        raw.log_times[t] = []
    for t in heavy:
        raw.sizes[t] = ([], [])
    stats = summary.statistics
    if stats is not None and stats.message_count:
        raw.start_ns, raw.end_ns = stats.message_start_time, stats.message_end_time
    try:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            cids = set(ci.message_index_offsets)
            if cids & wanted.keys() or not cids:
                # A heavy message that shares a chunk with wanted ones is measured while walking.
                records, _ = _decompress(mv, ci, path, validate_crcs)
                _walk(records, wanted, raw, path, heavy_ids)
                continue
            for cid in cids & heavy_ids.keys():
                topic = heavy_ids[cid]
                if topic in raw.heavy_sample:
                    _index_sizes(mv, ci, cid, *raw.sizes[topic])
                else:
                    # One cloud per file is decoded, to check the size-based point count against.
                    _index_sizes(mv, ci, cid, *raw.sizes[topic])
                    sample = _first_message(mv, ci, cid, path)
                    if sample is not None:
                        raw.heavy_sample[topic] = sample
    except (struct.error, IndexError) as exc:
        raise CorruptLogError(path, f"corrupt index: {exc}") from None
    return raw


def _metadata(buf: bytes) -> dict[str, str] | None:
    try:
        for record in SeekingReader(io.BytesIO(buf)).iter_metadata():
            if record.name == METADATA_NAME:
                return dict(record.metadata)
    except (McapError, ValueError, EOFError, struct.error):
        return None
    return None


def _salvage(buf: bytes, path: str, topics: set[str], heavy: set[str], validate_crcs: bool) -> RawLog:
    raw = RawLog(metadata=None, truncated=True)
    for t in topics:
        raw.payloads[t] = []
        raw.log_times[t] = []
    for t in heavy:
        raw.sizes[t] = ([], [])
    reader = NonSeekingReader(io.BytesIO(buf), validate_crcs=validate_crcs)
    try:
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic not in raw.channels:
                raw.channels[channel.topic] = ChannelInfo(
                    channel.id, channel.topic, channel.message_encoding, dict(channel.metadata),
                    schema.name if schema else "", schema.encoding if schema else "", schema.data if schema else b"")
            log_time = int(message.log_time)
            raw.start_ns = log_time if raw.start_ns is None else min(raw.start_ns, log_time)
            raw.end_ns = log_time if raw.end_ns is None else max(raw.end_ns, log_time)
            if channel.topic in topics:
                raw.payloads[channel.topic].append(message.data)
                raw.log_times[channel.topic].append(log_time)
            elif channel.topic in heavy:
                raw.sizes[channel.topic][0].append(log_time)
                raw.sizes[channel.topic][1].append(len(message.data))
                raw.heavy_sample.setdefault(channel.topic, message.data)
    except CRCValidationError as exc:
        raise CorruptLogError(path, f"corrupt chunk: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a cut chunk fails in mcap, zstd or struct alike: stop there
        raw.stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    try:
        for record in NonSeekingReader(io.BytesIO(buf)).iter_metadata():
            if record.name == METADATA_NAME:
                raw.metadata = dict(record.metadata)
                break
    except Exception:  # noqa: BLE001, S110 - metadata is best effort on a damaged file
        pass
    return raw


def lidar_points_from_size(data_bytes: int, frame_idx: int, timestamp_ns: int) -> int | None:
    """The point count of a ``loopgap.PointCloud`` message, from its size alone.

    The message is compact JSON ``{"frame_idx":K,"timestamp_ns":T,"num_points":N,"point_format":
    "xyzi-f32le","data":"<base64 of 16 N bytes>"}`` and base64 takes ``4 ceil(16 N / 3)`` characters, so for
    each possible digit count of N the size fixes N; the digit count must then agree.

    Returns:
        N, or None when no N fits (not the loopgap writer's encoding).
    """
    fixed = len('{"frame_idx":,"timestamp_ns":,"num_points":,"point_format":"xyzi-f32le","data":""}')
    rest = data_bytes - fixed - len(str(frame_idx)) - len(str(timestamp_ns))
    for digits in range(1, 12):
        b64 = rest - digits
        if b64 < 0 or b64 % 4:
            continue
        # 4 ceil(16N/3) = b64  <=>  16N in (3 (b64/4 - 1), 3 b64/4]
        hi = 3 * (b64 // 4)
        n = hi // 16
        if n * 16 > 3 * (b64 // 4 - 1) and len(str(n)) == digits:
            return n
    return None
