"""``recompute`` over packed tables (loopgap.store.packs) computes what it computes over loose parts.

The oracle is the same study recomputed with packing turned off: every derived table must hold the same rows,
after a first run, after a metric-configuration change with ``--jobs 2`` (every episode's rows leave their packs
and come back; workers read their inputs from packs), and after an episode is replaced (its derived rows leave
the packs).
"""

from __future__ import annotations

import dataclasses
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from loopgap.config import AppConfig, CorrelateConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline.runner import recompute
from loopgap.store import open_store, packs
from loopgap.store.layout import is_pack, table_files
from loopgap.store.schemas import DERIVED_TABLES, TABLES

# One method on two outcomes with few resamples: packing is under test, and the correlations of the full
# configuration were most of each recompute's time (tests/pipeline/test_correlate.py checks the statistics).
CFG = AppConfig(correlate=CorrelateConfig(n_resamples=100, methods=("pearson",), outcomes=("DS", "collisions")))
OTHER = dataclasses.replace(CFG, metrics=dataclasses.replace(CFG.metrics, max_range_m=40.0))
pytestmark = pytest.mark.filterwarnings("ignore::loopgap.pipeline.stats.UndefinedCorrelationWarning")


def _rows(root: Path) -> dict[str, list[object]]:
    """Every table's rows in a canonical order (floats exact): what two stores must agree on."""
    store = open_store(root)
    out = {}
    for t in TABLES:
        cols = [c for c in store.table(t).collect_schema().names() if c not in ("ingested_at",)]
        out[t] = store.table(t).select(cols).collect().sort(cols, nulls_last=True).rows()
    return out


@pytest.fixture
def pair(study_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[..., None]:
    """``step(fn)`` runs ``fn(root)`` on a packed copy of the study (MIN_LOOSE 1) and on a loose one (packing
    off), then checks both hold the same rows and the packed copy holds packs only."""
    loose = Path(shutil.copytree(study_store, tmp_path / "loose"))

    def step(fn: Callable[[Path], object]) -> None:
        monkeypatch.setattr(packs, "MIN_LOOSE", 1)
        fn(study_store)
        monkeypatch.setattr(packs, "MIN_LOOSE", 10**9)
        fn(loose)
        assert _rows(study_store) == _rows(loose)
        for t in DERIVED_TABLES:
            if t in packs.PACKED_TABLES:
                assert all(is_pack(f) for f in table_files(study_store, t)), t
                assert not any(is_pack(f) for f in table_files(loose, t)), t

    return step


def test_recompute_over_packs_equals_recompute_over_loose_parts(pair: Callable[..., None],
                                                                write_study_episode: Callable[..., None],
                                                                tmp_path: Path) -> None:
    pair(lambda root: recompute(root, CFG))
    # A configuration change recomputes every episode: each one's rows leave their packs and come back.
    pair(lambda root: recompute(root, OTHER, jobs=2))

    logs = tmp_path / "new-logs"
    logs.mkdir()
    # Model 0's route 1 recorded again (here without its outcome): a replacement, so the old episode's derived
    # rows must leave model 0's packs.
    write_study_episode(logs / "route01_rep0.mcap", 0, 1, outcome=False)

    def replace(root: Path) -> None:
        assert ingest_paths([logs], root, replace=True, jobs=1).count("replaced") == 1
        report = recompute(root, OTHER)
        assert len(report.plan.removed) == 1 and report.computed == 1

    pair(replace)


def test_cli_recompute_says_what_it_packed(study_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from click.testing import CliRunner

    from loopgap.cli import cli

    toml = tmp_path / "loopgap.toml"
    toml.write_text("[correlate]\nn_resamples = 100\nmethods = ['pearson']\noutcomes = ['DS', 'collisions']\n"
                    "[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n")
    monkeypatch.setattr(packs, "MIN_LOOSE", 3)  # the study has 3 episodes per model
    res = CliRunner().invoke(cli, ["--config", str(toml), "recompute", "--store", str(study_store)])
    assert res.exit_code == 0, res.output
    # 5 models x 10 partitioned tables; model_metrics and correlations are one file each.
    assert "packed 50 table partition(s) (their parts merged into one file each)" in res.output
    res = CliRunner().invoke(cli, ["--config", str(toml), "recompute", "--store", str(study_store)])
    assert "packed" not in res.output, "nothing left to pack"
    res = CliRunner().invoke(cli, ["status", "--store", str(study_store)])
    assert re.search(r"│ frames +│ +300 │ 5 packs │", res.output), res.output


def test_the_aggregate_decodes_each_matches_row_group_once(study_store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The aggregate stage reads every episode's matches from the packs in storage order: with the models'
    packs clustered into small groups, each group is decoded once. In episode-id order (hashes: the models in
    turn) every group was decoded several times, 101 of the stage's 110 s on a Longest6-scale store."""
    import pyarrow.parquet as pq

    from loopgap.pipeline.runner import build_aggregates

    monkeypatch.setattr(packs, "MIN_LOOSE", 1)
    monkeypatch.setattr(packs, "MIN_CLUSTERED_GROUP_ROWS", 64)  # many groups per pack, as at scale
    monkeypatch.setattr(packs, "TARGET_GROUP_ROWS", 64)
    recompute(study_store, CFG)
    files = table_files(study_store, "matches")
    assert len(files) > 1 and all(is_pack(f) for f in files)
    groups = sum(pq.ParquetFile(f).metadata.num_row_groups for f in files)
    decoded: list[tuple[str, int]] = []
    real = pq.ParquetFile.read_row_group

    def counting(self: pq.ParquetFile, i: int, *args: object, **kwargs: object) -> object:
        decoded.append((str(self.metadata.num_rows), i))
        return real(self, i, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting)
    build_aggregates(study_store, CFG)
    assert len(decoded) == groups > 2 * len(files)


def test_the_episode_stages_decode_each_input_row_group_once(study_store: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-episode stages read their inputs in storage order through one reader per table: with the base
    tables packed into small groups, a recompute of every episode decodes each of their groups once, where a
    read per episode decoded each group once per member it holds."""
    import pyarrow.parquet as pq

    monkeypatch.setattr(packs, "MIN_LOOSE", 1)
    monkeypatch.setattr(packs, "TARGET_GROUP_ROWS", 250)  # groups of two or three of a model's episodes
    recompute(study_store, CFG)
    inputs = ("ground_truth", "detections", "waypoints")
    groups = {t: sum(pq.ParquetFile(f).metadata.num_row_groups for f in table_files(study_store, t)) for t in inputs}
    assert all(is_pack(f) for t in inputs for f in table_files(study_store, t))
    decoded: list[tuple[str, int]] = []
    real = packs.Reader._group

    def counting(self: packs.Reader, path: Path, part: pq.ParquetFile, g: int, columns: list[str]) -> object:
        if (path, g) not in self._groups:
            decoded.append((str(path), g))
        return real(self, path, part, g, columns)

    monkeypatch.setattr(packs.Reader, "_group", counting)
    report = recompute(study_store, OTHER, jobs=1)  # another max_range_m: every episode is matched again
    assert report.computed == len(open_store(study_store).table("episodes").collect())
    for t in inputs:
        mine = [d for d in decoded if f"/{t}/" in d[0]]
        assert len(mine) == len(set(mine)) == groups[t], t
    assert sum(groups.values()) < 3 * len(report.plan.tasks), "groups shared by episodes, as at scale"
