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

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import orjson

from loopgap.config import IngestConfig
from loopgap.errors import LogReadError
from loopgap.logs import contract as c
from loopgap.logs.reader import MCAP_MAGIC, load, parse
from loopgap.logs.validation import check_messages
from loopgap.logs.walk import NO_SUCH_PATH, walk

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


def validate_file(path: str | Path, limits: IngestConfig | None = None) -> FileReport:
    """Validate one log.

    Args:
        path: The MCAP file.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).

    Returns:
        The report; ``report.ok`` is False when the file breaks the contract.
    """
    report = FileReport(path=str(path))
    try:
        buf = load(path)
        contents = parse(buf, str(path), limits=limits)
    except LogReadError as exc:
        report.errors.append(exc.problem)
        return report
    report.truncated = contents.truncated
    report.messages = len(contents.messages)
    if contents.truncated:
        reason = f" ({contents.stop_reason})" if contents.stop_reason else ""
        report.errors.append(f"truncated file: salvaged {len(contents.messages)} messages from complete "
                             f"chunks{reason}")
    footer = read_footer(buf)
    if footer is not None and (problem := summary_crc_problem(buf, *footer)):
        report.errors.append(f"{problem}: the summary does not describe the data section")
    elif contents.summary_problem:
        report.errors.append(f"{contents.summary_problem}: the data section is whole, the summary is damaged")
    if contents.metadata is None:
        report.errors.append(f"missing metadata record '{c.METADATA_NAME}'")
    else:
        try:
            meta = c.EpisodeMeta.from_metadata(contents.metadata)
            report.model, report.route_id = meta.model, meta.route_id
        except (KeyError, ValueError) as exc:
            report.errors.append(f"metadata record '{c.METADATA_NAME}': bad or missing key {exc}")
        try:
            version = c.contract_version_of(contents.metadata)
        except ValueError as exc:
            report.errors.append(f"metadata record '{c.METADATA_NAME}': bad key {exc}")
        else:
            if version != c.CONTRACT_VERSION:
                report.errors.append(f"metadata: unknown contract_version {version} "
                                     f"(supported: {c.CONTRACT_VERSION})")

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


@dataclass(frozen=True)
class Validation:
    """The result of :func:`validate_paths`.

    Attributes:
        files: One report per file found (or named), a path that is not a regular file among them.
        unreadable: One line per directory that could not be listed: its files were not validated.
    """

    files: list[FileReport]
    unreadable: tuple[str, ...] = ()

    @property
    def exit_code(self) -> int:
        """1 when a file has an error; else 3 (a partial result) when a directory could not be read; else 0."""
        if any(not r.ok for r in self.files):
            return 1
        return 3 if self.unreadable else 0


def validate_paths(paths: list[str | Path], limits: IngestConfig | None = None) -> Validation:
    """Validate logs; directories are searched recursively for ``*.mcap`` by ingest's walk.

    A directory that cannot be listed is reported, and an entry that is not a regular file (a named pipe, a
    device) is a failed report saying so, never opened.

    Raises:
        LogReadError: A named path does not exist, or a directory holds no ``*.mcap`` file (and none that
            could not be read).
    """
    found = walk(paths, (".mcap",), done="validated")
    for p, problem in found.refused:
        if problem == NO_SUCH_PATH:
            raise LogReadError(p, problem)
    if found.empty:
        raise LogReadError(found.empty[0], "directory contains no *.mcap files")
    refused = {str(p): FileReport(path=str(p), errors=[problem]) for p, problem in found.refused}
    reports = [validate_file(f, limits) for f in found.files]
    return Validation(sorted([*reports, *refused.values()], key=lambda r: r.path), tuple(found.unreadable))


def validate_files(paths: list[str | Path], limits: IngestConfig | None = None) -> list[FileReport]:
    """The reports of :func:`validate_paths` (without its list of unreadable directories)."""
    return validate_paths(paths, limits).files
