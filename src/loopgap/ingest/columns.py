"""Columnar JSON messages to Arrow, checked against the contract without a per-row Python object.

The payloads of one topic are parsed by orjson; each per-box field's lists (gathered with
``operator.itemgetter``, in C) become one Arrow list array, whose flat values and offsets give the result
directly: one row per box, with the message's ``frame_idx`` and ``timestamp_ns`` repeated. Measured here on
one core for the detections of a 400-frame episode (12 000 boxes): orjson 5.3 ms, this decode with its checks
about 11 ms in all; ``pyarrow.json`` on the newline-joined messages 15 ms.

The contract's value checks (finite, positive sizes, yaw range, known classes, equal list lengths,
increasing frame indices) run vectorised on the flat arrays; the first violation is reported with its topic,
frame and field. A message that does not even parse into the expected types is located the slow way, with
:func:`loopgap.logs.validation.check_message` (only on that error path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import itemgetter

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc

from loopgap.logs.contract import CLASSES, EVENT_TYPES, STATUSES, FieldSpec, TopicSpec
from loopgap.logs.validation import check_message

_ARROW = {"int": pa.int64(), "float": pa.float64(), "str": pa.string(), "bool": pa.bool_()}
_ALLOWED = {"class": CLASSES, "event": EVENT_TYPES, "status": STATUSES}


class MessageError(Exception):
    """A message does not match its schema: topic, frame and field are known."""

    def __init__(self, topic: str, frame_idx: int | None, field: str, problem: str) -> None:
        self.topic, self.frame_idx, self.field, self.problem = topic, frame_idx, field, problem
        frame = f" frame {frame_idx}" if frame_idx is not None else ""
        super().__init__(f"{topic}{frame} field '{field}': {problem}")


@dataclass(frozen=True)
class Decoded:
    """A topic's messages, decoded and checked.

    Attributes:
        messages: The per-message scalar fields, one row per message.
        flat: The per-box fields, one row per box, with ``frame_idx`` and ``timestamp_ns`` repeated; None for a
            topic without list fields.
        lengths: (M,) boxes per message.
    """

    messages: pa.Table
    flat: pa.Table | None
    lengths: np.ndarray

    @property
    def num_messages(self) -> int:
        """Messages decoded."""
        return self.messages.num_rows

    @property
    def frames(self) -> np.ndarray:
        """(M,) frame index of each message."""
        return self.messages.column("frame_idx").to_numpy()

    def up_to_frame(self, last: int) -> Decoded:
        """Only the messages of frames <= ``last``."""
        keep = self.frames <= last
        if keep.all():
            return self
        n_keep = int(keep.sum())  # frames increase, so the kept messages are a prefix
        boxes = int(self.lengths[:n_keep].sum())
        return Decoded(self.messages.slice(0, n_keep), None if self.flat is None else self.flat.slice(0, boxes),
                       self.lengths[:n_keep])


def _empty(spec: TopicSpec, skip: frozenset[str]) -> Decoded:
    scal = [f for f in spec.fields if not f.column and f.name not in skip]
    cols = [f for f in spec.fields if f.column and f.name not in skip]
    messages = pa.schema([pa.field(f.name, _ARROW[f.dtype]) for f in scal]).empty_table()
    flat = None
    if cols:
        flat = pa.schema([pa.field("frame_idx", pa.int64()), pa.field("timestamp_ns", pa.int64())]
                         + [pa.field(f.name, _ARROW[f.dtype]) for f in cols]).empty_table()
    return Decoded(messages, flat, np.zeros(0, dtype=np.int64))


def _locate(spec: TopicSpec, payloads: list[bytes], arrow_problem: str) -> MessageError:
    """Find the first bad message the slow way; only on the error path, so a loop over messages is fine."""
    for data in payloads:
        try:
            msg = orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            return MessageError(spec.topic, None, "-", f"not valid JSON ({exc})")
        if not isinstance(msg, dict):
            return MessageError(spec.topic, None, "-", "message is not a JSON object")
        problems = check_message(spec, msg)
        if problems:
            p = problems[0]
            return MessageError(p.topic, p.frame_idx, p.field, p.problem)
    first = arrow_problem.splitlines()[0] if arrow_problem else "does not parse"
    return MessageError(spec.topic, None, "-", first)


def _column(f: FieldSpec, msgs: list[dict]) -> tuple[pa.Array, np.ndarray]:
    """One per-box field of every message: its values, flat, and the (M + 1,) list offsets."""
    lists = pa.array(list(map(itemgetter(f.name), msgs)), type=pa.list_(_ARROW[f.dtype]))
    if lists.null_count:
        raise TypeError(f"{f.name}: null instead of a list")
    return lists.flatten(), lists.offsets.to_numpy()


def decode_topic(spec: TopicSpec, payloads: list[bytes], *, skip: frozenset[str] = frozenset()) -> Decoded:
    """Parse and check a topic's messages.

    Args:
        spec: The topic's contract.
        payloads: The JSON message bytes, in log-time order.
        skip: Fields not to parse (e.g. the LiDAR ``data`` string).

    Returns:
        The messages' scalars and their boxes, flat.

    Raises:
        MessageError: A message that does not match its schema (topic, frame, field).
    """
    if not payloads:
        return _empty(spec, skip)
    scal = [f for f in spec.fields if not f.column and f.name not in skip]
    cols = [f for f in spec.fields if f.column and f.name not in skip]
    n = len(payloads)
    try:
        msgs = list(map(orjson.loads, payloads))
        scalars = {f.name: pa.array(list(map(itemgetter(f.name), msgs)), type=_ARROW[f.dtype]) for f in scal}
        lengths = np.zeros(n, dtype=np.int64)
        flat_cols: dict[str, np.ndarray | pa.Array] = {}
        first_offsets = None
        for f in cols:
            values, offsets = _column(f, msgs)
            if first_offsets is None:
                first_offsets = offsets
                lengths = np.diff(offsets).astype(np.int64)
            elif not np.array_equal(offsets, first_offsets):
                other = np.diff(offsets)
                i = int(np.flatnonzero(other != lengths)[0])
                raise MessageError(spec.topic, msgs[i].get("frame_idx"), f.name,
                                   f"has {other[i]} values but {cols[0].name} has {lengths[i]}")
            flat_cols[f.name] = values
    except MessageError:
        raise
    except (orjson.JSONDecodeError, KeyError, TypeError, AttributeError, ValueError, pa.ArrowInvalid,
            pa.ArrowTypeError) as exc:
        raise _locate(spec, payloads, f"{type(exc).__name__}: {exc}") from None
    messages = pa.table(scalars)
    frames = messages.column("frame_idx").to_numpy()
    _check_header(spec, messages, frames)
    for f in scal:
        _check_values(spec, f, scalars[f.name], lambda i: int(frames[i]))
    flat = None
    if cols:
        starts = np.cumsum(lengths) - lengths

        def frame_of(i: int) -> int:
            return int(frames[np.searchsorted(starts, i, side="right") - 1])

        for f in cols:
            _check_values(spec, f, flat_cols[f.name], frame_of)
        flat = pa.table({"frame_idx": np.repeat(frames, lengths),
                         "timestamp_ns": np.repeat(messages.column("timestamp_ns").to_numpy(), lengths),
                         **flat_cols})
    return Decoded(messages, flat, lengths)


def _check_header(spec: TopicSpec, table: pa.Table, frames: np.ndarray) -> None:
    for name in ("frame_idx", "timestamp_ns"):
        col = table.column(name)
        if col.null_count:
            i = int(pc.index(pc.is_null(col), True).as_py())
            raise MessageError(spec.topic, None, name, f"missing in message {i}")
    if frames.size and frames.min() < 0:
        i = int(np.flatnonzero(frames < 0)[0])
        raise MessageError(spec.topic, int(frames[i]), "frame_idx", "must be >= 0")
    step = np.diff(frames)
    bad = (step <= 0) if spec.per_frame else (step < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0]) + 1
        raise MessageError(spec.topic, int(frames[i]), "frame_idx",
                           f"must {'increase' if spec.per_frame else 'not decrease'} "
                           f"(previous frame {int(frames[i - 1])})")


def _check_values(spec: TopicSpec, f: FieldSpec, values: np.ndarray | pa.Array, frame_of) -> None:  # noqa: ANN001
    def fail(mask: np.ndarray, problem: str) -> None:
        if mask.any():
            raise MessageError(spec.topic, frame_of(int(np.flatnonzero(mask)[0])), f.name, problem)

    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if isinstance(values, pa.Array):
        if values.null_count and not f.nullable:
            fail(values.is_null().to_numpy(zero_copy_only=False), "null is not allowed" if f.column
                 else "missing or null")
        if f.dtype in ("int", "float"):
            values = values.to_numpy(zero_copy_only=False)  # nulls become NaN (floats) and are skipped below
        else:
            allowed = _ALLOWED.get(f.check)
            if allowed is not None and len(values):
                seen = pc.unique(values).to_pylist()
                unknown = [v for v in seen if v not in allowed]
                if unknown:
                    mask = pc.equal(values, pa.scalar(unknown[0])).to_numpy(zero_copy_only=False)
                    fail(mask, f"unknown value {unknown[0]!r} (known: {', '.join(allowed)})")
            return
    v = np.asarray(values, dtype=np.float64)
    if f.dtype == "float":
        fail(np.isinf(v), "not a finite number")
    ok = ~np.isnan(v)
    if f.check == "positive":
        fail(ok & (v <= 0), "must be > 0")
    elif f.check == "nonneg":
        fail(ok & (v < 0), "must be >= 0")
    elif f.check == "unit":
        fail(ok & ((v < 0) | (v > 1)), "must be in [0, 1]")
    elif f.check == "percent":
        fail(ok & ((v < 0) | (v > 100)), "must be in [0, 100]")
    elif f.check == "angle":
        fail(ok & (np.abs(v) > math.pi + 1e-9), "must be in (-pi, pi]")
