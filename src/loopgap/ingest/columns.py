"""Columnar JSON messages to Arrow, checked against the contract without a per-row Python object.

Topics with numeric per-box lists (the box topics, waypoints, the route) are parsed by simdjson, one message
at a time, and each numeric list is copied out as raw doubles or int64s (``Array.as_buffer``), so no Python
float is ever made for a box value; the buffers of a field are joined and viewed as one numpy column. Only
the string lists (``class``) and the per-message scalars become Python objects: creating a Python float per
box value is most of what a general JSON parser costs here.

Anything unusual sends the topic down the orjson paths, so results and errors stay exactly theirs: a key
missing, extra or repeated, a value of another type, a nested list, lists of unequal length, a null
anywhere but inside a float list (a JSON ``null`` there becomes NaN, then a null again: JSON has no NaN,
so no value is lost).
Those paths: orjson parses 32 messages at a time and each batch becomes an Arrow struct array in one
pyarrow call; failing that, one pyarrow conversion per field locates the first bad message and field
(``_by_field``). Topics of scalars only (ego state, events, outcome) take the struct path directly.
The timings behind these choices, and the readers tried and not kept, are in docs/ingest.md (Performance).

The contract's value checks (finite, positive sizes, yaw range, known classes, equal list lengths,
increasing frame indices) run vectorised on the flat arrays; the first violation is reported with its topic,
frame and field. A message that does not even parse into the expected types is located the slow way, with
:func:`loopgap.logs.validate.check_message` (only on that error path). Both apply the contract's one table of
value checks (:data:`loopgap.logs.contract.CHECKS`, :data:`~loopgap.logs.contract.ALLOWED`).
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import simdjson

from loopgap.errors import LogFormatError
from loopgap.logs.contract import ALLOWED, CHECKS, FieldSpec, TopicSpec, unknown_value
from loopgap.logs.validate import check_message

_ARROW = {"int": pa.int64(), "float": pa.float64(), "str": pa.string(), "bool": pa.bool_()}
_NAN = float("nan")
#: simdjson buffer type and numpy dtype of each numeric field type.
_BUFFER = {"int": ("i", np.int64), "float": ("d", np.float64)}


#: Messages parsed and converted at a time (best of 8-128 on the bench logs).
_BATCH = 32
_Parsed = tuple[dict[str, pa.Array], dict[str, 'np.ndarray | pa.Array'], np.ndarray]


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


def _locate(spec: TopicSpec, payloads: list[bytes], arrow_problem: str) -> LogFormatError:
    """Find the first bad message the slow way; only on the error path, so a loop over messages is fine."""
    for data in payloads:
        try:
            msg = orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            return LogFormatError(spec.topic, None, "-", f"not valid JSON ({exc})")
        if not isinstance(msg, dict):
            return LogFormatError(spec.topic, None, "-", "message is not a JSON object")
        problems = check_message(spec, msg)
        if problems:
            return problems[0]
    first = arrow_problem.splitlines()[0] if arrow_problem else "does not parse"
    return LogFormatError(spec.topic, None, "-", first)


def _column(f: FieldSpec, msgs: list[dict]) -> tuple[pa.Array, np.ndarray]:
    """One per-box field of every message: its values, flat, and the (M + 1,) list offsets."""
    lists = pa.array(list(map(itemgetter(f.name), msgs)), type=pa.list_(_ARROW[f.dtype]))
    if lists.null_count:
        raise TypeError(f"{f.name}: null instead of a list")
    return lists.flatten(), lists.offsets.to_numpy()


def _struct_type(scal: list[FieldSpec], cols: list[FieldSpec]) -> pa.StructType:
    return pa.struct([pa.field(f.name, pa.list_(_ARROW[f.dtype]) if f.column else _ARROW[f.dtype])
                      for f in (*scal, *cols)])


#: Python types pyarrow turns into a field's type although JSON says otherwise: it truncates 2.5 to an int64
#: 2 and reads ``true`` as 1.0, where the contract wants an integer, or a number that is not a boolean.
_LAX = {"int": (float, bool), "float": (bool,)}


def _exact_numbers(spec: TopicSpec, payloads: list[bytes], msgs: list, fields: list[FieldSpec]) -> None:
    """Refuse a numeric value of a type pyarrow would convert without a word (see :data:`_LAX`).

    A set of the values' types is built in C, so this costs about 40 ns per value, on the orjson paths only.
    A value that cannot be looked at here (a key missing, a list that is not one) is left to the conversion,
    which fails on it.

    Raises:
        LogFormatError: The first bad message, located by the contract's own check.
    """
    for f in fields:
        lax = _LAX.get(f.dtype)
        if lax is None:
            continue
        try:
            values = map(itemgetter(f.name), msgs)
            types = set(map(type, chain.from_iterable(values) if f.column else values))
        except (KeyError, TypeError):
            continue
        if not types.isdisjoint(lax):
            raise _locate(spec, payloads, f"{f.name}: expected {f.dtype} values")


def _by_struct(spec: TopicSpec, payloads: list[bytes], scal: list[FieldSpec], cols: list[FieldSpec]) -> _Parsed | None:
    """Every field of every message in one pyarrow struct conversion per batch of messages.

    Parsing and converting :data:`_BATCH` messages at a time keeps the parsed objects in cache (faster than
    parsing the whole topic first). A struct conversion cannot tell a missing key from a null,
    nor say which field broke; so anything but a clean result (a conversion error, a null list or scalar,
    unequal list lengths) returns None and the topic is decoded field by field by :func:`_by_field`, which
    gives the exact error.

    Raises:
        orjson.JSONDecodeError: A payload is not JSON.
    """
    st = _struct_type(scal, cols)
    fields = [*scal, *cols]
    loads = orjson.loads
    parts = []
    for i in range(0, len(payloads), _BATCH):
        msgs = list(map(loads, payloads[i:i + _BATCH]))
        _exact_numbers(spec, payloads, msgs, fields)
        try:
            parts.append(pa.array(msgs, type=st))
        except (TypeError, ValueError, OverflowError, pa.ArrowException):
            return None
        del msgs  # freed while still in cache, not after the next batch is parsed (5 % of the topic's time)
    arr = parts[0] if len(parts) == 1 else pa.concat_arrays(parts)
    if arr.null_count:
        return None
    n_scal = len(scal)
    children = [arr.field(i) for i in range(arr.type.num_fields)]
    if any(ch.null_count for ch in children):
        return None
    scalars = {f.name: ch for f, ch in zip(scal, children[:n_scal], strict=True)}
    lengths = np.zeros(len(payloads), dtype=np.int64)
    flat_cols: dict[str, np.ndarray | pa.Array] = {}
    first_offsets = None
    for f, lists in zip(cols, children[n_scal:], strict=True):
        offsets = lists.offsets.to_numpy()
        if first_offsets is None:
            first_offsets = offsets
            lengths = np.diff(offsets).astype(np.int64)
        elif not np.array_equal(offsets, first_offsets):
            return None
        flat_cols[f.name] = lists.flatten()
    return scalars, flat_cols, lengths


class _Unusual(Exception):
    """The simdjson path met something it leaves to the orjson paths."""


def _no_booleans(values: list) -> list:
    """``values``, unless one is a boolean, which the orjson paths refuse in a number list.

    Raises:
        _Unusual: A boolean (``array("d")``, like pyarrow, would read it as 1.0 or 0.0).
    """
    if bool in set(map(type, values)):
        raise _Unusual
    return values


def _floats_with_nulls(values: list) -> bytes:
    """A float list's values as doubles, NaN for each null.

    ``array("d")`` converts as pyarrow does (bools and ints to floats; a string, list or object raises
    TypeError) at a fraction of ``pa.array``'s cost per message, which counts: detections carry nulls in half
    the simulator's messages.
    """
    return array("d", [_NAN if v is None else v for v in values]).tobytes()


def _by_simdjson(payloads: list[bytes], scal: list[FieldSpec], cols: list[FieldSpec], n_keys: int) -> _Parsed | None:
    """Numeric lists copied straight from the parsed JSON into buffers; None for anything unusual.

    A boolean where a number belongs, or a fraction where an integer does, is unusual: the orjson paths
    refuse it (:func:`_exact_numbers`).

    The per-message work is a handful of C calls: parse, then for each list its length and one buffer
    copy. A float list holding a null cannot be copied; it is read through a list
    (:func:`_floats_with_nulls`, null -> NaN -> null). One deliberate difference from the orjson paths: an
    integer in a float list that a double cannot hold exactly (past 2^53) is read as the nearest double, as
    JSON readers do, where pyarrow refuses it.

    ``n_keys`` is the number of fields the contract gives the message: a message with more keys (an extra
    field, or a key given twice, where simdjson would read the first and orjson the last) is unusual too.
    """
    # ``as_buffer`` flattens nested lists and ``len`` counts only the top level, so neither sees [[1.0], [2.0]].
    # A message whose lists are all flat holds exactly one "[" per list field; any other count (a nested
    # list, an extra list field, a "[" inside a string) sends the topic to the orjson paths, which decide.
    # Counting costs about 2 ms per 400-frame episode; a numpy count over the joined topic cost 5 ms, most of
    # it allocating the joined bytes and the mask.
    num = [f for f in cols if f.dtype in _BUFFER]
    strs = [f for f in cols if f.dtype not in _BUFFER]
    parse = simdjson.Parser().parse
    scal_vals: list[list] = [[] for _ in scal]
    bufs: list[list] = [[] for _ in num]
    str_vals: list[list] = [[] for _ in strs]
    with_nulls = [False] * len(num)
    # Bound methods and names, so the loop body is only the calls into simdjson.
    scal_get = [(vals.append, f.name) for vals, f in zip(scal_vals, scal, strict=True)]
    num_get = [(chunks.append, f.name, _BUFFER[f.dtype][0], k, f.nullable and f.dtype == "float")
               for k, (chunks, f) in enumerate(zip(bufs, num, strict=True))]
    # A failed buffer copy costs 4 us (simdjson raises); a float list that may hold nulls is converted
    # through a list when its message holds a null at all.
    may_be_null = any(nullable for *_, nullable in num_get)
    str_get = [(vals.extend, f.name) for vals, f in zip(str_vals, strs, strict=True)]
    lengths_list: list[int] = []
    add_length = lengths_list.append
    first = num[0].name
    n_lists = len(cols)
    # simdjson's element type is a union; anything but an object of arrays raises and takes the orjson path.
    doc: Any = None
    arr: Any = None
    try:
        for data in payloads:
            if data.count(b"[") != n_lists:
                raise _Unusual
            doc = parse(data)
            if len(doc) != n_keys:
                raise _Unusual
            for add, name in scal_get:
                add(doc[name])
            n = len(doc[first])
            add_length(n)
            nulls_here = may_be_null and b"null" in data
            for add, name, kind, k, nullable in num_get:
                arr = doc[name]
                if len(arr) != n:
                    raise _Unusual
                if nullable and nulls_here:
                    add(_floats_with_nulls(_no_booleans(arr.as_list())))
                    with_nulls[k] = True
                    continue
                try:
                    add(arr.as_buffer(of_type=kind))
                except (TypeError, ValueError):
                    if kind != "d":
                        raise _Unusual from None
                    add(_floats_with_nulls(_no_booleans(arr.as_list())))  # an int past int64, or a null
                    with_nulls[k] = True
            for add, name in str_get:
                values = doc[name].as_list()
                if len(values) != n:
                    raise _Unusual
                add(values)
            doc = arr = None  # the parser is reused only once nothing refers to its last document
    except (_Unusual, KeyError, IndexError, TypeError, ValueError, OverflowError, AttributeError, RuntimeError,
            pa.ArrowException):
        return None
    finally:
        doc = arr = None
    lengths = np.array(lengths_list, dtype=np.int64)
    try:
        for f, vals in zip(scal, scal_vals, strict=True):
            if f.dtype in _LAX and not set(map(type, vals)).isdisjoint(_LAX[f.dtype]):
                return None
        scalars = {f.name: pa.array(vals, type=_ARROW[f.dtype]) for f, vals in zip(scal, scal_vals, strict=True)}
        flat: dict[str, np.ndarray | pa.Array] = {}
        for f, chunks, nulls in zip(num, bufs, with_nulls, strict=True):
            values = np.frombuffer(b"".join(chunks), dtype=_BUFFER[f.dtype][1])
            # JSON has no NaN literal, so every NaN here was a null.
            flat[f.name] = pa.array(values, mask=np.isnan(values)) if nulls else values
        for f, vals in zip(strs, str_vals, strict=True):
            flat[f.name] = pa.array(vals, type=_ARROW[f.dtype])
        flat = {f.name: flat[f.name] for f in cols}  # the contract's column order
    except (TypeError, ValueError, OverflowError, pa.ArrowException):
        return None
    if any(a.null_count for a in scalars.values()):
        return None
    return scalars, flat, lengths


def _by_field(spec: TopicSpec, payloads: list[bytes], msgs: list, scal: list[FieldSpec],
              cols: list[FieldSpec]) -> _Parsed:
    """One pyarrow conversion per field; locates the first bad message and field."""
    _exact_numbers(spec, payloads, msgs, [*scal, *cols])
    n = len(payloads)
    try:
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
                raise LogFormatError(spec.topic, msgs[i].get("frame_idx"), f.name,
                                   f"has {other[i]} values but {cols[0].name} has {lengths[i]}")
            flat_cols[f.name] = values
    except LogFormatError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError, pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise _locate(spec, payloads, f"{type(exc).__name__}: {exc}") from None
    return scalars, flat_cols, lengths


def decode_topic(spec: TopicSpec, payloads: list[bytes], *, skip: frozenset[str] = frozenset()) -> Decoded:
    """Parse and check a topic's messages.

    Args:
        spec: The topic's contract.
        payloads: The JSON message bytes, in log-time order.
        skip: Fields not to parse (e.g. the LiDAR ``data`` string).

    Returns:
        The messages' scalars and their boxes, flat.

    Raises:
        LogFormatError: A message that does not match its schema (topic, frame, field).
    """
    if not payloads:
        return _empty(spec, skip)
    scal = [f for f in spec.fields if not f.column and f.name not in skip]
    cols = [f for f in spec.fields if f.column and f.name not in skip]
    try:
        parsed = None
        if any(f.dtype in _BUFFER for f in cols):
            parsed = _by_simdjson(payloads, scal, cols, len(spec.fields))
        if parsed is None:
            parsed = _by_struct(spec, payloads, scal, cols)
        if parsed is None:
            parsed = _by_field(spec, payloads, list(map(orjson.loads, payloads)), scal, cols)
    except orjson.JSONDecodeError as exc:
        raise _locate(spec, payloads, f"{type(exc).__name__}: {exc}") from None
    scalars, flat_cols, lengths = parsed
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
            raise LogFormatError(spec.topic, None, name, f"missing in message {i}")
    if frames.size and frames.min() < 0:
        i = int(np.flatnonzero(frames < 0)[0])
        raise LogFormatError(spec.topic, int(frames[i]), "frame_idx", "must be >= 0")
    step = np.diff(frames)
    bad = (step <= 0) if spec.per_frame else (step < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0]) + 1
        raise LogFormatError(spec.topic, int(frames[i]), "frame_idx",
                           f"must {'increase' if spec.per_frame else 'not decrease'} "
                           f"(previous frame {int(frames[i - 1])})")


def _check_values(spec: TopicSpec, f: FieldSpec, values: np.ndarray | pa.Array, frame_of) -> None:  # noqa: ANN001
    def fail(mask: np.ndarray, problem: str) -> None:
        if mask.any():
            raise LogFormatError(spec.topic, frame_of(int(np.flatnonzero(mask)[0])), f.name, problem)

    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if isinstance(values, pa.Array):
        if values.null_count and not f.nullable:
            fail(values.is_null().to_numpy(zero_copy_only=False), "null is not allowed" if f.column
                 else "missing or null")
        if f.dtype in ("int", "float"):
            values = values.to_numpy(zero_copy_only=False)  # nulls become NaN (floats) and are skipped below
        else:
            allowed = ALLOWED.get(f.check)
            if allowed is not None and len(values):
                seen = pc.unique(values).to_pylist()
                unknown = [v for v in seen if v not in allowed]
                if unknown:
                    mask = pc.equal(values, pa.scalar(unknown[0])).to_numpy(zero_copy_only=False)
                    fail(mask, unknown_value(f.check, unknown[0]))
            return
    v = np.asarray(values)
    if v.dtype.kind not in "iuf":
        v = v.astype(np.float64)
    # Only NaN (a null) is exempt from the range checks; an all-finite column (the common case) needs no mask.
    ok: np.ndarray | bool = True
    if v.dtype.kind == "f" and not np.isfinite(v).all():
        if f.dtype == "float":
            fail(np.isinf(v), "not a finite number")
        ok = ~np.isnan(v)
    check = CHECKS.get(f.check)
    if check is not None:
        fail(ok & check.violates(v), check.problem)
