"""Every table folder of a recomputed store opens in pandas, pyarrow, polars and DuckDB with default arguments.

Here, not under tests/store, because it needs every table filled, the derived ones too: logs of every topic
(the shared builder's ``make_episode``), ingested and recomputed. Model names with characters a directory
name percent-encodes (``/``, ``%``, a space) check that every reader decodes them as loopgap writes them.
Each reader must see every row and, where the table is partitioned, the same models as loopgap's reader.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import duckdb
import pandas as pd
import polars as pl
import pyarrow.dataset as ds
import pytest

from loopgap.config import AppConfig, CorrelateConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline.runner import recompute
from loopgap.pipeline.stats.results import UndefinedCorrelationWarning
from loopgap.store import open_store
from loopgap.store.layout import table_dir
from loopgap.store.schemas import TABLES


def _readers(folder: Path) -> dict[str, tuple[int, list[str]]]:
    """Per reader: rows, and the sorted distinct models (empty where the table has no model column)."""
    frame = pd.read_parquet(folder)
    arrow = ds.dataset(folder, partitioning="hive").to_table()
    lazy = pl.scan_parquet(folder)
    rel = duckdb.sql(f"select * from read_parquet('{folder}/**/*.parquet', hive_partitioning = true)")

    def models(values: list[object]) -> list[str]:
        return sorted({str(v) for v in values})

    out = {
        "pandas": (len(frame), models(frame["model"].tolist()) if "model" in frame else []),
        "pyarrow": (arrow.num_rows, models(arrow.column("model").to_pylist()) if "model" in arrow.schema.names
                    else []),
        "polars": (lazy.select(pl.len()).collect().item(),
                   models(lazy.select("model").collect()["model"].to_list())
                   if "model" in lazy.collect_schema() else []),
        "duckdb": (rel.aggregate("count(*)").fetchall()[0][0],
                   models([r[0] for r in rel.select("model").fetchall()]) if "model" in rel.columns else []),
    }
    return out


MODELS = ("pointpillars@36h", "odd/name@1", "100%@2", "with space@3")


@pytest.fixture(scope="module")
def every_table(tmp_path_factory: pytest.TempPathFactory, make_episode: Callable[..., object]) -> Path:
    logs = tmp_path_factory.mktemp("every_table_logs")
    for i, model in enumerate(MODELS):
        for route in range(2):
            make_episode(logs / f"m{i}r{route}.mcap", model=model, route_id=route, seed=10 * i + route, frames=20,
                         driving_score=float(30 + 15 * i + 5 * route))
    root = tmp_path_factory.mktemp("every_table") / "store"
    assert ingest_paths([logs], root, jobs=1).quarantined == 0
    # The builder's episodes drive alike apart from DS, so most correlations are undefined; that is not
    # what this test is about, only that the correlations table gets rows.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedCorrelationWarning)
        recompute(root, AppConfig(correlate=CorrelateConfig(n_resamples=50)))
    return root


@pytest.mark.parametrize("table", list(TABLES))
def test_every_reader_reads_the_table_folder(table: str, every_table: Path) -> None:
    root = every_table
    folder = table_dir(root, table)
    ours = open_store(root).table(table).collect()
    assert ours.height > 0, f"the fixture left {table} empty: the test would prove nothing"
    want_models = sorted(set(ours["model"].to_list())) if "model" in ours.columns else []
    if "model" in ours.columns:
        assert want_models == sorted(MODELS)
    for reader, (rows, models) in _readers(folder).items():
        assert rows == ours.height, (reader, table)
        assert models == want_models, (reader, table)
