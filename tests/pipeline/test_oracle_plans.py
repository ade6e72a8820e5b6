"""Issue 5 acceptance: perfect perception gives ADE = FDE = 0 on a simulator log driven with ground truth as
perception; a real detector profile does not."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from loopgap.config import AppConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline import stages
from loopgap.sim import simulate_study
from loopgap.store import open_store


@pytest.fixture(scope="module")
def oracle_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("oracle")
    simulate_study(root / "logs", models=["oracle", "pointpillars@36h"], routes=1, route_length_m=150.0, jobs=1)
    ingest_paths([root / "logs"], root / "store", jobs=1)
    return root / "store"


def _episode_metrics(store_root: Path, model: str) -> dict[tuple[str, str, str], float]:
    store = open_store(store_root)
    eid = store.table("episodes").filter(pl.col("model") == model).collect()["episode_id"][0]

    def part(name: str) -> pl.DataFrame:
        return store.table(name).filter(pl.col("episode_id") == eid).collect()

    cfg = AppConfig().metrics
    # The pipeline's own two stages: match, then the metrics summarised from the stored matches.
    matches = stages.match_stage(episode_id=eid, model=model, route_id="RouteScenario_0",
                                 ground_truth=part("ground_truth").to_arrow(),
                                 detections=part("detections").to_arrow(), cfg=cfg)
    rows = pl.from_arrow(stages.metrics_stage(episode_id=eid, model=model, route_id="RouteScenario_0",
                                              matches=matches,
                                              waypoints=part("waypoints").to_arrow(), cfg=cfg))
    assert isinstance(rows, pl.DataFrame)
    return {(r["metric"], r["class"], r["distance_bin"]): r["value"] for r in rows.iter_rows(named=True)}


def test_ground_truth_as_perception_gives_zero_ade_fde(oracle_store: Path) -> None:
    m = _episode_metrics(oracle_store, "oracle")
    assert m[("ADE", "all", "all")] == 0.0
    assert m[("FDE", "all", "all")] == 0.0
    # Its detections are the perfect profile's: every ground truth found where it is.
    assert m[("ATE", "car", "all")] == pytest.approx(0.0, abs=1e-9)


def test_a_real_profile_plans_differently(oracle_store: Path) -> None:
    m = _episode_metrics(oracle_store, "pointpillars@36h")
    assert m[("ADE", "all", "all")] > 0.0
    assert m[("FDE", "all", "all")] > 0.0
