"""The demo's pipeline end to end on a reduced study: its store and its report, numbers checked.

The full demo (16 models x 12 routes) runs in ``make demo``; here the same ``run_demo`` call drives 5 models
over 3 short routes, so the suite stays fast.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import polars as pl
import pytest
import scipy.stats

from loopgap.config import AppConfig, CorrelateConfig
from loopgap.demo import run_demo
from loopgap.pipeline.stats import UndefinedCorrelationWarning
from loopgap.store import open_store

#: One of the suite's end-to-end files: in ``make test``, left out by ``-m "not slow"`` for a quick loop.
pytestmark = pytest.mark.slow

MODELS = ["perfect", "poor", "pointpillars@36h", "pvrcnnpp@72h", "second@72h"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    cfg = AppConfig(correlate=CorrelateConfig(n_resamples=200))
    out = tmp_path_factory.mktemp("demo")
    # Short routes: every model may complete them all, making RC constant (a legitimate warning).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedCorrelationWarning)
        return run_demo(out, cfg, jobs=1, sizes={"models": MODELS, "routes": 3, "route_length_m": 120.0})


def test_every_step_ran(demo) -> None:  # noqa: ANN001
    assert len(demo.simulation.files) == 15
    assert all(r.ok for r in demo.validation)
    assert demo.ingest.count("ingested") == 15 and demo.ingest.quarantined == 0
    assert demo.recompute.computed == 15 and demo.recompute.models == 5
    assert set(demo.seconds) == {"simulate", "validate", "ingest", "recompute", "report"}


def test_report_files(demo) -> None:  # noqa: ANN001
    out = demo.report.out_dir
    for name in ("report.html", "table1.md", "table1.csv", "table1.json", "ablation.md", "inverse_distance.md"):
        assert (out / name).is_file(), name
    for fig in ("correlation_summary", "summary_bars", "scatter_grid"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000
        assert (out / "figures" / f"{fig}.svg").is_file()
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Table 1" in html


def test_report_numbers_come_from_the_store(demo) -> None:  # noqa: ANN001
    store = open_store(demo.out_dir / "store")
    mm = store.table("model_metrics").filter(
        (pl.col("class") == "all") & (pl.col("distance_bin") == "all") & (pl.col("aggregation") != "pooled")
    ).collect()

    def vector(metric: str) -> np.ndarray:
        return mm.filter(pl.col("metric") == metric).sort("model")["value"].to_numpy()

    table1 = {row["metric"]: row for row in json.loads((demo.report.out_dir / "table1.json").read_text())["rows"]}
    for metric in ("NDS", "AP", "AOS", "ADE", "FDE"):
        for outcome, key in (("DS", "DS"), ("collisions", "collisions")):
            r = scipy.stats.pearsonr(vector(metric), vector(outcome)).statistic
            assert table1[metric][f"r_{key}"] == pytest.approx(r, abs=1e-12)
            assert table1[metric][f"abs_r_{key}"] == pytest.approx(abs(r), abs=1e-12)
    csv = (demo.report.out_dir / "table1.csv").read_text()
    assert f"{table1['NDS']['abs_r_DS']:.3f}" in csv


def test_perfect_perception_beats_poor(demo) -> None:  # noqa: ANN001
    store = open_store(demo.out_dir / "store")
    nds = store.sql_polars("select model, value from model_metrics where metric = 'NDS' and class = 'all' and "
                           "distance_bin = 'all' and aggregation = 'route_mean'")
    by = dict(nds.iter_rows())
    assert by["perfect"] > by["poor"]
