"""File-level validation of episode logs against the contract (``loopgap validate``, in the spirit of
``mcap doctor``).

Checks, per file: the MCAP magic; the footer and the summary's CRC; the data section, read in file order with
mcap's own stream reader (chunk and data-section CRCs checked) and schemas and channels taken from its
records, so that a file is whole when that read reaches the footer, whatever options its writer used, and is
truncated (checked as far as it can be salvaged) otherwise; the episode Metadata record; the required topics;
known schema names and versions; every message against its schema
(:func:`~loopgap.logs.validation.check_message`: fields, lengths, NaNs, impossible boxes, unknown classes);
strictly increasing frame indices; ``timestamp_ns`` equal to the log time; and exactly one outcome.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import orjson
from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from loopgap.errors import LogReadError
from loopgap.logs import contract as c
from loopgap.logs.reader import MCAP_MAGIC, LogContents, RawMessage, check_magic
from loopgap.logs.validation import check_messages

#: At most this many problems are reported per (topic, field, kind); the rest are counted.
MAX_REPEATS = 3

# Footer record (opcode, length, summary start, summary offset start, summary CRC), then the closing magic.
_FOOTER = struct.Struct("<BQQQI")
FOOTER_SIZE = _FOOTER.size + len(MCAP_MAGIC)


def read_footer(buf: bytes | memoryview) -> tuple[int, int] | None:
    """The footer's summary start and summary CRC, or None when the file does not end in an intact footer."""
    n = len(buf)
    if n < len(MCAP_MAGIC) + FOOTER_SIZE or bytes(buf[n - len(MCAP_MAGIC):]) != MCAP_MAGIC:
        return None
    opcode, length, start, _offsets, crc = _FOOTER.unpack_from(buf, n - FOOTER_SIZE)
    if opcode != 0x02 or length != _FOOTER.size - 9 or start > n - FOOTER_SIZE or 0 < start < len(MCAP_MAGIC):
        return None
    return start, crc


def summary_crc_problem(buf: bytes | memoryview, summary_start: int, crc: int) -> str:
    """Why the summary fails its CRC (the spec's summary_crc: summary and footer up to that field), or ''."""
    if not crc:
        return ""
    n = len(buf)
    actual = zlib.crc32(buf[summary_start or n - FOOTER_SIZE:n - len(MCAP_MAGIC) - 4])
    return "" if actual == crc else f"summary CRC mismatch (expected {crc:#010x}, got {actual:#010x})"


@dataclass
class FileReport:
    """The validation result of one file."""

    path: str
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    messages: int = 0
    frames: int = 0
    truncated: bool = False
    model: str | None = None
    route_id: int | None = None

    @property
    def ok(self) -> bool:
        """No errors (warnings allowed)."""
        return not self.errors

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready form."""
        return {"path": self.path, "ok": self.ok, "errors": self.errors, "warnings": self.warnings,
                "messages": self.messages, "frames": self.frames, "truncated": self.truncated,
                "model": self.model, "route_id": self.route_id}


class _Collector:
    """Collapses repeats of the same problem so one bad column does not print a thousand lines."""

    def __init__(self, report: FileReport) -> None:
        self.report = report
        self.counts: dict[tuple[str, str, str], int] = {}

    def add(self, key: tuple[str, str, str], text: str) -> None:
        n = self.counts.get(key, 0) + 1
        self.counts[key] = n
        if n <= MAX_REPEATS:
            self.report.errors.append(text)

    def finish(self) -> None:
        for (topic, fld, kind), n in self.counts.items():
            if n > MAX_REPEATS:
                self.report.errors.append(f"{topic} field '{fld}': {kind} ({n - MAX_REPEATS} more like this)")


def validate_file(path: str | Path) -> FileReport:
    """Validate one log.

    Args:
        path: The MCAP file.

    Returns:
        The report; ``report.ok`` is False when the file breaks the contract.
    """
    report = FileReport(path=str(path))
    try:
        contents = _read(str(path))
    except LogReadError as exc:
        report.errors.append(exc.problem)
        return report
    report.truncated = contents.truncated
    report.messages = len(contents.messages)
    if contents.truncated:
        reason = f" ({contents.stop_reason})" if contents.stop_reason else ""
        report.errors.append(f"truncated file: salvaged {len(contents.messages)} messages from complete "
                             f"chunks{reason}")
    footer = read_footer(contents.buf)
    if footer is not None and (problem := summary_crc_problem(contents.buf, *footer)):
        report.errors.append(f"{problem}: the summary does not describe the data section")
    if contents.metadata is None:
        report.errors.append(f"missing metadata record '{c.METADATA_NAME}'")
    else:
        try:
            meta = c.EpisodeMeta.from_metadata(contents.metadata)
            report.model, report.route_id = meta.model, meta.route_id
            if not meta.hz > 0:
                report.errors.append(f"metadata: hz must be > 0, got {meta.hz}")
        except (KeyError, ValueError) as exc:
            report.errors.append(f"metadata record '{c.METADATA_NAME}': bad or missing key {exc}")
        version = contents.metadata.get("contract_version")
        if version is not None and version != str(c.CONTRACT_VERSION):
            report.errors.append(f"metadata: unknown contract_version {version!r} (supported: {c.CONTRACT_VERSION})")

    present = set(contents.schemas) | {m.topic for m in contents.messages}
    for topic in c.REQUIRED_TOPICS:
        if topic == c.OUTCOME.topic:
            continue  # reported below as "missing outcome", the more useful wording
        if topic not in present or not any(m.topic == topic for m in contents.messages):
            report.errors.append(f"missing required topic {topic}")
    for topic in (c.TRACKS.topic, c.WAYPOINTS.topic, c.WAYPOINTS_GT.topic):
        if topic not in present:
            report.warnings.append(f"optional topic {topic} is absent (ADE/FDE or tracks will be unavailable)")

    collector = _Collector(report)
    last_frame: dict[str, int] = {}
    frames: set[int] = set()
    outcomes = 0
    checked_schema: set[str] = set()
    bad_schema: set[str] = set()
    decoded_by_topic: dict[str, list[dict]] = {}
    for msg in contents.messages:
        spec = c.TOPICS_BY_NAME.get(msg.topic)
        if spec is None:
            continue  # foreign topics (e.g. Foxglove scenes) are allowed alongside the contract
        if msg.topic not in checked_schema:
            checked_schema.add(msg.topic)
            problem = _schema_problem(spec, msg.schema_name, msg.schema_data)
            if problem:
                report.errors.append(problem)
                bad_schema.add(msg.topic)
        if msg.topic in bad_schema:
            continue  # messages of an unknown schema version cannot be held to this version's rules
        try:
            decoded = orjson.loads(msg.data)
        except orjson.JSONDecodeError as exc:
            collector.add((msg.topic, "-", "invalid JSON"),
                          f"{msg.topic}: invalid JSON at log_time {msg.log_time}: {exc}")
            continue
        if not isinstance(decoded, dict):
            collector.add((msg.topic, "-", "not an object"), f"{msg.topic}: message is not a JSON object")
            continue
        decoded_by_topic.setdefault(msg.topic, []).append(decoded)
        frame = decoded.get("frame_idx")
        if not isinstance(frame, int):
            continue
        if decoded.get("timestamp_ns") != msg.log_time:
            collector.add((msg.topic, "timestamp_ns", "mismatch"),
                          f"{msg.topic} frame {frame} field 'timestamp_ns': {decoded.get('timestamp_ns')} differs "
                          f"from the MCAP log_time {msg.log_time}")
        prev = last_frame.get(msg.topic)
        if spec.per_frame and prev is not None and frame <= prev:
            collector.add((msg.topic, "frame_idx", "non-monotonic"),
                          f"{msg.topic} frame {frame} field 'frame_idx': non-monotonic frame index (after {prev})")
        last_frame[msg.topic] = frame
        if msg.topic == c.EGO_STATE.topic:
            frames.add(frame)
        if msg.topic == c.OUTCOME.topic:
            outcomes += 1
    for topic, decoded_messages in decoded_by_topic.items():
        for p in check_messages(c.TOPICS_BY_NAME[topic], decoded_messages):
            collector.add((p.topic, p.field, p.problem.split(" at index")[0]), str(p))
    collector.finish()
    report.frames = len(frames)
    if outcomes == 0:
        report.errors.append(f"missing outcome: no message on {c.OUTCOME.topic}")
    elif outcomes > 1:
        report.errors.append(f"{c.OUTCOME.topic}: {outcomes} outcomes, expected exactly one")
    return report


@dataclass
class _Contents(LogContents):
    buf: bytes = b""


def _read(path: str) -> _Contents:
    """Every message in file order, then sorted by log time; ``truncated`` unless the footer is reached.

    mcap's stream reader takes schemas and channels from the data section, so a summary that does not repeat
    them (or has no indexes, or no chunks at all) reads like any other.
    """
    try:
        with open(path, "rb") as f:
            check_magic(f, path)
            buf = f.read()
    except OSError as exc:
        raise LogReadError(path, f"cannot read ({exc.strerror})") from None
    out = _Contents(path=path, metadata=None, buf=buf)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    data_end = False
    try:
        for record in StreamReader(io.BytesIO(buf), validate_crcs=True, record_size_limit=len(buf)).records:
            if isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    raise LogReadError(path, f"message on channel {record.channel_id} before its channel record")
                sc = schemas.get(ch.schema_id)
                out.messages.append(RawMessage(ch.topic, record.log_time, record.data, sc.name if sc else "",
                                               sc.data if sc else b""))
            elif isinstance(record, Channel) and not data_end:
                channels.setdefault(record.id, record)
                sc = schemas.get(record.schema_id)
                out.schemas.setdefault(record.topic, (sc.name, sc.data) if sc else ("", b""))
            elif isinstance(record, Schema) and not data_end:
                schemas.setdefault(record.id, record)
            elif isinstance(record, Metadata) and out.metadata is None and record.name == c.METADATA_NAME:
                out.metadata = dict(record.metadata)
            elif isinstance(record, DataEnd):
                data_end = True  # the summary repeats schemas and channels; the data section's are the ones
    except CRCValidationError as exc:
        raise LogReadError(path, f"corrupt chunk: {exc}") from None
    except LogReadError:
        raise
    except Exception as exc:  # noqa: BLE001 - a cut file fails in mcap, struct or the decompressor alike
        out.truncated = True
        out.stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    out.messages.sort(key=lambda m: m.log_time)
    return out


def _schema_problem(spec: c.TopicSpec, name: str, data: bytes) -> str:
    if name != spec.schema_name:
        return f"{spec.topic} schema: expected '{spec.schema_name}', got '{name}'"
    try:
        doc = orjson.loads(data)
    except orjson.JSONDecodeError:
        return f"{spec.topic} schema '{name}': not valid JSON"
    version = doc.get("version") if isinstance(doc, dict) else None
    if version not in c.SCHEMA_VERSIONS[spec.schema_name]:
        supported = ", ".join(map(str, c.SCHEMA_VERSIONS[spec.schema_name]))
        return f"{spec.topic} schema '{name}': unknown schema version {version!r} (supported: {supported})"
    return ""


def validate_files(paths: list[str | Path]) -> list[FileReport]:
    """Validate several logs; directories are searched recursively for ``*.mcap``.

    Raises:
        LogReadError: A named path does not exist, or a directory holds no ``*.mcap`` file.
    """
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.mcap"))
            if not found:
                raise LogReadError(p, "directory contains no *.mcap files")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise LogReadError(p, "no such file or directory")
    return [validate_file(f) for f in files]
