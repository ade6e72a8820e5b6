"""schemas.py is the one source of truth: conform, polars dtypes, docs/tables.md and `loopgap schema`."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pyarrow as pa
import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli import schema as schema_cmd
from loopgap.errors import SchemaMismatchError
from loopgap.store.schemas import SCHEMA_VERSION, TABLES, conform, polars_schema, tables_markdown

if "schema" not in cli.commands:
    cli.add_command(schema_cmd.command)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "tables.md"


def test_docs_tables_md_is_generated_from_schemas() -> None:
    assert DOCS.read_text(encoding="utf-8") == tables_markdown(), \
        "docs/tables.md is stale: run `loopgap schema --markdown > docs/tables.md`"


def test_schema_command_matches_schemas() -> None:
    res = CliRunner().invoke(cli, ["schema", "--markdown"])
    assert res.exit_code == 0
    assert res.output == tables_markdown()
    res = CliRunner().invoke(cli, ["schema", "detections"], terminal_width=300)
    assert res.exit_code == 0
    for name in TABLES["detections"].columns:
        assert name in res.output
    res = CliRunner().invoke(cli, ["schema", "nope"])
    assert res.exit_code == 1 and "unknown table" in res.output


@pytest.mark.parametrize("name", list(TABLES))
def test_every_field_has_unit_frame_doc_and_version(name: str) -> None:
    s = TABLES[name].schema
    assert s.metadata[b"schema_version"] == str(SCHEMA_VERSION).encode()
    for f in s:
        assert {b"unit", b"frame", b"doc", b"categorical"} <= set(f.metadata), f.name
        assert f.metadata[b"doc"], f.name
        if f.name.endswith("_m"):
            assert f.metadata[b"unit"] == b"m", f.name
        if f.name.endswith("_ns"):
            assert f.metadata[b"unit"] == b"ns", f.name
    assert set(TABLES[name].primary_key) <= set(s.names)
    assert isinstance(polars_schema(name), pl.Schema)
    assert list(polars_schema(name)) == s.names


def test_conform_casts_safely_and_refuses_the_rest() -> None:
    n = 2
    data = {f.name: pa.array([None] * n, f.type) for f in TABLES["events"].schema}
    ok = pa.table({**data, "episode_id": ["e", "e"], "model": ["m", "m"], "route_id": ["r1", "r2"],
                   "frame_idx": pa.array([0, 1], pa.int32()), "timestamp_ns": [0, 1], "type": ["red_light"] * 2,
                   "actor_id": [-1, -1],
                   "x_m": [0.0, 1.0], "y_m": [0.0, 1.0], "penalty": [0.7, 1.0], "description": ["", ""]})
    out = conform(ok.select(list(reversed(ok.schema.names))), "events")
    assert out.schema == TABLES["events"].schema  # order, int32 -> int64 and metadata restored
    with pytest.raises(SchemaMismatchError, match="missing columns x_m"):
        conform(ok.drop_columns(["x_m"]), "events")
    with pytest.raises(SchemaMismatchError, match="unexpected columns extra"):
        conform(ok.append_column("extra", pa.array([1, 2])), "events")
    with pytest.raises(SchemaMismatchError, match="column x_m: cannot cast"):
        conform(ok.set_column(ok.schema.get_field_index("x_m"), "x_m", pa.array(["a", "b"])), "events")
    with pytest.raises(SchemaMismatchError, match="nulls in a non-nullable column"):
        conform(ok.set_column(ok.schema.get_field_index("x_m"), "x_m", pa.array([1.0, None])), "events")
    with pytest.raises(SchemaMismatchError, match="cannot cast"):
        conform(ok.set_column(ok.schema.get_field_index("actor_id"), "actor_id", pa.array([1.5, 2.0])), "events")
    # A route index is not a route id: it must go through loopgap.routes, not become the text "1".
    with pytest.raises(SchemaMismatchError, match="column route_id: cannot cast int64 to string"):
        conform(ok.set_column(ok.schema.get_field_index("route_id"), "route_id", pa.array([1, 2])), "events")
    with pytest.raises(SchemaMismatchError, match="unknown table"):
        conform(ok, "nope")
    # Already in the schema's order and types (the fast path): the null check still applies.
    exact = conform(ok, "events")
    assert conform(exact, "events").equals(exact)
    bad = exact.set_column(exact.schema.get_field_index("x_m"), "x_m", pa.array([1.0, None]))
    assert bad.schema.types == TABLES["events"].schema.types
    with pytest.raises(SchemaMismatchError, match="column x_m: 1 nulls in a non-nullable column"):
        conform(bad, "events")
