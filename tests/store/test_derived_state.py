"""The pipeline's state under the manifest (DerivedState), heal_derived, and the derived tables in SQL."""

from __future__ import annotations

from pathlib import Path

import pytest

from loopgap.store import open_store, write_table
from loopgap.store.heal import heal, heal_derived
from loopgap.store.layout import derived_state_path, legacy_derived_paths, manifest_dir
from loopgap.store.manifest import DerivedState, Manifest
from loopgap.store.sandbox import SandboxedConnection
from loopgap.store.schemas import DERIVED_TABLES, TABLES, spec


def test_derived_state_round_trips_and_tolerates_damage(tmp_path: Path) -> None:
    state = DerivedState(tmp_path)
    assert state.read("match") == {}
    state.write("match", {"b": "2", "a": "1"})
    assert state.read("match") == {"a": "1", "b": "2"}
    path = derived_state_path(tmp_path, "match")
    assert path == tmp_path / "manifest" / "derived" / "match.json"
    assert list(path.read_text().splitlines())[1].strip().startswith('"a"'), "sorted, for readable diffs"
    for damaged in (b"{not json", b"[1, 2]"):
        path.write_bytes(damaged)
        assert state.read("match") == {}, "a damaged file reads as empty: the stage is recomputed"
    with pytest.raises(ValueError, match="bad stage name"):
        derived_state_path(tmp_path, "../x")


def test_fingerprints_are_not_taken_for_manifest_entries(tmp_path: Path) -> None:
    """The entry glob is manifest/*.json: the state's subdirectory neither shows up as a damaged entry
    (which would stop heal) nor as an entry."""
    DerivedState(tmp_path).write("match", {"a": "1"})
    m = Manifest(tmp_path)
    assert m.entries == {} and m.damaged == {}
    assert heal(tmp_path) == 0
    assert DerivedState(tmp_path).read("match") == {"a": "1"}


def test_heal_derived_sweeps_temporaries_only(tmp_path: Path) -> None:
    part = write_table(tmp_path, "model_metrics", spec("model_metrics").schema.empty_table(), name="model_metrics")
    DerivedState(tmp_path).write("match", {"a": "1"})
    leftovers = [part.parent / ".model_metrics.parquet.7.tmp", manifest_dir(tmp_path) / "derived" / ".match.json.7.tmp"]
    for p in leftovers:
        p.write_bytes(b"x")
    assert heal_derived(tmp_path) == 2
    assert not any(p.exists() for p in leftovers) and part.is_file()
    assert DerivedState(tmp_path).read("match") == {"a": "1"}


def test_legacy_paths_are_found(tmp_path: Path) -> None:
    assert legacy_derived_paths(tmp_path) == []
    (tmp_path / "derived" / "_matches").mkdir(parents=True)
    assert legacy_derived_paths(tmp_path) == [tmp_path / "derived" / "_matches"]


def test_every_derived_table_has_a_view_in_the_sandbox(tmp_path: Path) -> None:
    """The sandbox's views come from TABLES: a new table (matches) is queryable, typed, even before any part."""
    (tmp_path / "manifest").mkdir()
    assert "matches" in DERIVED_TABLES
    with SandboxedConnection(tmp_path) as con:
        for name in TABLES:
            got = con.sql(f"SELECT * FROM {name}")
            assert got.num_rows == 0 and got.schema.names == list(spec(name).schema.names), name
    m = spec("matches").schema.empty_table()
    write_table(tmp_path, "matches", m, name="e", partition={"model": "m"})
    assert open_store(tmp_path).sql("SELECT count(*) AS n FROM matches").column("n")[0].as_py() == 0
