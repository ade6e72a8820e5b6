"""Columnar JSON messages to Arrow, checked against the contract without a per-row Python object.

The payloads of one topic are parsed by orjson and each field's per-message lists are concatenated into one
Arrow array with the type the contract's :class:`~loopgap.logs.contract.TopicSpec` gives (one row per
message, list columns for the per-box fields). List columns are then flattened and the per-message scalars repeated with
``list_parent_indices``. The contract's value checks (finite, positive sizes, yaw range, known classes,
equal list lengths, increasing frame indices) run vectorised on the flattened arrays; the first violation is
reported with its topic, frame and field.
"""

from __future__ import annotations

import math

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


def json_schema(spec: TopicSpec, skip: frozenset[str] = frozenset()) -> pa.Schema:
    """The Arrow schema ``pyarrow.json`` parses a topic's messages with (one row per message)."""
    fields = []
    for f in spec.fields:
        if f.name in skip:
            continue
        t = _ARROW[f.dtype]
        fields.append(pa.field(f.name, pa.list_(t) if f.column else t))
    return pa.schema(fields)


def _parse(spec: TopicSpec, payloads: list[bytes], schema: pa.Schema) -> pa.Table:
    """One row per message; list columns built from the concatenated per-message lists.

    orjson turns each message into lists of floats in C; the lists of all messages are concatenated and
    converted to one Arrow array per column. Measured here on one core for the detections of a 400-frame
    episode: 9.9 ms, against 15 ms for ``pyarrow.json`` on the newline-joined messages.
    """
    try:
        msgs = [orjson.loads(p) for p in payloads]
        cols: dict[str, pa.Array] = {}
        offsets: np.ndarray | None = None
        for f in schema:
            t = f.type
            if pa.types.is_list(t):
                flat: list[object] = []
                extend = flat.extend
                lengths = [len(m[f.name]) for m in msgs]
                for m in msgs:
                    extend(m[f.name])
                if offsets is None:
                    offsets = np.zeros(len(msgs) + 1, dtype=np.int32)
                    np.cumsum(lengths, out=offsets[1:])
                    first_lengths = np.asarray(lengths)
                elif not np.array_equal(np.asarray(lengths), first_lengths):
                    i = int(np.flatnonzero(np.asarray(lengths) != first_lengths)[0])
                    first = next(x.name for x in schema if pa.types.is_list(x.type))
                    raise MessageError(spec.topic, msgs[i].get("frame_idx"), f.name,
                                       f"has {lengths[i]} values but {first} has {first_lengths[i]}")
                own = np.zeros(len(msgs) + 1, dtype=np.int32)
                np.cumsum(lengths, out=own[1:])
                cols[f.name] = pa.ListArray.from_arrays(pa.array(own), pa.array(flat, type=t.value_type))
            else:
                cols[f.name] = pa.array([m[f.name] for m in msgs], type=t)
    except MessageError:
        raise
    except (orjson.JSONDecodeError, KeyError, TypeError, AttributeError, pa.ArrowInvalid,
            pa.ArrowTypeError) as exc:
        raise _locate(spec, payloads, f"{type(exc).__name__}: {exc}") from None
    return pa.table(cols, schema=schema)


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


def decode_topic(spec: TopicSpec, payloads: list[bytes], *, skip: frozenset[str] = frozenset()) -> pa.Table:
    """Parse and check a topic's messages.

    Args:
        spec: The topic's contract.
        payloads: The JSON message bytes, in log-time order.
        skip: Fields not to parse (e.g. the LiDAR ``data`` string).

    Returns:
        One row per message; list columns for per-box fields.

    Raises:
        MessageError: A message that does not match its schema (topic, frame, field).
    """
    schema = json_schema(spec, skip)
    if not payloads:
        return schema.empty_table()
    table = _parse(spec, payloads, schema)
    frames = table.column("frame_idx")
    _check_header(spec, table, frames)
    columns = [f for f in spec.fields if f.column and f.name not in skip]
    if columns:
        lengths = pc.list_value_length(table.column(columns[0].name))
        for f in columns[1:]:
            other = pc.list_value_length(table.column(f.name))
            bad = pc.not_equal(other, lengths)
            if pc.any(bad).as_py():
                i = int(pc.index(bad, True).as_py())
                raise MessageError(spec.topic, frames[i].as_py(), f.name,
                                   f"has {other[i].as_py()} values but {columns[0].name} has {lengths[i].as_py()}")
    for f in spec.fields:
        if f.name in skip:
            continue
        col = table.column(f.name)
        if f.column:
            _check_values(spec, f, pc.list_flatten(col), lambda i, c=col: _parent_frame(c, frames, i))
        else:
            _check_values(spec, f, col, lambda i: frames[i].as_py())
    return table


def _parent_frame(col: pa.ChunkedArray, frames: pa.ChunkedArray, flat_index: int) -> int | None:
    parents = pc.list_parent_indices(col)
    return frames[int(parents[flat_index].as_py())].as_py()


def _check_header(spec: TopicSpec, table: pa.Table, frames: pa.ChunkedArray) -> None:
    for name in ("frame_idx", "timestamp_ns"):
        col = table.column(name)
        if col.null_count:
            i = int(pc.index(pc.is_null(col), True).as_py())
            raise MessageError(spec.topic, None, name, f"missing in message {i}")
    f = frames.to_numpy()
    if f.size and f.min() < 0:
        i = int(np.flatnonzero(f < 0)[0])
        raise MessageError(spec.topic, int(f[i]), "frame_idx", "must be >= 0")
    step = np.diff(f)
    bad = (step <= 0) if spec.per_frame else (step < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0]) + 1
        raise MessageError(spec.topic, int(f[i]), "frame_idx",
                           f"must {'increase' if spec.per_frame else 'not decrease'} (previous frame {int(f[i - 1])})")


def _check_values(spec: TopicSpec, f: FieldSpec, values: pa.Array | pa.ChunkedArray, frame_of) -> None:  # noqa: ANN001
    def fail(mask: pa.Array | pa.ChunkedArray, problem: str) -> None:
        if pc.any(mask).as_py():
            i = int(pc.index(mask, True).as_py())
            raise MessageError(spec.topic, frame_of(i), f.name, problem)

    if values.null_count and not f.nullable:
        fail(pc.is_null(values), "null is not allowed" if f.column else "missing or null")
    if f.dtype == "float":
        fail(pc.invert(pc.is_finite(pc.fill_null(values, 0.0))), "not a finite number")
    if f.dtype in ("int", "float"):
        v = pc.fill_null(values, 0)
        if f.check == "positive":
            fail(pc.less_equal(v, 0), "must be > 0")
        elif f.check == "nonneg":
            fail(pc.less(v, 0), "must be >= 0")
        elif f.check == "unit":
            fail(pc.or_(pc.less(v, 0), pc.greater(v, 1)), "must be in [0, 1]")
        elif f.check == "percent":
            fail(pc.or_(pc.less(v, 0), pc.greater(v, 100)), "must be in [0, 100]")
        elif f.check == "angle":
            fail(pc.greater(pc.abs(v), math.pi + 1e-9), "must be in (-pi, pi]")
    allowed = _ALLOWED.get(f.check)
    if allowed is not None:
        unknown = pc.invert(pc.is_in(values, value_set=pa.array(allowed)))
        if pc.any(unknown).as_py():
            i = int(pc.index(unknown, True).as_py())
            raise MessageError(spec.topic, frame_of(i), f.name,
                               f"unknown value {values[i].as_py()!r} (known: {', '.join(allowed)})")


def explode(table: pa.Table, spec: TopicSpec, rename: dict[str, str] | None = None) -> pa.Table:
    """Flatten a per-message table: one row per list element, per-message scalars repeated.

    Args:
        table: As returned by :func:`decode_topic`.
        spec: The topic's contract.
        rename: Output column names for some fields.

    Returns:
        One row per box (or waypoint, or vertex).
    """
    rename = rename or {}
    lists = [n for n in table.schema.names if pa.types.is_list(table.schema.field(n).type)]
    if not lists:
        return table
    parents = pc.list_parent_indices(table.column(lists[0]))
    out = {}
    for name in table.schema.names:
        col = table.column(name)
        out[rename.get(name, name)] = pc.list_flatten(col) if name in lists else pc.take(col, parents)
    return pa.table(out)


def list_lengths(table: pa.Table, column: str) -> np.ndarray:
    """Per-message list lengths of a column, as int64."""
    return pc.list_value_length(table.column(column)).to_numpy(zero_copy_only=False).astype(np.int64)
