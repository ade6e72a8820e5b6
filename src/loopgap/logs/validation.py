"""Message-level checks of the episode-log contract, used by ``loopgap validate``.

The checks run over all messages of a topic at once: each field's values are concatenated across the
messages and checked in one vectorised pass, then every violation is traced back to the message (frame)
it came from. The writer enforces the same rules on arrays before encoding (``writer.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np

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


_NUMERIC = {"int", "float"}
_ALLOWED = {"class": CLASSES, "event": EVENT_TYPES, "status": STATUSES}
_SCALAR_TYPES = (int, float, str, bool, type(None))


def _violations(f: FieldSpec, values: list[Any]) -> list[tuple[str, np.ndarray]]:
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
        ok = np.isfinite(arr)
        checks = {
            "positive": (lambda a: a <= 0, "must be > 0"),
            "nonneg": (lambda a: a < 0, "must be >= 0"),
            "unit": (lambda a: (a < 0) | (a > 1), "must be in [0, 1]"),
            "percent": (lambda a: (a < 0) | (a > 100), "must be in [0, 100]"),
            # A small tolerance lets (-pi, pi] survive the float round trip of a wrapped angle.
            "angle": (lambda a: np.abs(a) > math.pi + 1e-9, "must be in (-pi, pi]"),
        }
        if f.check in checks:
            test, want = checks[f.check]
            with np.errstate(invalid="ignore"):
                bad = ok & test(arr)
            if bad.any():
                out.append((want, bad))
        return out
    if f.dtype == "str":
        if types != {str}:
            return [("expected strings", np.fromiter((type(v) is not str for v in values), dtype=bool, count=n))]
        allowed = _ALLOWED.get(f.check)
        if allowed is not None:
            unknown = ~np.isin(np.asarray(values, dtype=object), np.asarray(allowed, dtype=object))
            if unknown.any():
                first = values[int(np.flatnonzero(unknown)[0])]
                return [(f"unknown value {first!r} (known: {', '.join(allowed)})", unknown)]
        return []
    if types != {bool}:
        return [("expected booleans", np.fromiter((type(v) is not bool for v in values), dtype=bool, count=n))]
    return []


def _frame_of(message: dict[str, Any]) -> int | None:
    raw = message.get("frame_idx")
    return raw if isinstance(raw, int) and not isinstance(raw, bool) else None


def check_messages(spec: TopicSpec, messages: Sequence[dict[str, Any]]) -> list[Problem]:
    """All contract violations in a topic's decoded messages (vectorised over the whole topic).

    Args:
        spec: The topic's spec.
        messages: The messages, each a mapping of field name to scalar or list (columns).

    Returns:
        The problems, at most one per (message, field, kind), in message order. Monotonicity across
        messages is checked by the caller.
    """
    problems: list[tuple[int, Problem]] = []
    names = [f.name for f in spec.fields]
    known = set(names)
    columns = spec.columns
    good: list[int] = []
    for i, msg in enumerate(messages):
        frame = _frame_of(msg)
        missing = [name for name in names if name not in msg]
        if missing:
            problems.extend((i, Problem(spec.topic, frame, name, "missing")) for name in missing)
            continue
        bad = False
        for name in sorted(set(msg) - known):
            problems.append((i, Problem(spec.topic, frame, name, "unknown field")))
        length_field, length = "", -1
        for f in columns:
            value = msg[f.name]
            if not isinstance(value, list):
                problems.append((i, Problem(spec.topic, frame, f.name, "expected a list")))
                bad = True
                continue
            if length < 0:
                length_field, length = f.name, len(value)
            elif len(value) != length:
                problems.append((i, Problem(spec.topic, frame, f.name,
                                            f"has {len(value)} values but '{length_field}' has {length}")))
                bad = True
        for f in spec.scalars:
            if not isinstance(msg[f.name], _SCALAR_TYPES):
                problems.append((i, Problem(spec.topic, frame, f.name, "expected a scalar")))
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
                problems.append((good[m], Problem(spec.topic, frames[m], f.name, f"{text}{where}")))
    problems.sort(key=lambda p: p[0])
    return [p for _, p in problems]


def check_message(spec: TopicSpec, message: dict[str, Any]) -> list[Problem]:
    """All contract violations of one decoded message (see :func:`check_messages`)."""
    return check_messages(spec, [message])
