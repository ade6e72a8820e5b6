"""Route ids (loopgap.routes): what reads as which id, and one natural order in Python, polars and DuckDB."""

from __future__ import annotations

import duckdb
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopgap.routes import ROUTE_KEY_MACRO, RouteIdError, route_id, route_key, route_order


@pytest.mark.parametrize(("value", "expected"), [
    ("RouteScenario_12", "RouteScenario_12"),
    ("route_000", "route_000"),
    ("Town05 long", "Town05 long"),
    (12, "RouteScenario_12"),       # an index, as older logs and stores hold it
    ("12", "RouteScenario_12"),     # the same index as the metadata record's text
    ("012", "RouteScenario_12"),
    ("+3", "RouteScenario_3"),
    (0, "RouteScenario_0"),
])
def test_what_reads_as_which_route_id(value: object, expected: str) -> None:
    assert route_id(value) == expected


@pytest.mark.parametrize(("value", "problem"), [
    (-1, "integer >= 0"), ("-1", "integer >= 0"), (True, "got True"), (1.5, "got float"), ("", "empty"),
    ("  ", "empty"), ("a\nb", "control characters"), ("x" * 201, "at most 200"), (None, "got NoneType"),
])
def test_what_is_not_a_route_id(value: object, problem: str) -> None:
    with pytest.raises(RouteIdError, match=problem):
        route_id(value)


def test_natural_order() -> None:
    ids = ["RouteScenario_10", "RouteScenario_2", "route_b", "RouteScenario_9", "route_a", "RouteScenario_100"]
    assert sorted(ids, key=route_key) == ["RouteScenario_2", "RouteScenario_9", "RouteScenario_10",
                                          "RouteScenario_100", "route_a", "route_b"]


_IDS = st.lists(st.one_of(
    st.builds(lambda p, n: f"{p}{n}", st.sampled_from(["RouteScenario_", "route_", "r", "", "Town05_"]),
              st.integers(0, 10**20)),
    st.text(alphabet="ab_0123456789", min_size=1, max_size=8),
), min_size=1, max_size=30)


@settings(max_examples=60, deadline=None)
@given(_IDS)
def test_python_polars_and_duckdb_sort_routes_alike(ids: list[str]) -> None:
    """One order, three spellings: Python's key, polars' expressions and the DuckDB macro every store
    connection has (numbers past int64 included, which all three treat as no number)."""
    expected = sorted(ids, key=route_key)
    assert pl.DataFrame({"route_id": ids}).sort(route_order())["route_id"].to_list() == expected
    con = duckdb.connect()
    con.execute(ROUTE_KEY_MACRO)
    got = con.execute("SELECT r FROM unnest($ids) AS t(r) ORDER BY route_key(r)", {"ids": ids}).fetchall()
    assert [r for (r,) in got] == expected
