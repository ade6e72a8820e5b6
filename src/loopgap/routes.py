"""Route ids: what one is, how an older integer one reads, and the order loopgap lists routes in.

A route id is a string, compared exactly: the leaderboard's ``RouteScenario_12``, an eval set's
``route_000``, a town's ``Town05_long``. A route *index*, a non-negative integer or a string of digits only,
reads as ``RouteScenario_<index>``: the leaderboard names the route of id 12 in its routes XML
``RouteScenario_12``, and logs and stores before string ids held that integer (the leaderboard importer read
``RouteScenario_12`` as 12), so an index, an old log and a leaderboard file all pair.

Routes are listed in *natural* order: a trailing number counts as a number, so ``RouteScenario_2`` comes before
``RouteScenario_10``. The same order is spelled here three times, for Python, polars and SQL (the
``route_key`` macro of every DuckDB connection loopgap opens, and of the catalog); a test checks that they agree.
"""

from __future__ import annotations

import re
from typing import Final

import polars as pl

#: How the leaderboard names a route (``RouteScenario_<id>``); an older integer route id N reads as this + N.
ROUTE_PREFIX: Final = "RouteScenario_"
#: The longest route id accepted (a path component of reports and of nothing else, but kept printable).
MAX_ROUTE_ID_CHARS: Final = 200
_TRAILING = re.compile(r"^(.*?)(\d+)$", re.DOTALL)
_INTEGER = re.compile(r"[+-]?[0-9]+")


class RouteIdError(ValueError):
    """A value that is not a route id (the message says why, without the file: callers add it)."""


def route_id(value: object) -> str:
    """A route id from what a log, a leaderboard file or an older store holds.

    Args:
        value: A non-empty string (kept as it is), or a route index: a non-negative integer, or one written
            as text (N reads as ``RouteScenario_N``, leading zeros dropped; ``-1`` is refused).

    Raises:
        RouteIdError: Anything else: a bool, a negative or fractional number, an empty or blank string, a
            string with control characters or longer than :data:`MAX_ROUTE_ID_CHARS`.
    """
    if isinstance(value, bool):
        raise RouteIdError(f"must be a string or an integer >= 0, got {value!r}")
    if isinstance(value, int):
        if value < 0:
            raise RouteIdError(f"must be a string or an integer >= 0, got {value}")
        return f"{ROUTE_PREFIX}{value}"
    if not isinstance(value, str):
        raise RouteIdError(f"must be a string or an integer >= 0, got {type(value).__name__} {value!r}")
    if not value.strip():
        raise RouteIdError("must not be empty")
    if _INTEGER.fullmatch(value):
        return route_id(int(value))  # an index written as text, as the metadata record holds it
    if len(value) > MAX_ROUTE_ID_CHARS:
        raise RouteIdError(f"must be at most {MAX_ROUTE_ID_CHARS} characters, got {len(value)}")
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in value):
        raise RouteIdError(f"must not hold control characters, got {value!r}")
    return value


def route_key(route: str) -> tuple[str, int, str]:
    """The natural sort key of a route id: the part before a trailing number, that number (-1: none, or past
    int64), the id itself."""
    m = _TRAILING.match(route)
    if not m:
        return (route, -1, route)
    n = int(m.group(2))
    # A number past int64 is "none", as DuckDB's TRY_CAST and polars' cast make it.
    return (m.group(1), n if n < 2**63 else -1, route)


def route_order(column: str = "route_id") -> list[pl.Expr]:
    """:func:`route_key` as polars expressions, to ``sort(by=[...])`` a frame by ``column`` in natural order."""
    col = pl.col(column)
    number = col.str.extract(r"(\d+)$", 1)
    return [col.str.replace(r"\d+$", ""), number.cast(pl.Int64, strict=False).fill_null(-1), col]


#: :func:`route_key` in DuckDB, as a macro: ``ORDER BY route_key(route_id)`` sorts a list of routes naturally.
ROUTE_KEY_MACRO: Final = (
    "CREATE OR REPLACE MACRO route_key(r) AS struct_pack("
    "head := regexp_replace(r, '[0-9]+$', ''), "
    "num := coalesce(TRY_CAST(regexp_extract(r, '[0-9]+$') AS BIGINT), -1), "
    "id := r)"
)
