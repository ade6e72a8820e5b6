"""Reading episode logs: the data section in file order, whatever options the file's writer used.

mcap's stream reader walks the records as they were written, so schemas and channels come from the data
section (a summary that does not repeat them, has no indexes, or a file without chunks reads like any other),
and a file whose recorder crashed (no summary or footer) yields every record up to the cut: the file is whole
when the read reaches its DataEnd record and truncated (salvaged as far as it goes) otherwise. Messages are
sorted by log time afterwards, where mcap's non-seeking reader in log-time order would sort before yielding
anything (FIELD-NOTES §7).

Memory is bounded by the file, not by what it declares: a chunk may declare at most ``[ingest]
max_chunk_ratio`` times the file's size (and ``max_chunk_uncompressed_mb``) uncompressed, and is decompressed
through a stream that stops one byte past its declared size (:func:`chunk_limit`, :func:`decompress`; ingest's
reader uses them too).
"""

from __future__ import annotations

import dataclasses
import io
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import UnsupportedCompressionError
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from loopgap.config import IngestConfig
from loopgap.errors import LogReadError
from loopgap.logs.contract import METADATA_NAME

MCAP_MAGIC = b"\x89MCAP0\r\n"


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
    """What a scan of a log produced."""

    path: str
    metadata: dict[str, str] | None
    messages: list[RawMessage] = field(default_factory=list)
    truncated: bool = False
    #: Why reading stopped early (the exception text), for a truncated or corrupt file.
    stop_reason: str = ""
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    #: Why the records after the DataEnd record (the summary) could not be read; the data section is whole.
    summary_problem: str = ""


def check_magic(stream: BinaryIO, path: str) -> None:
    """Raise :class:`LogReadError` unless the stream starts with the MCAP magic."""
    head = stream.read(len(MCAP_MAGIC))
    stream.seek(0)
    if head != MCAP_MAGIC:
        what = "empty file" if not head else "not an MCAP file (bad magic bytes)"
        raise LogReadError(path, what)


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


def load(path: str | Path) -> bytes:
    """A log's bytes, once it is known to start with the MCAP magic.

    Raises:
        LogReadError: Cannot be read, empty, or not MCAP.
    """
    path = str(path)
    try:
        with open(path, "rb") as f:
            check_magic(f, path)
            return f.read()
    except OSError as exc:
        raise LogReadError(path, f"cannot read ({exc.strerror})") from None


def parse(buf: bytes, path: str, topics: Iterable[str] | None = None, *, validate_crcs: bool = True,
          limits: IngestConfig | None = None) -> LogContents:
    """Every message of a log held in memory (optionally only some topics), salvaging a truncated file.

    Args:
        buf: The file's bytes (from :func:`load`).
        path: For error messages.
        topics: Keep only these topics' messages (``schemas`` still names every topic's schema).
        validate_crcs: Check chunk and data-section CRCs; a mismatch is an error, not a salvage.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).

    Returns:
        The contents, messages in log-time order; ``truncated`` unless the read reached the DataEnd record.

    Raises:
        LogReadError: A chunk or data-section CRC mismatch, a chunk over the size limit or that does not
            decompress to its declared size, a message before its channel.
    """
    wanted = None if topics is None else set(topics)
    cap = chunk_limit(len(buf), limits)
    out = LogContents(path=path, metadata=None)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    data_end = False

    def take(record: object) -> None:
        if isinstance(record, Message):
            ch = channels.get(record.channel_id)
            if ch is None:
                raise LogReadError(path, f"message on channel {record.channel_id} before its channel record")
            if wanted is None or ch.topic in wanted:
                sc = schemas.get(ch.schema_id)
                out.messages.append(RawMessage(ch.topic, record.log_time, record.data, sc.name if sc else "",
                                               sc.data if sc else b""))
        elif isinstance(record, Channel) and not data_end:
            channels.setdefault(record.id, record)
            sc = schemas.get(record.schema_id)
            out.schemas.setdefault(record.topic, (sc.name, sc.data) if sc else ("", b""))
        elif isinstance(record, Schema) and not data_end:
            schemas.setdefault(record.id, record)
        elif isinstance(record, Metadata) and out.metadata is None and record.name == METADATA_NAME:
            out.metadata = dict(record.metadata)

    try:
        for record in StreamReader(io.BytesIO(buf), emit_chunks=True, validate_crcs=validate_crcs,
                                   record_size_limit=len(buf)).records:
            if isinstance(record, Chunk):
                for inner in breakup_chunk(_unpacked(record, path, cap, validate_crcs)):
                    take(inner)
            elif isinstance(record, DataEnd):
                data_end = True  # the summary repeats schemas and channels; the data section's are the ones
            else:
                take(record)
    except CRCValidationError as exc:
        raise LogReadError(path, f"corrupt chunk: {exc}") from None
    except LogReadError:
        raise
    except Exception as exc:  # noqa: BLE001 - a cut file fails in mcap, struct or the decompressor alike
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if data_end:
            out.summary_problem = f"summary unreadable ({reason})"
        else:
            out.truncated = True
            out.stop_reason = reason
    out.messages.sort(key=lambda m: m.log_time)
    return out


def _unpacked(chunk: Chunk, path: str, cap: int, validate_crcs: bool) -> Chunk:
    """The chunk with its records decompressed (bounded) and checked, for mcap's ``breakup_chunk``."""
    try:
        records = chunk_records(chunk.compression, chunk.data, chunk.uncompressed_size, chunk.uncompressed_crc,
                                cap, validate_crcs=validate_crcs)
    except ChunkProblem as exc:
        raise LogReadError(path, exc.describe()) from None
    return dataclasses.replace(chunk, compression="", data=records, uncompressed_crc=0)


def read_log(path: str | Path, topics: Iterable[str] | None = None, *, validate_crcs: bool = True,
             limits: IngestConfig | None = None) -> LogContents:
    """Read a log's metadata and messages (optionally only some topics), salvaging a truncated file.

    The one reader of ``loopgap validate`` (:func:`load`, then :func:`parse`).

    Args:
        path: The MCAP file.
        topics: Keep only these topics.
        validate_crcs: Check chunk and data-section CRCs; a mismatch is an error, not a salvage.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).

    Returns:
        The contents, messages in log-time order; ``truncated`` is set when the file had to be salvaged.

    Raises:
        LogReadError: Not an MCAP file, or a corrupt chunk (CRC mismatch, bad compression, over the limit).
    """
    path = str(path)
    return parse(load(path), path, topics, validate_crcs=validate_crcs, limits=limits)
