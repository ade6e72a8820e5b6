"""Reading episode logs: the seeking reader when the file is whole, salvage when it is truncated.

A file whose recorder crashed has no summary or footer. mcap's seeking reader then fails on the footer, and its
non-seeking reader in log-time order yields nothing, because it sorts before yielding. The recipe here
(FIELD-NOTES §7): try the summary; without one, scan with the non-seeking reader in file order, keep every
message of every complete chunk, stop at the first broken record, and sort by log time ourselves.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Schema
from mcap.stream_reader import CRCValidationError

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


def check_magic(stream: BinaryIO, path: str) -> None:
    """Raise :class:`LogReadError` unless the stream starts with the MCAP magic."""
    head = stream.read(len(MCAP_MAGIC))
    stream.seek(0)
    if head != MCAP_MAGIC:
        what = "empty file" if not head else "not an MCAP file (bad magic bytes)"
        raise LogReadError(path, what)


def _has_summary(stream: BinaryIO) -> bool:
    try:
        summary = SeekingReader(stream).get_summary()
    except (McapError, CRCValidationError, ValueError, EOFError, OSError, MemoryError):
        return False
    finally:
        stream.seek(0)
    return summary is not None and bool(summary.chunk_indexes)


def _schema_of(schema: Schema | None) -> tuple[str, bytes]:
    return ("", b"") if schema is None else (schema.name, schema.data)


def read_log(path: str | Path, topics: Iterable[str] | None = None, *, validate_crcs: bool = True) -> LogContents:
    """Read a log's metadata and messages (optionally only some topics), salvaging a truncated file.

    Args:
        path: The MCAP file.
        topics: Keep only these topics (chunks without them are skipped when the file has a summary).
        validate_crcs: Check chunk CRCs; a mismatch is an error, not a salvage.

    Returns:
        The contents, messages in log-time order; ``truncated`` is set when the file had to be salvaged.

    Raises:
        LogReadError: Not an MCAP file, or a corrupt chunk (CRC mismatch, bad compression).
    """
    path = str(path)
    wanted = None if topics is None else set(topics)
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise LogReadError(path, f"cannot open ({exc.strerror})") from exc
    with stream:
        check_magic(stream, path)
        if _has_summary(stream):
            return _read_whole(stream, path, wanted, validate_crcs)
        return _salvage(stream, path, wanted, validate_crcs)


def _read_whole(stream: BinaryIO, path: str, wanted: set[str] | None, validate_crcs: bool) -> LogContents:
    reader = SeekingReader(stream, validate_crcs=validate_crcs)
    try:
        metadata = _metadata(reader.iter_metadata())
        out = LogContents(path=path, metadata=metadata)
        # File order, then a stable sort: chunks are written in time order, so the sort is nearly free,
        # where mcap's log-time merge pays a heap comparison per message.
        for schema, channel, message in reader.iter_messages(topics=list(wanted) if wanted is not None else None,
                                                             log_time_order=False):
            out.messages.append(_raw(schema, channel, message.log_time, message.data))
        out.messages.sort(key=lambda m: m.log_time)
        summary = reader.get_summary()
        if summary is not None:
            for ch in summary.channels.values():
                out.schemas[ch.topic] = _schema_of(summary.schemas.get(ch.schema_id))
    except CRCValidationError as exc:
        raise LogReadError(path, f"corrupt chunk: {exc}") from exc
    except McapError as exc:
        raise LogReadError(path, f"corrupt file: {type(exc).__name__}: {exc}") from exc
    except Exception as exc:  # zstd/lz4 decompression errors have no common base class
        raise LogReadError(path, f"corrupt chunk: {type(exc).__name__}: {exc}") from exc
    return out


def _salvage(stream: BinaryIO, path: str, wanted: set[str] | None, validate_crcs: bool) -> LogContents:
    out = LogContents(path=path, metadata=None, truncated=True)
    reader = NonSeekingReader(stream, validate_crcs=validate_crcs)
    it: Iterator = reader.iter_messages(log_time_order=False)
    try:
        for schema, channel, message in it:
            out.schemas.setdefault(channel.topic, _schema_of(schema))
            if wanted is None or channel.topic in wanted:
                out.messages.append(_raw(schema, channel, message.log_time, message.data))
    except CRCValidationError as exc:
        raise LogReadError(path, f"corrupt chunk: {exc}") from exc
    except (McapError, EOFError, ValueError, MemoryError) as exc:
        out.stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    except Exception as exc:  # a chunk cut in the middle fails in the decompressor
        out.stop_reason = f"{type(exc).__name__}: {exc}"
    # Metadata is written first, so a truncated file normally still has it; read it with a fresh scan that
    # stops at the first data record.
    stream.seek(0)
    try:
        out.metadata = _metadata(NonSeekingReader(stream).iter_metadata())
    except Exception:  # noqa: BLE001 - metadata is best effort on a damaged file
        out.metadata = None
    out.messages.sort(key=lambda m: m.log_time)
    return out


def _metadata(records: Iterable) -> dict[str, str] | None:
    for record in records:
        if record.name == METADATA_NAME:
            return dict(record.metadata)
    return None


def _raw(schema: Schema | None, channel: Channel, log_time: int, data: bytes) -> RawMessage:
    name, sdata = _schema_of(schema)
    return RawMessage(channel.topic, log_time, data, name, sdata)
