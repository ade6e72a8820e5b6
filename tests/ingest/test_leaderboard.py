"""CARLA leaderboard 1.0 results JSON, in the layout checkpoint_tools writes (json.dump indent=4, sort_keys)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from loopgap.ingest import ingest_paths
from loopgap.ingest.leaderboard import parse_leaderboard
from loopgap.store import open_store

KEYS = ("collisions_layout", "collisions_pedestrian", "collisions_vehicle", "outside_route_lanes", "red_light",
        "route_dev", "route_timeout", "stop_infraction", "vehicle_blocked")


def _record(route: int, index: int, ds: float, rc: float, ip: float, status: str = "Completed",
            **infractions: int) -> dict[str, Any]:
    inf = {k: [f"Agent collided against object with type=vehicle and id={i}" for i in range(infractions.get(k, 0))]
           for k in KEYS}
    return {"index": index, "infractions": inf, "meta": {"duration_game": 120.5, "duration_system": 300.0,
                                                         "route_length": 1000.0},
            "route_id": f"RouteScenario_{route}", "scores": {"score_composed": ds, "score_penalty": ip,
                                                             "score_route": rc}, "status": status}


def results_json() -> dict[str, Any]:
    records = [
        _record(0, 0, 60.0, 100.0, 0.6, collisions_vehicle=1),
        # 0.5 * 0.65 = 0.325 -> DS 50 * 0.325 = 16.25
        _record(1, 1, 16.25, 50.0, 0.325, "Failed - Agent got blocked", collisions_pedestrian=1,
                collisions_layout=1, vehicle_blocked=1),
        _record(0, 2, 100.0, 100.0, 1.0),  # route 0 again: repetition 1
    ]
    return {"_checkpoint": {
        # Per-km figures here are deliberately wrong (the transfuser/PlanT bug); they must not be used.
        "global_record": {"index": -1, "route_id": -1, "status": "Failed",
                          "infractions": {k: 0.001 for k in KEYS},
                          "scores": {"score_composed": 1.0, "score_penalty": 1.0, "score_route": 1.0},
                          "scores_std_dev": {"score_composed": 0.0, "score_penalty": 0.0, "score_route": 0.0},
                          "meta": {"exceptions": [["RouteScenario_1", 1, "Failed - Agent got blocked"]],
                                   "total_length": 3000.0, "duration_game": 361.5, "duration_system": 900.0}},
        "progress": [3, 3], "records": records},
        "entry_status": "Finished", "eligible": True, "sensors": ["carla_lidar"],
        "labels": ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty",
                   "Collisions with pedestrians", "Collisions with vehicles", "Collisions with layout",
                   "Red lights infractions", "Stop sign infractions", "Off-road infractions", "Route deviations",
                   "Route timeouts", "Agent blocked"],
        "values": ["58.750", "83.333", "0.642", "0.001", "0.001", "0.001", "0.000", "0.000", "0.000", "0.000",
                   "0.000", "0.001"]}


def test_parse_one_row_per_record_with_collisions_summed() -> None:
    table, summary = parse_leaderboard(results_json(), "r.json", "pp@1", "h", 0)
    rows = table.to_pylist()
    assert [(r["route_id"], r["repetition"]) for r in rows] == [("RouteScenario_0", 0), ("RouteScenario_1", 0),
                                                                ("RouteScenario_0", 1)]
    assert [r["collisions"] for r in rows] == [1, 2, 0]
    assert rows[1]["collisions_static"] == 1 and rows[1]["blocked"] == 1
    assert rows[1]["driving_score"] == 16.25 and rows[1]["route_completion"] == 50.0
    # Global DS = mean of per-route DS = (60 + 16.25 + 100) / 3 = 58.75 (not mean RC x mean IS).
    assert summary.driving_score == pytest.approx(58.75)
    # km driven = 1.0 + 0.5 + 1.0 = 2.5; 3 collisions -> 1.2 per km.
    assert summary.km_driven == pytest.approx(2.5)
    assert summary.collisions_per_km == pytest.approx(1.2)


def test_import_matches_ingested_episodes(tmp_path: Path, make_episode: Any) -> None:
    model_dir = tmp_path / "runs" / "pointpillars@80h"
    model_dir.mkdir(parents=True)
    make_episode(model_dir / "route0.mcap", route_id=0)
    (model_dir / "results.json").write_text(json.dumps(results_json(), indent=4, sort_keys=True))
    (model_dir / "params.json").write_text('{"lr": 0.1}')
    report = ingest_paths([tmp_path / "runs"], tmp_path / "store")
    actions = {Path(f.path).name: f.action for f in report.files}
    assert actions == {"route0.mcap": "ingested", "results.json": "ingested", "params.json": "ignored"}
    store = open_store(tmp_path / "store")
    rows = store.sql("select o.route_id, o.repetition, o.episode_id = e.episode_id as matched, o.collisions "
                     "from outcomes o left join episodes e on o.episode_id = e.episode_id "
                     "where o.origin = 'leaderboard' order by o.route_id, o.repetition").to_pylist()
    # The log's route index 0 and the leaderboard's RouteScenario_0 are one route (loopgap.routes).
    assert rows == [{"route_id": "RouteScenario_0", "repetition": 0, "matched": True, "collisions": 1},
                    {"route_id": "RouteScenario_0", "repetition": 1, "matched": None, "collisions": 0},
                    {"route_id": "RouteScenario_1", "repetition": 0, "matched": None, "collisions": 2}]
    assert store.sql("select distinct model from outcomes").to_pylist() == [{"model": "pointpillars@80h"}]
    lb = next(f for f in report.files if f.kind == "leaderboard")
    assert "DS 58.750" in lb.notes[0] and "1 of 3 records matched" in lb.notes[1]


def test_model_flag_and_bad_records(tmp_path: Path) -> None:
    doc = results_json()
    (tmp_path / "a.json").write_text(json.dumps(doc))
    report = ingest_paths([tmp_path / "a.json"], tmp_path / "s", model="cp@9")
    assert report.files[0].model == "cp@9"
    doc["_checkpoint"]["records"][1]["route_id"] = "Route7"
    (tmp_path / "b.json").write_text(json.dumps(doc))
    (tmp_path / "c.json").write_text("{not json")
    bad = ingest_paths([tmp_path / "b.json", tmp_path / "c.json"], tmp_path / "s")
    assert [f.action for f in bad.files] == ["quarantined", "quarantined"]
    assert "record 1: route_id 'Route7'" in bad.files[0].error
    assert "not valid JSON" in bad.files[1].error


def test_string_route_ids_end_to_end_with_the_leaderboard(tmp_path: Path, make_episode: Any) -> None:
    """Logs named by the leaderboard's route names, and one by an eval set's name: the leaderboard's records
    pair with the logs of the same name, the outcome view has one row per episode, and every loopgap listing
    sorts the routes naturally (RouteScenario_2 before RouteScenario_10), joins included."""
    from loopgap.config import AppConfig
    from loopgap.pipeline.runner import recompute
    from loopgap.queries import run_named

    model_dir = tmp_path / "runs" / "pointpillars@80h"
    model_dir.mkdir(parents=True)
    for k, route in enumerate(("RouteScenario_10", "RouteScenario_2", "route_a")):
        make_episode(model_dir / f"ep{k}.mcap", route_id=route, seed=k, driving_score=10.0 * (k + 1))
    doc = results_json()
    doc["_checkpoint"]["records"] = [
        {**_record(0, 0, 30.0, 100.0, 0.3, collisions_vehicle=2), "route_id": "RouteScenario_10"},
        {**_record(0, 1, 70.0, 100.0, 0.7), "route_id": "RouteScenario_2_rep0"},
        {**_record(0, 2, 90.0, 100.0, 0.9), "route_id": "RouteScenario_2_rep1"},  # no such log
    ]
    (model_dir / "results.json").write_text(json.dumps(doc))
    root = tmp_path / "store"
    ingest_paths([tmp_path / "runs"], root)
    store = open_store(root)
    rows = store.sql("select o.route_id, o.repetition, o.episode_id is not null as matched, o.driving_score "
                     "from outcomes o where o.origin = 'leaderboard' "
                     "order by route_key(o.route_id), o.repetition").to_pylist()
    assert rows == [{"route_id": "RouteScenario_2", "repetition": 0, "matched": True, "driving_score": 70.0},
                    {"route_id": "RouteScenario_2", "repetition": 1, "matched": False, "driving_score": 90.0},
                    {"route_id": "RouteScenario_10", "repetition": 0, "matched": True, "driving_score": 30.0}]
    # One outcome per episode: the leaderboard's over the log's; route_a has only its log's.
    won = store.sql("select e.route_id, o.origin, o.driving_score from episodes e join outcome o "
                    "using (model, route_id, repetition) order by route_key(e.route_id)").to_pylist()
    assert won == [{"route_id": "RouteScenario_2", "origin": "leaderboard", "driving_score": 70.0},
                   {"route_id": "RouteScenario_10", "origin": "leaderboard", "driving_score": 30.0},
                   {"route_id": "route_a", "origin": "log", "driving_score": 30.0}]
    report = recompute(root, AppConfig(), jobs=1)
    assert report.computed == 3
    per_route = run_named(root, "metric_vs_ds", {"metric": "AP", "class": "all", "distance_bin": "all"})
    assert per_route.column("route_id").to_pylist() == ["RouteScenario_2", "RouteScenario_10", "route_a"]
    assert per_route.column("DS").to_pylist() == [70.0, 30.0, 30.0]
    worst = run_named(root, "worst_routes", {"n": 3})
    assert worst.column("route_id").to_pylist() == ["RouteScenario_10", "route_a", "RouteScenario_2"], \
        "DS 30 twice: natural order breaks the tie"
