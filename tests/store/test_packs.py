"""Packs (loopgap.store.packs): a partition's parts in one file, read back member by member, kill-safe.

The oracle is the store before packing: every table's rows (a hash over every row, through the SQL sandbox and
through polars) and each member's own rows (its loose part, read before it was packed) must be the same after.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from loopgap.errors import StoreError
from loopgap.ingest import ingest_paths
from loopgap.store import open_store, packs
from loopgap.store.heal import heal
from loopgap.store.layout import is_pack, pack_index_path, table_files
from loopgap.store.schemas import BASE_TABLES

# Four episodes of one model reach the default threshold (packs.MIN_LOOSE): compact packs that model; the
# fifth, of its own model, stays loose.
MODELS = ("pp@1", "pp@1", "pp@1", "pp@1", "cp@2")


def _rows(root: Path) -> dict[str, tuple[int, int]]:
    """Per table, (rows, an order-free hash of every row) through the sandbox, as a query reads them."""
    store = open_store(root)
    out = {}
    for t in BASE_TABLES:
        row = store.sql(f"select count(*) as n, coalesce(bit_xor(hash(x)), 0) as h from {t} x").to_pylist()[0]
        out[t] = (row["n"], row["h"])
    return out


def _members(root: Path) -> dict[str, dict[str, object]]:
    """Per table, each member's own rows (sorted, as Python values), read where the store says they are."""
    return {t: {m: packs.read(loc, t).to_pylist()
                for m, loc in sorted(packs.locations(root, t).items())} for t in BASE_TABLES}


@pytest.fixture
def loose(tmp_path: Path, store_kit: SimpleNamespace) -> Path:
    """A store of MODELS' logs as ingest leaves it: every part loose (recompute packs them)."""
    root = store_kit.ingested(tmp_path / "store", MODELS)
    assert not any(is_pack(f) for t in BASE_TABLES for f in table_files(root, t))
    return root


def _packed(store_kit: SimpleNamespace, root: Path) -> Path:
    root = store_kit.ingested(root, MODELS)
    assert packs.compact(root) == len(BASE_TABLES)
    return root


def test_a_partition_is_packed_once_it_has_enough_parts(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = _packed(store_kit, tmp_path / "store")
    for t in BASE_TABLES:
        files = table_files(root, t)
        by_dir = {d: [f.name for f in files if f.parent.name == d] for d in {f.parent.name for f in files}}
        assert len(by_dir["model=pp@1"]) == 1 and is_pack(by_dir["model=pp@1"][0]), (t, by_dir)
        assert len(by_dir["model=cp@2"]) == 1 and not is_pack(by_dir["model=cp@2"][0]), (t, by_dir)
        index = packs.read_index(root, t)
        assert list(index) == ["model=pp@1"] and len(index["model=pp@1"].members) == 4
    assert open_store(root).row_counts()["episodes"] == 5


def test_packing_keeps_every_row_and_every_member(loose: Path) -> None:
    before_rows, before_members = _rows(loose), _members(loose)
    before_polars = {t: open_store(loose).table(t).collect().sort(open_store(loose).table(t).collect().columns)
                     for t in BASE_TABLES}
    assert packs.compact(loose, min_loose=1) == 2 * len(BASE_TABLES)
    assert all(is_pack(f) for t in BASE_TABLES for f in table_files(loose, t))
    assert _rows(loose) == before_rows
    assert _members(loose) == before_members
    for t in BASE_TABLES:
        after = open_store(loose).table(t).collect()
        assert after.sort(after.columns).equals(before_polars[t]), t
    # Packing again with nothing loose writes nothing and changes no file.
    names = {f: f.stat().st_mtime_ns for t in BASE_TABLES for f in table_files(loose, t)}
    assert packs.compact(loose, min_loose=1) == 0
    assert {f: f.stat().st_mtime_ns for t in BASE_TABLES for f in table_files(loose, t)} == names


def test_a_pack_describes_itself_and_cuts_row_groups_between_members(loose: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    # 12 frames per episode; groups of at least 20 rows, cut between members: 24 (two members), 24 (two).
    monkeypatch.setattr(packs, "TARGET_GROUP_ROWS", 20)
    packs.compact(loose, ["frames"], min_loose=1)
    pack = packs.read_index(loose, "frames")["model=pp@1"]
    f = pq.ParquetFile(table_files(loose, "frames")[-1].parent / pack.file)
    assert [f.metadata.row_group(i).num_rows for i in range(f.metadata.num_row_groups)] == [24, 24]
    footer = orjson.loads(f.metadata.metadata[packs.FOOTER_KEY])
    assert {k: packs._ranges(v) for k, v in footer.items()} == dict(pack.members)
    assert [v for _, v in sorted(pack.members.items(), key=lambda kv: kv[1])] == [((0, 12),), ((12, 24),),
                                                                                   ((24, 36),), ((36, 48),)]
    assert list(pack.members) == sorted(pack.members), "members in id order"
    assert "model" not in f.schema_arrow.names, "the partition column lives in the directory name only"


def test_growth_rule(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    """A partition is packed again at MIN_LOOSE loose parts, or at an eighth of its members if more."""
    assert packs._threshold(None) == packs.MIN_LOOSE == 4
    assert packs._threshold(packs.Pack("p", {str(i): (i, i + 1) for i in range(40)})) == 5
    root = store_kit.ingested(tmp_path / "store", ("pp@1",) * 3)
    assert packs.compact(root) == 0
    assert not any(is_pack(f) for f in table_files(root, "frames")), "3 loose parts stay loose"


def test_drop_rewrites_the_pack_without_the_member(loose: Path) -> None:
    packs.compact(loose, min_loose=1)
    before = _members(loose)
    gone = sorted(before["frames"])[1]
    old = packs.read_index(loose, "frames")["model=pp@1"].file
    assert packs.drop(loose, "frames", [gone]) == 1
    index = packs.read_index(loose, "frames")["model=pp@1"]
    assert index.file != old and gone not in index.members
    assert [f.name for f in table_files(loose, "frames") if f.parent.name == "model=pp@1"] == [index.file]
    assert _members(loose)["frames"] == {m: v for m, v in before["frames"].items() if m != gone}
    # The last member of a pack takes the pack with it.
    for m in list(index.members):
        packs.drop(loose, "frames", [m])
    assert "model=pp@1" not in packs.read_index(loose, "frames")
    assert not (loose / "tables/frames/model=pp@1").exists() or not list((loose / "tables/frames/model=pp@1").iterdir())


def test_replace_of_a_packed_episode(tmp_path: Path, store_kit: SimpleNamespace, make_episode: object) -> None:
    """``ingest --replace`` of an episode inside a pack: its old rows leave the pack, the new ones are read."""
    root = _packed(store_kit, tmp_path / "store")
    logs = tmp_path / "store-logs"
    old = {e.source_id for e in open_store(root).manifest().entries.values() if e.route_id == 1}
    assert old <= packs.read_index(root, "frames")["model=pp@1"].members.keys()
    make_episode(logs / "ep1.mcap", model="pp@1", route_id=1, seed=99, frames=12, driving_score=5.0)  # type: ignore[operator]
    report = ingest_paths([logs], root, replace=True, jobs=1)
    assert report.count("replaced") == 1
    ids = set(packs.locations(root, "frames"))
    assert not old & ids and len(ids) == len(MODELS)
    assert open_store(root).sql("select count(distinct episode_id) as n from frames").to_pylist() == [{"n": 5}]
    assert open_store(root).sql("select count(*) as n from frames").to_pylist() == [{"n": 12 * 5}]


def test_heal_removes_members_no_entry_owns(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = _packed(store_kit, tmp_path / "store")
    victim = sorted(packs.read_index(root, "frames")["model=pp@1"].members)[0]
    (root / "manifest" / f"{victim}.json").unlink()
    assert heal(root) == len(BASE_TABLES)
    for t in BASE_TABLES:
        assert victim not in packs.locations(root, t)
    assert open_store(root).row_counts()["episodes"] == 4


def test_a_damaged_or_missing_index_is_refused_with_one_line(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = _packed(store_kit, tmp_path / "store")
    index = pack_index_path(root, "frames")
    saved = index.read_bytes()
    index.write_bytes(b"{not json")
    for run in (lambda: open_store(root).sql("select count(*) from frames"), lambda: heal(root)):
        with pytest.raises(StoreError, match=r"frames\.json is damaged .*nothing was read or changed"):
            run()
    code, out = store_kit.cli("query", "select count(*) from frames", "--store", str(root))
    assert code == 1 and "frames.json is damaged" in out and "Traceback" not in out and out.count("\n") == 1
    index.unlink()
    with pytest.raises(StoreError, match=r"frames\.json is missing but 1 pack\(s\) of frames are present"):
        heal(root)
    index.write_bytes(saved)
    assert heal(root) == 0


def test_pandas_pyarrow_and_polars_read_a_packed_table_folder(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    import pandas as pd
    import polars as pl
    import pyarrow.dataset as ds

    root = _packed(store_kit, tmp_path / "store")
    folder = root / "tables" / "frames"
    assert len(pd.read_parquet(folder)) == 12 * 5
    assert ds.dataset(folder, partitioning="hive").count_rows() == 12 * 5
    assert pl.scan_parquet(f"{folder}/**/*.parquet", hive_partitioning=True).select(pl.len()).collect().item() == 60


# --- kill -9 inside compact and drop --------------------------------------------------------------------------

_SCRIPT = r"""
import os, signal, sys, pathlib
from loopgap.store import packs
root, op, point = sys.argv[1], sys.argv[2], sys.argv[3]
write_index, unlink = packs._write_index, pathlib.Path.unlink
state = {"indexed": False, "unlinked": 0}
def kill():
    os.kill(os.getpid(), signal.SIGKILL)
def patched_index(*a, **k):
    if point == "pack-written":
        kill()
    write_index(*a, **k)
    state["indexed"] = True
    if point == "indexed":
        kill()
def patched_unlink(self, *a, **k):
    unlink(self, *a, **k)
    if state["indexed"]:
        state["unlinked"] += 1
        if point == "half-removed" and state["unlinked"] == 1:
            kill()
packs._write_index = patched_index
pathlib.Path.unlink = patched_unlink
if op == "compact":
    packs.compact(root, min_loose=1)
else:
    victim = sorted(packs.read_index(root, "frames")["model=pp@1"].members)[0]
    packs.drop(root, "frames", [victim])
"""


@pytest.mark.parametrize("op", ["compact", "drop"])
@pytest.mark.parametrize("point", ["pack-written", "indexed", "half-removed"])
def test_kill_inside_compact_or_drop(loose: Path, tmp_path: Path, op: str, point: str) -> None:
    """Killed after the new pack is in place, after the index names it, or half-way through removing what
    it supersedes: a reader sees the store either as before or as after (never a row twice or missing), heal
    removes the leftovers, and running the operation again gives the store a clean run gives."""
    if op == "drop":
        packs.compact(loose, min_loose=1)
    clean = tmp_path / "clean"
    shutil.copytree(loose, clean)
    before = _rows(loose)
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(clean), op, "none"], capture_output=True,
                          text=True, timeout=120, env={**os.environ}, check=False)
    assert proc.returncode == 0, proc.stderr
    after = _rows(clean)
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(loose), op, point], capture_output=True,
                          text=True, timeout=120, env={**os.environ}, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    seen = _rows(loose)
    expected = before if point == "pack-written" else after
    assert seen == expected if op == "drop" else seen == before == after
    heal(loose)
    assert _rows(loose) == expected
    assert not [f for t in BASE_TABLES for f in table_files(loose, t) if f not in packs.live_files(loose, t)]
    if point == "pack-written" or op == "compact":
        subprocess.run([sys.executable, "-c", _SCRIPT, str(loose), op, "none"], check=True, timeout=120)
    files = {str(f.relative_to(loose)): f.read_bytes() for t in BASE_TABLES for f in table_files(loose, t)}
    assert files == {str(f.relative_to(clean)): f.read_bytes() for t in BASE_TABLES for f in table_files(clean, t)}
    assert pack_index_path(loose, "frames").read_bytes() == pack_index_path(clean, "frames").read_bytes()


# --- clustered packs (matches: one segment per protocol and distance bin) ----------------------------------

_PROTOCOLS = ("kitti", "kitti_bev", "nuscenes")
_BINS = ("all", "0-20m", "20-40m")


def _matches_part(rng: np.random.Generator, eid: str, *, interleaved: bool) -> pa.Table:
    """A synthetic ``matches`` part: runs of (protocol, distance bin) in the match stage's order, or, with
    ``interleaved``, in a shuffled order where one value comes back after another (a part the pack must still
    give back row for row)."""
    from loopgap.store.schemas import spec

    values = [(p, b) for p in _PROTOCOLS for b in _BINS]
    runs = [values[i] for i in rng.permutation(len(values))] + values[:3] if interleaved else values
    keys = [v for v in runs for _ in range(int(rng.integers(1, 9)))]
    n = len(keys)
    schema = spec("matches").schema
    cols: dict[str, pa.Array] = {}
    for f in schema:
        if f.name == "protocol":
            cols[f.name] = pa.array([k[0] for k in keys], f.type)
        elif f.name == "distance_bin":
            cols[f.name] = pa.array([k[1] for k in keys], f.type)
        elif f.name in ("episode_id", "model", "route_id", "config_hash", "side", "class"):
            value = {"episode_id": eid, "model": "pp@1", "route_id": "RouteScenario_1", "config_hash": "c" * 16,
                     "side": "detection", "class": "car"}[f.name]
            cols[f.name] = pa.array([value] * n, f.type)
        elif pa.types.is_boolean(f.type):
            cols[f.name] = pa.array(rng.random(n) < 0.5, f.type)
        elif pa.types.is_integer(f.type):
            cols[f.name] = pa.array(np.arange(n), f.type)  # row_idx, frame_idx: the part's own row order
        else:
            cols[f.name] = pa.array(rng.random(n), f.type)
    return pa.Table.from_pydict(cols, schema=schema)


@pytest.fixture
def clustered(tmp_path: Path) -> tuple[Path, dict[str, object]]:
    """A store holding eight loose ``matches`` parts of one model (two of them with interleaved runs, one
    empty), and each part's rows as written."""
    from loopgap.store.io import write_table

    rng = np.random.default_rng(7)
    root = tmp_path / "store"
    parts = {}
    for i in range(8):
        eid = f"{i:02d}" + "e" * 62
        data = _matches_part(rng, eid, interleaved=i in (2, 5))
        data = data.slice(0, 0) if i == 6 else data
        write_table(root, "matches", data, name=eid, partition={"model": "pp@1"})
        parts[eid] = packs.read(packs.locations(root, "matches")[eid], "matches").to_pylist()
    return root, parts


def _sql_rows(root: Path) -> list[dict[str, object]]:
    return open_store(root).sql("select * exclude (model) from matches order by episode_id, row_idx").to_pylist()


def test_a_clustered_pack_gives_every_member_back_as_written(clustered: tuple[Path, dict[str, object]],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    root, parts = clustered
    # Small groups, so that segments hold several: each group at least 10 rows, cut between members.
    monkeypatch.setattr(packs, "TARGET_GROUP_ROWS", 90)
    monkeypatch.setattr(packs, "MIN_CLUSTERED_GROUP_ROWS", 10)
    before = _sql_rows(root)
    assert packs.compact(root, ["matches"], min_loose=1) == 1
    (pack_file,) = table_files(root, "matches")
    assert is_pack(pack_file) and not list(pack_file.parent.glob(".*")), "no temporaries left"
    where = packs.locations(root, "matches")
    assert sorted(where) == sorted(parts)
    for eid, rows in parts.items():
        assert packs.read(where[eid], "matches").to_pylist() == rows, eid
    reader = packs.Reader("matches")
    for eid in [*sorted(parts), *sorted(parts, reverse=True)]:
        assert reader.read(where[eid]).to_pylist() == parts[eid], eid
    assert _sql_rows(root) == before
    # Every row group holds one (protocol, distance bin), the segments in sorted order, and within one
    # segment the groups are cut only between members, once they reach 10 rows.
    meta = pq.ParquetFile(pack_file).metadata
    names = meta.schema.names
    seen = []
    for g in range(meta.num_row_groups):
        st = [meta.row_group(g).column(names.index(c)).statistics for c in ("protocol", "distance_bin")]
        assert all(s.min == s.max for s in st), g
        seen.append((st[0].min, st[1].min))
    assert seen == sorted(seen) and set(seen) == {(p, b) for p in _PROTOCOLS for b in _BINS}
    members = packs.read_index(root, "matches")["model=pp@1"].members
    assert members[f"{6:02d}" + "e" * 62] == ((len(before), len(before)),), "an empty member stays a member"
    # Nine values shuffled, then three again (one of them may continue the shuffled last run).
    assert len(members[f"{2:02d}" + "e" * 62]) >= len(_PROTOCOLS) * len(_BINS) + 2, "interleaved: a value twice"
    ends = {b for ranges in members.values() for _, b in ranges}
    starts = np.cumsum([0] + [meta.row_group(g).num_rows for g in range(meta.num_row_groups)]).tolist()
    for g in range(meta.num_row_groups):
        assert starts[g + 1] in ends, "a group ends where a member's run ends"
        last_of_segment = g + 1 == meta.num_row_groups or seen[g] != seen[g + 1]
        assert meta.row_group(g).num_rows >= 10 or last_of_segment, g


def test_reading_a_clustered_pack_in_id_order_decodes_each_group_once(clustered: tuple[Path, dict[str, object]],
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    root, parts = clustered
    monkeypatch.setattr(packs, "TARGET_GROUP_ROWS", 90)
    monkeypatch.setattr(packs, "MIN_CLUSTERED_GROUP_ROWS", 10)
    packs.compact(root, ["matches"], min_loose=1)
    decoded: list[int] = []
    real = pq.ParquetFile.read_row_group

    def counting(self: pq.ParquetFile, i: int, *args: object, **kwargs: object) -> object:
        decoded.append(i)
        return real(self, i, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting)
    reader = packs.Reader("matches", ["protocol", "row_idx"])
    where = packs.locations(root, "matches")
    for eid in sorted(parts):
        reader.read(where[eid])
    (pack_file,) = table_files(root, "matches")
    assert sorted(decoded) == list(range(pq.ParquetFile(pack_file).metadata.num_row_groups))


def test_an_index_of_one_range_per_member_reads_as_before(loose: Path) -> None:
    """Stores packed before clustering hold ``[start, stop]`` per member: the same members, the same rows."""
    packs.compact(loose, ["frames"], min_loose=1)
    path = pack_index_path(loose, "frames")
    new = packs.read_index(loose, "frames")
    before = _members(loose)["frames"]
    old = {part: {"file": p.file, "members": {m: list(r[0]) for m, r in p.members.items()}}
           for part, p in new.items()}
    path.write_bytes(orjson.dumps(old))
    assert packs.read_index(loose, "frames") == new
    assert _members(loose)["frames"] == before


def test_a_pack_of_the_old_layout_is_clustered_by_the_next_compaction(
        clustered: tuple[Path, dict[str, object]], monkeypatch: pytest.MonkeyPatch) -> None:
    """A store packed before ``matches`` was clustered: the next compaction writes its packs again,
    clustered, under a new name (the index describes the old file until it is written), with nothing loose."""
    from loopgap.store import schemas

    root, parts = clustered
    plain = dataclasses.replace(schemas.TABLES["matches"], cluster_by=())
    monkeypatch.setitem(schemas.TABLES, "matches", plain)
    packs.compact(root, ["matches"], min_loose=1)
    old = packs.read_index(root, "matches")["model=pp@1"]
    assert old.cluster_by == () and all(len(r) == 1 for r in old.members.values())
    monkeypatch.undo()
    assert packs.compact(root, ["matches"]) == 1
    new = packs.read_index(root, "matches")["model=pp@1"]
    assert new.cluster_by == ("protocol", "distance_bin") and new.file != old.file
    assert [f.name for f in table_files(root, "matches")] == [new.file]
    where = packs.locations(root, "matches")
    assert {eid: packs.read(where[eid], "matches").to_pylist() for eid in parts} == parts
    assert packs.compact(root, ["matches"]) == 0, "clustered now: nothing to do"
