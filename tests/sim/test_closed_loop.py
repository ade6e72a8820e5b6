"""Closed-loop behaviour over several seeds: perception quality must show in the driving outcome."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import orjson
import pytest

from loopgap.config import AgentConfig, SimConfig
from loopgap.logs import read_log, validate_file
from loopgap.sim import simulate_study
from loopgap.sim.study import SimulationResult

#: Whole studies, end to end through the simulator: in ``make test``, left out by ``-m "not slow"``.
pytestmark = pytest.mark.slow

SEEDS = (0, 1)
MODELS = "perfect,poor,blind,ghosts"


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> list[SimulationResult]:
    out = tmp_path_factory.mktemp("closed_loop")
    # No jaywalkers: the last test checks that cautious pedestrians are never hit.
    sim = dataclasses.replace(SimConfig(), jaywalkers=0.0)
    return [
        simulate_study(out / f"seed{s}", models=MODELS, routes=3, route_length_m=100.0, seed=s, jobs=1, sim=sim)
        for s in SEEDS
    ]


def _per_model(studies: list[SimulationResult], attr: str) -> dict[str, float]:
    vals: dict[str, list[float]] = {}
    for st in studies:
        for e in st.episodes:
            vals.setdefault(e.model, []).append(float(getattr(e, attr)))
    return {m: float(np.mean(v)) for m, v in vals.items()}


def test_perfect_beats_poor_in_driving_score(studies: list[SimulationResult]) -> None:
    ds = _per_model(studies, "driving_score")
    assert ds["perfect"] > ds["poor"]
    assert ds["perfect"] > ds["blind"]


def test_blind_detector_collides(studies: list[SimulationResult]) -> None:
    for st in studies:
        blind = sum(e.collisions_vehicle for e in st.episodes if e.model == "blind")
        perfect = sum(e.collisions_vehicle for e in st.episodes if e.model == "perfect")
        assert blind >= 1
        assert blind > perfect


def test_false_positives_only_lose_route_completion(studies: list[SimulationResult]) -> None:
    rc = _per_model(studies, "route_completion")
    assert rc["perfect"] == 100.0
    assert rc["ghosts"] < 80.0
    statuses = {e.status for st in studies for e in st.episodes if e.model == "ghosts"}
    assert statuses & {"Failed - Agent got blocked", "Failed - Agent timed out"}


def test_all_logs_valid(studies: list[SimulationResult]) -> None:
    files = [f for st in studies for f in st.files]
    assert len(files) == len(SEEDS) * 4 * 3
    for f in files:
        report = validate_file(f)
        assert report.ok, (f, report.errors[:3])


def test_outcome_matches_logged_events(studies: list[SimulationResult]) -> None:
    # The outcome is the product of the logged events' penalties times RC; nothing else feeds it.
    for e in studies[0].episodes:
        log = read_log(e.path, topics=("/events", "/episode/outcome"))
        events = [orjson.loads(m.data) for m in log.messages if m.topic == "/events"]
        outcome = next(orjson.loads(m.data) for m in log.messages if m.topic == "/episode/outcome")
        penalty = float(np.prod([ev["penalty"] for ev in events])) if events else 1.0
        assert outcome["infraction_penalty"] == pytest.approx(penalty)
        assert outcome["driving_score"] == pytest.approx(outcome["route_completion"] * penalty)
        n_coll = sum(ev["type"].startswith("collision_") for ev in events)
        assert n_coll == e.collisions
        assert events[-1]["type"] in ("route_completed", "blocked", "timeout", "route_deviation")


def test_file_layout(studies: list[SimulationResult]) -> None:
    root = Path(studies[0].out_dir)
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.mcap")) == sorted(
        f"{m}/route{r:02d}_rep0.mcap" for m in MODELS.split(",") for r in range(3)
    )


def test_seeing_pedestrians_avoids_hitting_them(tmp_path: Path) -> None:
    # With every pedestrian a jaywalker (stepping out timed to meet the ego), PlanT's default of seeing
    # vehicles only makes even a perfect detector's ego hit them; with pedestrians visible it yields.
    sim = dataclasses.replace(SimConfig(), jaywalkers=1.0)

    def ped_hits(classes: tuple[str, ...]) -> int:
        res = simulate_study(tmp_path / "_".join(classes), models="perfect", routes=3, route_length_m=150.0,
                             jobs=1, sim=sim, agent=AgentConfig(planner_classes=classes))
        return sum(e.collisions_pedestrian for e in res.episodes)

    assert ped_hits(("car",)) >= 1
    assert ped_hits(("car", "pedestrian")) == 0


def test_cautious_pedestrians_are_not_hit(studies: list[SimulationResult]) -> None:
    # By default pedestrians cross only when they can clear the lane before an ego at the speed limit.
    assert sum(e.collisions_pedestrian for st in studies for e in st.episodes if e.model == "perfect") == 0
