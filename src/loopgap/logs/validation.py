"""Message-level checks of the episode-log contract, shared by the writer and ``loopgap validate``.

The writer runs them before encoding (so a bad frame never reaches the file) and the validator after
decoding (so a log from another recorder is held to the same rules). The checks are vectorised over the
columns of a message; they never loop over boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from loopgap.errors import LogFormatError
from loopgap.logs.contract import CLASSES, EVENT_TYPES, STATUSES, FieldSpec, TopicSpec


@dataclass(frozen=True)
class Problem:
    """One violation of the contract."""

    topic: str
    frame_idx: int | None
    field: str
    problem: str

    def __str__(self) -> str:
        frame = f" frame {self.frame_idx}" if self.frame_idx is not None else ""
        return f"{self.topic}{frame} field '{self.field}': {self.problem}"

    def to_error(self) -> LogFormatError:
        """The same violation as an exception."""
        return LogFormatError(self.topic, self.frame_idx, self.field, self.problem)


_NUMERIC = {"int", "float"}


def _first_bad(mask: np.ndarray) -> str:
    idx = np.flatnonzero(mask)
    more = f" (and {idx.size - 1} more)" if idx.size > 1 else ""
    return f"at index {int(idx[0])}{more}"


def _check_values(spec: TopicSpec, f: FieldSpec, values: np.ndarray, frame: int | None) -> list[Problem]:
    """Type, finiteness and range checks of one field's values (a column, or a 0-d scalar)."""
    out: list[Problem] = []
    where = (lambda m: " " + _first_bad(m)) if f.column else (lambda m: "")
    if f.dtype in _NUMERIC:
        if values.dtype == object:
            nulls = np.array([v is None for v in values.ravel()], dtype=bool).reshape(values.shape)
            if nulls.any() and not f.nullable:
                return [Problem(spec.topic, frame, f.name, f"null is not allowed{where(nulls)}")]
            try:
                values = np.where(nulls, np.nan, values).astype(np.float64)
            except (TypeError, ValueError):
                return [Problem(spec.topic, frame, f.name, f"expected {f.dtype} values")]
        if values.dtype.kind not in "iuf" or values.dtype.kind == "b":
            return [Problem(spec.topic, frame, f.name, f"expected {f.dtype} values, got {values.dtype}")]
        if f.dtype == "int" and values.dtype.kind == "f":
            finite = values[np.isfinite(values)]
            if np.any(finite != np.round(finite)):
                return [Problem(spec.topic, frame, f.name, "expected integers")]
        vals = values.astype(np.float64, copy=False)
        nan = np.isnan(vals)
        if nan.any() and not f.nullable:
            out.append(Problem(spec.topic, frame, f.name, f"NaN{where(nan)}"))
        inf = np.isinf(vals)
        if inf.any():
            out.append(Problem(spec.topic, frame, f.name, f"infinite value{where(inf)}"))
        ok = np.isfinite(vals)
        bad: np.ndarray | None = None
        want = ""
        if f.check == "positive":
            bad, want = ok & (vals <= 0), "must be > 0"
        elif f.check == "nonneg":
            bad, want = ok & (vals < 0), "must be >= 0"
        elif f.check == "unit":
            bad, want = ok & ((vals < 0) | (vals > 1)), "must be in [0, 1]"
        elif f.check == "percent":
            bad, want = ok & ((vals < 0) | (vals > 100)), "must be in [0, 100]"
        elif f.check == "angle":
            # A small tolerance lets (-pi, pi] survive the float round trip of a wrapped angle.
            bad, want = ok & (np.abs(vals) > math.pi + 1e-9), "must be in (-pi, pi]"
        if bad is not None and bad.any():
            out.append(Problem(spec.topic, frame, f.name, f"{want}{where(bad)}"))
        return out
    if f.dtype == "str":
        flat = values.ravel().tolist()
        if not all(isinstance(v, str) for v in flat):
            return [Problem(spec.topic, frame, f.name, "expected strings")]
        allowed = {"class": CLASSES, "event": EVENT_TYPES, "status": STATUSES}.get(f.check)
        if allowed is not None:
            unknown = np.array([v not in allowed for v in flat], dtype=bool)
            if unknown.any():
                first = flat[int(np.flatnonzero(unknown)[0])]
                out.append(Problem(spec.topic, frame, f.name,
                                   f"unknown value {first!r}{where(unknown)} (known: {', '.join(allowed)})"))
        return out
    if f.dtype == "bool" and not all(isinstance(v, bool | np.bool_) for v in values.ravel().tolist()):
        out.append(Problem(spec.topic, frame, f.name, "expected booleans"))
    return out


def check_message(spec: TopicSpec, message: dict[str, Any]) -> list[Problem]:
    """All contract violations of one decoded message.

    Args:
        spec: The topic's spec.
        message: The message as a mapping of field name to scalar or list/array (columns).

    Returns:
        The problems, empty if the message is valid. Monotonicity across messages is checked by the caller.
    """
    raw_frame = message.get("frame_idx")
    frame = int(raw_frame) if isinstance(raw_frame, int | np.integer) and not isinstance(raw_frame, bool) else None
    problems: list[Problem] = []
    names = {f.name for f in spec.fields}
    missing = [f.name for f in spec.fields if f.name not in message]
    if missing:
        return [Problem(spec.topic, frame, name, "missing") for name in missing]
    extra = sorted(set(message) - names)
    for name in extra:
        problems.append(Problem(spec.topic, frame, name, "unknown field"))
    length: int | None = None
    length_field = ""
    for f in spec.fields:
        value = message[f.name]
        if f.column:
            arr = value if isinstance(value, np.ndarray) else np.asarray(value, dtype=object if _has_none(value)
                                                                           else None)
            if arr.ndim != 1:
                problems.append(Problem(spec.topic, frame, f.name, f"expected a 1-D list, got shape {arr.shape}"))
                continue
            if length is None:
                length, length_field = arr.shape[0], f.name
            elif arr.shape[0] != length:
                problems.append(Problem(spec.topic, frame, f.name,
                                        f"has {arr.shape[0]} values but '{length_field}' has {length}"))
                continue
            if arr.size:
                problems.extend(_check_values(spec, f, arr, frame))
        else:
            if isinstance(value, list | tuple | dict) or (isinstance(value, np.ndarray) and value.ndim):
                problems.append(Problem(spec.topic, frame, f.name, "expected a scalar"))
                continue
            if value is None and not f.nullable:
                problems.append(Problem(spec.topic, frame, f.name, "null is not allowed"))
                continue
            if f.dtype in _NUMERIC and isinstance(value, bool):
                problems.append(Problem(spec.topic, frame, f.name, f"expected {f.dtype}, got a boolean"))
                continue
            if f.dtype == "int" and isinstance(value, float | np.floating):
                problems.append(Problem(spec.topic, frame, f.name, "expected an integer"))
                continue
            if value is not None:
                problems.extend(_check_values(spec, f, np.asarray(value, dtype=object if isinstance(value, str)
                                                                   else None), frame))
    return problems


def _has_none(value: Any) -> bool:
    return isinstance(value, list | tuple) and any(v is None for v in value)


def raise_if_invalid(spec: TopicSpec, message: dict[str, Any]) -> None:
    """Raise the first violation of :func:`check_message` as :class:`~loopgap.errors.LogFormatError`."""
    problems = check_message(spec, message)
    if problems:
        raise problems[0].to_error()
