"""File-level validation of episode logs against the contract (``loopgap validate``, in the spirit of
``mcap doctor``).

Checks, per file: the MCAP magic; the footer and the summary's CRC; the data section, read in file order by
the one reader (:func:`loopgap.logs.reader.read_log`: chunk and data-section CRCs checked, schemas and
channels taken from its records), so that a file is whole when that read reaches its DataEnd record and ends
in a footer, whatever options its writer used, and is truncated (checked as far as it can be salvaged)
otherwise; the episode Metadata record; the required topics; known schema names and versions; every message
against its schema (:func:`check_messages`: fields, lengths, NaNs, impossible boxes, unknown classes, by the
contract's table of value checks); strictly increasing frame indices; ``timestamp_ns`` equal to the log time;
and exactly one outcome.

The message-level checks run over all messages of a topic at once: each field's values are concatenated
across the messages and checked in one vectorised pass, then every violation is traced back to the message
(frame) it came from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from loopgap import routes
from loopgap.config import IngestConfig
from loopgap.errors import LogFormatError, LogReadError
from loopgap.logs import contract as c
from loopgap.logs.reader import read_log
from loopgap.logs.walk import NO_SUCH_PATH, walk

#: At most this many problems are reported per (topic, field, kind); the rest are counted.
MAX_REPEATS = 3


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
    route_id: str | None = None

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
        contents = read_log(path, limits=limits)
    except LogReadError as exc:
        report.errors.append(exc.problem)
        return report
    report.truncated = contents.truncated
    report.messages = len(contents.messages)
    if contents.truncated:
        reason = f" ({contents.stop_reason})" if contents.stop_reason else ""
        report.errors.append(f"truncated file: salvaged {len(contents.messages)} messages from complete "
                             f"chunks{reason}")
    if contents.summary_problem:
        report.errors.append(f"{contents.summary_problem}: the summary does not describe the data section, "
                             "which was read instead")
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


_NUMERIC = {"int", "float"}
_SCALAR_TYPES = (int, float, str, bool, type(None))


def _violations(f: c.FieldSpec, values: list[Any]) -> list[tuple[str, np.ndarray]]:
    """Problems of one field's concatenated values, each with the mask of offending values."""
    n = len(values)
    # set(map(type, ...)) runs in C; the per-value scans below only run when something is off.
    types = set(map(type, values))
    if f.dtype in _NUMERIC:
        has_null = type(None) in types
        if has_null:
            nulls = np.fromiter((v is None for v in values), dtype=bool, count=n)
            if not f.nullable:
                return [("null is not allowed", nulls)]
        if not types <= {int, float, type(None)}:
            kinds = np.fromiter((type(v) not in (int, float, type(None)) for v in values), dtype=bool, count=n)
            return [(f"expected {f.dtype} values", kinds)]
        arr = np.array([np.nan if v is None else v for v in values], dtype=np.float64) if has_null \
            else np.asarray(values, dtype=np.float64)
        out: list[tuple[str, np.ndarray]] = []
        if f.dtype == "int" and float in types:
            floats = np.fromiter((type(v) is float for v in values), dtype=bool, count=n)
            return [("expected integers", floats)]
        inf = np.isinf(arr)
        if inf.any():
            out.append(("infinite value", inf))
        check = c.CHECKS.get(f.check)
        if check is not None:
            with np.errstate(invalid="ignore"):
                bad = np.isfinite(arr) & check.violates(arr)
            if bad.any():
                out.append((check.problem, bad))
        return out
    if f.check == "route_id":
        # A string, or the integer index of an older log (loopgap.routes); one message per episode, so a loop.
        bad = np.zeros(n, dtype=bool)
        problem = ""
        for i, v in enumerate(values):
            try:
                routes.route_id(v)
            except routes.RouteIdError as exc:
                bad[i], problem = True, problem or str(exc)
        return [(problem, bad)] if bad.any() else []
    if f.dtype == "str":
        if types != {str}:
            return [("expected strings", np.fromiter((type(v) is not str for v in values), dtype=bool, count=n))]
        allowed = c.ALLOWED.get(f.check)
        if allowed is not None:
            unknown = ~np.isin(np.asarray(values, dtype=object), np.asarray(allowed, dtype=object))
            if unknown.any():
                return [(c.unknown_value(f.check, values[int(np.flatnonzero(unknown)[0])]), unknown)]
        return []
    if types != {bool}:
        return [("expected booleans", np.fromiter((type(v) is not bool for v in values), dtype=bool, count=n))]
    return []


def _frame_of(message: dict[str, Any]) -> int | None:
    raw = message.get("frame_idx")
    return raw if isinstance(raw, int) and not isinstance(raw, bool) else None


def check_messages(spec: c.TopicSpec, messages: Sequence[dict[str, Any]]) -> list[LogFormatError]:
    """All contract violations in a topic's decoded messages (vectorised over the whole topic).

    Args:
        spec: The topic's spec.
        messages: The messages, each a mapping of field name to scalar or list (columns).

    Returns:
        The problems, at most one per (message, field, kind), in message order. Monotonicity across
        messages is checked by the caller.
    """
    problems: list[tuple[int, LogFormatError]] = []
    names = [f.name for f in spec.fields]
    known = set(names)
    columns = spec.columns
    good: list[int] = []
    for i, msg in enumerate(messages):
        frame = _frame_of(msg)
        missing = [name for name in names if name not in msg]
        if missing:
            problems.extend((i, LogFormatError(spec.topic, frame, name, "missing")) for name in missing)
            continue
        bad = False
        for name in sorted(set(msg) - known):
            problems.append((i, LogFormatError(spec.topic, frame, name, "unknown field")))
        length_field, length = "", -1
        for f in columns:
            value = msg[f.name]
            if not isinstance(value, list):
                problems.append((i, LogFormatError(spec.topic, frame, f.name, "expected a list")))
                bad = True
                continue
            if length < 0:
                length_field, length = f.name, len(value)
            elif len(value) != length:
                problems.append((i, LogFormatError(spec.topic, frame, f.name,
                                            f"has {len(value)} values but '{length_field}' has {length}")))
                bad = True
        for f in spec.scalars:
            if not isinstance(msg[f.name], _SCALAR_TYPES):
                problems.append((i, LogFormatError(spec.topic, frame, f.name, "expected a scalar")))
                bad = True
        if not bad:
            good.append(i)

    frames = [_frame_of(messages[i]) for i in good]
    for f in spec.fields:
        if f.column:
            lists = [messages[i][f.name] for i in good]
            lengths = np.fromiter((len(v) for v in lists), dtype=np.int64, count=len(lists))
            values = list(chain.from_iterable(lists))
            owner = np.repeat(np.arange(len(good)), lengths)
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if len(lists) else np.zeros(0, np.int64)
        else:
            values = [messages[i][f.name] for i in good]
            owner = np.arange(len(good))
            starts = owner
        if not values:
            continue
        for text, mask in _violations(f, values):
            hit = np.flatnonzero(mask)
            by_msg, first = np.unique(owner[hit], return_index=True)
            counts = np.bincount(owner[hit], minlength=len(good))
            for m, k in zip(by_msg.tolist(), first.tolist(), strict=True):
                where = ""
                if f.column:
                    idx = int(hit[k] - starts[m])
                    more = int(counts[m]) - 1
                    where = f" at index {idx}" + (f" (and {more} more)" if more else "")
                problems.append((good[m], LogFormatError(spec.topic, frames[m], f.name, f"{text}{where}")))
    problems.sort(key=lambda p: p[0])
    return [p for _, p in problems]


def check_message(spec: c.TopicSpec, message: dict[str, Any]) -> list[LogFormatError]:
    """All contract violations of one decoded message (see :func:`check_messages`)."""
    return check_messages(spec, [message])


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
