"""The named-query header: parsing, its checks, parameter binding, the sandbox, and docs/queries.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from loopgap.errors import QueryError
from loopgap.queries import named
from loopgap.queries.named import (
    NamedQuery,
    NamedQueryError,
    ParamError,
    UnknownQueryError,
    bind,
    catalog,
    catalog_markdown,
    get_query,
    parse_query,
    run_named,
    splice_markdown,
    sql_parameters,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "queries.md"

GOOD = """\
-- name: q
-- description: Something useful.
-- A free comment line: capitalised, so not a key.
-- param: n INTEGER = 5  rows per model
-- param: who VARCHAR = NULL  only this model
-- param: label VARCHAR = 'it''s'  a label
-- param: on BOOLEAN = true  a switch
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti')  matching protocol
-- param: x DOUBLE  a required number
SELECT $n AS n, $who AS who, $label AS label, $on AS on_, $protocol AS p, $x AS x,
       '$not_a_param' AS s, "$also_not" AS t -- $nor_this
/* $nor_that */
"""


def test_parse_good_header() -> None:
    q = parse_query(GOOD, "sql/q.sql")
    assert (q.name, q.description) == ("q", "Something useful.")
    got = [(p.name, p.type, p.default, p.required, p.choices) for p in q.params]
    assert got == [("n", "INTEGER", 5, False, ()), ("who", "VARCHAR", None, False, ()),
                   ("label", "VARCHAR", "it's", False, ()), ("on", "BOOLEAN", True, False, ()),
                   ("protocol", "VARCHAR", "nuscenes", False, ("nuscenes", "kitti")),
                   ("x", "DOUBLE", None, True, ())]
    assert q.params[0].doc == "rows per model"
    assert [p.signature for p in q.params][-2:] == ["protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti')",
                                                    "x DOUBLE"]


def test_parameters_outside_quotes_and_comments_only() -> None:
    assert sql_parameters(GOOD) == {"n", "who", "label", "on", "protocol", "x"}
    assert sql_parameters("select 'it''s $a' , $b, \"x\"\"$c\"") == {"b"}
    with pytest.raises(ValueError, match="positional"):
        sql_parameters("select $1")
    with pytest.raises(ValueError, match="unterminated"):
        sql_parameters("select 'abc")


def _header(*lines: str, body: str = "SELECT $n") -> str:
    return "\n".join(lines) + "\n" + body + "\n"


NAME, DESC, PARAM_N = "-- name: q", "-- description: d", "-- param: n INTEGER = 1  n"


@pytest.mark.parametrize(("text", "message"), [
    (_header(DESC, PARAM_N), "no '-- name:' line"),
    (_header("-- name: other", DESC, PARAM_N), "name 'other' differs from the file's name 'q'"),
    (_header("-- name: Q", DESC, PARAM_N), "lower_snake_case"),
    (_header(NAME, PARAM_N), "no '-- description:' line"),
    (_header(NAME, DESC, DESC, PARAM_N), "line 3: a second 'description:' line"),
    (_header(NAME, DESC, "-- descripton: typo", PARAM_N), "line 3: unknown header key 'descripton'"),
    (_header(NAME, DESC, PARAM_N, PARAM_N), "line 4: param n declared twice"),
    (_header(NAME, DESC), "uses $n but the header declares no such param"),
    (_header(NAME, DESC, PARAM_N, "-- param: m INTEGER = 1  m"), "declares param m but the SQL never uses it"),
    (_header(NAME, DESC, "-- param: n INT = 1  n"), "param n: unknown type INT"),
    (_header(NAME, DESC, "-- param: n INTEGER = 1.5  n"), "param n: expected INTEGER"),
    (_header(NAME, DESC, "-- param: n VARCHAR = abc  n"), "must be quoted"),
    (_header(NAME, DESC, "-- param: n INTEGER = 1"), "param n: no description"),
    (_header(NAME, DESC, "-- param: n INTEGER = 3 IN (1, 2)  n"), "default 3 is not one of"),
    (_header(NAME, DESC, "-- param: = 3"), "expected 'NAME TYPE [= DEFAULT] DESCRIPTION'"),
    (_header(NAME, DESC, PARAM_N, body=""), "no SQL after the header"),
])
def test_bad_headers_name_the_file(text: str, message: str) -> None:
    with pytest.raises(NamedQueryError) as info:
        parse_query(text, "src/loopgap/queries/sql/q.sql")
    line = str(info.value)
    assert line.startswith("src/loopgap/queries/sql/q.sql: ") and message in line and "\n" not in line


def test_bind_converts_and_defaults() -> None:
    q = parse_query(GOOD, "q.sql")
    assert bind(q, {"x": "2.5"}) == {"n": 5, "who": None, "label": "it's", "on": True, "protocol": "nuscenes",
                                     "x": 2.5}
    values = bind(q, {"n": "-3", "who": "a@1", "on": "no", "protocol": "kitti", "x": 1})
    assert values == {"n": -3, "who": "a@1", "label": "it's", "on": False, "protocol": "kitti", "x": 1.0}
    assert isinstance(values["x"], float)


@pytest.mark.parametrize(("given", "message"), [
    ({}, "parameter x (DOUBLE) is required: -p x=VALUE"),
    ({"x": "1", "nope": "2"}, "unknown parameter nope (its parameters: n INTEGER = 5, "),
    ({"x": "1", "n": "2.5"}, "parameter n: expected INTEGER (a whole number), got '2.5'"),
    ({"x": "1", "n": "99999999999"}, "parameter n: expected INTEGER, got 99999999999, out of its range"),
    ({"x": "1", "n": True}, "parameter n: expected INTEGER"),
    ({"x": "nan"}, "parameter x: expected DOUBLE (a finite number), got 'nan'"),
    ({"x": "abc"}, "parameter x: expected DOUBLE"),
    ({"x": "1", "on": "maybe"}, "parameter on: expected BOOLEAN (true or false), got 'maybe'"),
    ({"x": "1", "protocol": "waymo"}, "parameter protocol: 'waymo' is not one of 'nuscenes', 'kitti'"),
    ({"x": "1", "who": 3}, "parameter who: expected VARCHAR (text), got 3"),
])
def test_bind_errors_are_usage_errors(given: dict[str, Any], message: str) -> None:
    with pytest.raises(ParamError) as info:
        bind(parse_query(GOOD, "q.sql"), given)
    assert info.value.exit_code == 2
    assert str(info.value).startswith("query q: ") and message in str(info.value)


def test_unknown_query_lists_the_known_ones() -> None:
    with pytest.raises(UnknownQueryError) as info:
        get_query("worst_route")
    assert info.value.exit_code == 2 and isinstance(info.value, KeyError)
    assert str(info.value).startswith("unknown named query 'worst_route' (known: ")
    for name in catalog():
        assert name in str(info.value)


def test_shipped_queries_parse_and_are_ten_or_more() -> None:
    queries = catalog()
    assert len(queries) >= 10
    for name, q in queries.items():
        assert q.name == name and q.description and q.source == f"queries/sql/{name}.sql"


def test_values_are_bound_not_spliced(named_store: Any) -> None:
    # A value that would change the statement if it were pasted into the SQL is only a model name.
    assert run_named(named_store.root, "outcomes_per_model", {"model": "x' OR '1'='1"}).num_rows == 0
    assert run_named(named_store.root, "outcomes_per_model", {"model": "a@1"}).num_rows == 1


def test_named_queries_run_in_the_sandbox(named_store: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    # A named query goes through Store.sql like ad-hoc SQL, so the sandbox refuses what it refuses there.
    for body, message in (("COPY (SELECT $n) TO '/tmp/h13-escape.csv'", "refused"),
                          ("SELECT * FROM read_csv('/etc/passwd') WHERE $n = 1", "refused")):
        bad = parse_query(f"-- name: bad\n-- description: d\n-- param: n INTEGER = 1  n\n{body}\n", "bad.sql")
        monkeypatch.setattr(named, "catalog", lambda bad=bad: {"bad": bad})
        with pytest.raises(QueryError, match=message):
            run_named(named_store.root, "bad")
    assert not Path("/tmp/h13-escape.csv").exists()


def test_docs_queries_md_is_generated_from_the_headers() -> None:
    doc = DOCS.read_text(encoding="utf-8")
    assert splice_markdown(doc, catalog_markdown()) == doc, \
        "docs/queries.md is stale: run `python -m loopgap.queries docs/queries.md`"
    for name in catalog():
        assert f"### `{name}`" in doc


def test_docs_check_can_fail() -> None:
    extra = NamedQuery(name="zzz", description="d", params=(), sql="SELECT 1", source="zzz.sql")
    doc = DOCS.read_text(encoding="utf-8")
    assert splice_markdown(doc, catalog_markdown({**catalog(), "zzz": extra})) != doc
    with pytest.raises(ValueError, match="no '<!-- BEGIN"):
        splice_markdown("# no markers\n", catalog_markdown())
