"""What the closed loop must be able to express (issue 10), on constructed situations and small studies:
one continuous contact counts once, false positives cost route completion, outcomes come only from driving."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from loopgap.agent.planner import PlannerConfig, RulePlanner
from loopgap.config import AgentConfig, SimConfig
from loopgap.sim import episode as episode_mod
from loopgap.sim import simulate_study
from loopgap.sim.detector import DetectorProfile, get_profile
from loopgap.sim.episode import EpisodeSpec, run_route_batch
from loopgap.sim.routes import CONTROL_NONE, CONTROL_STOP, make_route
from loopgap.sim.study import _rule_planner  # the scripted planner a study drives with (1.2x faster)
from loopgap.sim.traffic import KIND_LEAD, KIND_PARKED, PARKING_OFFSET_M, make_traffic

SRC = Path(__file__).resolve().parents[2] / "src" / "loopgap"
SIM = dataclasses.replace(SimConfig(), jaywalkers=0.0)


def _lone_parked_car(route_len: float, s_car: float, offset: float, kind: int = KIND_PARKED,  # type: ignore[no-untyped-def]
                     control: int = CONTROL_NONE):
    """A straight, uncontrolled route whose only actor is a car standing at ``s_car``, ``offset`` left of the
    centre (no followers: the schedule is pushed past the episode). ``kind``: a parked car (a static mesh in
    CARLA's towns) or a stopped lead vehicle (an actor)."""
    route = make_route(0, route_len, seed=0)
    route = dataclasses.replace(route, junction_control=np.full(route.junction_s.size, control))
    frames = int((SIM.timeout_s_per_m * route_len + SIM.timeout_offset_s) * SIM.hz) + 2
    t = make_traffic(route, 0, frames, 0.1, 0.0)
    n = 1
    fol = dataclasses.replace(t.followers, delay_s=np.full(t.followers.count, 1e9))
    return route, dataclasses.replace(
        t, cls=np.zeros(n, np.int64), size=np.array([[4.6, 2.0, 1.5]]), kind=np.array([kind]), n_path=n,
        path_offset=np.array([offset]), path_reverse=np.zeros(n, bool), s_table=np.full((frames, n), s_car),
        v_table=np.zeros((frames, n)), p0=np.zeros((0, 2)), u=np.zeros((0, 2)), speed=np.zeros(0),
        path_len=np.zeros(0), trigger_s=np.zeros(0), conflict_s=np.zeros(0), gap_accept=np.zeros(0, bool),
        clear_s=np.zeros(0), ghost_xy=np.zeros((0, 2)), ghost_yaw=np.zeros(0), ghost_size=np.zeros((0, 3)),
        ghost_cls=np.zeros(0, np.int64), followers=fol)


@pytest.mark.parametrize(("kind", "counted", "penalty"), [
    # A stopped car is an actor: CollisionTest remembers its id, and the registered location does the rest.
    (KIND_LEAD, "collisions_vehicle", 0.60),
    # A parked car is a static mesh of the town: a fake actor "static.vehicle" with id 0, never the last id,
    # so only the registered location keeps a standing ego from counting again.
    (KIND_PARKED, "collisions_static", 0.65),
])
def test_a_pinned_ego_counts_one_collision(tmp_path: Path, kind: int, counted: str, penalty: float) -> None:
    # A blind detector drives into a car standing in the middle of its lane and stays against it until it is
    # blocked (48 s at 400 m): one continuous contact, counted once by CollisionTest's rules.
    route, traffic = _lone_parked_car(400.0, 60.0, 0.0, kind)
    spec = EpisodeSpec("blind", 0, tmp_path / "pinned.mcap")
    (out,) = run_route_batch(route, traffic, [spec], seed=0, sim=SIM, agent=AgentConfig(), planner=_rule_planner())
    assert out.status == "Failed - Agent got blocked"
    counts = {name: getattr(out, name) for name in ("collisions_vehicle", "collisions_pedestrian", "collisions_static")}
    assert counts == {name: int(name == counted) for name in counts}
    assert out.infraction_penalty == pytest.approx(penalty)


def test_the_planner_passes_a_badly_parked_car(tmp_path: Path) -> None:
    # A car standing 1.6 m into the ego lane: the perfect detector's ego moves left around it and completes.
    route, traffic = _lone_parked_car(200.0, 60.0, -1.45)
    spec = EpisodeSpec("perfect", 0, tmp_path / "nudge.mcap")
    (out,) = run_route_batch(route, traffic, [spec], seed=0, sim=SIM, agent=AgentConfig(), planner=_rule_planner())
    assert out.status == "Completed" and out.collisions == 0


def _outcome_message(path: Path) -> dict:  # type: ignore[type-arg]
    with path.open("rb") as f:
        (msg,) = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/episode/outcome"])]
    return msg  # type: ignore[no-any-return]


@pytest.mark.parametrize(("obey", "penalty", "ran", "infraction_penalty"), [
    # The study's PlanT knows the lights but not the stop signs: it drives through, and Longest6 lists the
    # infraction without a penalty (PlanT's statistics_manager_local.py, BENCHMARK=longest6).
    (False, 1.0, True, 1.0),
    # Leaderboard 1.0's scoring of the same drive: x 0.8 per sign.
    (False, 0.8, True, None),
    # Told about stop signs, the planner stops inside the trigger volume and nothing is counted.
    (True, 0.8, False, 1.0),
])
def test_stop_signs_follow_plants_inputs_and_the_benchmarks_penalty(
        tmp_path: Path, obey: bool, penalty: float, ran: bool, infraction_penalty: float | None) -> None:
    route, traffic = _lone_parked_car(300.0, 1e4, PARKING_OFFSET_M, control=CONTROL_STOP)
    signs = int(np.count_nonzero((route.stop_line_s > 5.0) & (route.stop_line_s < route.length_m - 5.0)))
    assert signs >= 1, "the route must pass at least one stop sign"
    sim = dataclasses.replace(SIM, stop_sign_penalty=penalty)
    spec = EpisodeSpec("perfect", 0, tmp_path / "stop.mcap")
    (out,) = run_route_batch(route, traffic, [spec], seed=0, sim=sim, agent=AgentConfig(obey_stop_signs=obey),
                             planner=_rule_planner())
    assert out.status == "Completed" and out.collisions == 0
    counted = _outcome_message(spec.path)["stop_sign"]
    assert counted == (signs if ran else 0)
    want = penalty ** counted if infraction_penalty is None else infraction_penalty
    assert out.infraction_penalty == pytest.approx(want)


@pytest.mark.slow  # 24 episodes of 300 m: most of this file's time
@pytest.mark.long
def test_more_persistent_false_positives_cost_route_completion(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    # Two profiles that differ only in their rate of persistent false positives.
    base = get_profile("pvrcnnpp@72h")
    few = dataclasses.replace(base, name="few@fp", phantom_per_km=0.2)
    many = dataclasses.replace(base, name="many@fp", phantom_per_km=6.0)
    known = {p.name: p for p in (few, many)}
    real = episode_mod.get_profile
    monkeypatch.setattr(episode_mod, "get_profile", lambda n: known.get(n) or real(n))
    rc: dict[str, list[float]] = {"few@fp": [], "many@fp": []}
    for seed in range(3):
        # run_route_batch directly: simulate_study resolves names before any episode runs.
        for rid in range(4):
            route = make_route(rid, 300.0, seed)
            frames = int((SIM.timeout_s_per_m * 300.0 + SIM.timeout_offset_s) * SIM.hz) + 2
            traffic = make_traffic(route, seed, frames, 0.1, SIM.traffic_density, SIM.jaywalkers)
            specs = [EpisodeSpec(m, 0, tmp_path / f"{m}_{seed}_{rid}.mcap") for m in known]
            for o in run_route_batch(route, traffic, specs, seed=seed, sim=SIM, agent=AgentConfig(),
                                     planner=_rule_planner()):
                rc[o.model].append(o.route_completion)
    assert np.mean(rc["many@fp"]) < np.mean(rc["few@fp"])


def test_the_driving_planner_never_receives_ground_truth(tmp_path: Path) -> None:
    # The planner is called with 2B scenes: B of perception (which drive), then B of ground truth (logged).
    # A blind detector's perception scenes must stay empty while its ground-truth scenes are not.
    calls: list[tuple[bool, bool]] = []
    inner = RulePlanner(PlannerConfig())

    def spy(route: torch.Tensor, objects: torch.Tensor, mask: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        b = route.shape[0] // 2
        calls.append((bool(mask[:b].any()), bool(mask[b:].any())))
        return inner(route, objects, mask, speed)

    route = make_route(2, 200.0, 0)
    frames = int((SIM.timeout_s_per_m * 200 + SIM.timeout_offset_s) * SIM.hz) + 2
    traffic = make_traffic(route, 0, frames, 0.1, SIM.traffic_density, 0.0)
    run_route_batch(route, traffic, [EpisodeSpec("blind", 0, tmp_path / "b.mcap")], seed=0, sim=SIM,
                    agent=AgentConfig(), planner=spy)
    assert calls and not any(p for p, _ in calls)
    assert any(g for _, g in calls)


def test_profile_parameters_are_read_only_inside_detection() -> None:
    # Outside sim/detector.py no code of the closed loop (sim/, agent/) reads a profile's error parameters:
    # outcomes can only come from the detections those parameters produce. (The metric code elsewhere has
    # its own max_range_m, a configuration value.)
    fields = {f.name for f in dataclasses.fields(DetectorProfile)} - {"name", "oracle_planner"}
    offenders = []
    for path in [*(SRC / "sim").rglob("*.py"), *(SRC / "agent").rglob("*.py")]:
        if path.name == "detector.py" and path.parent.name == "sim":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in fields:
                offenders.append(f"{path.relative_to(SRC)}:{node.lineno} .{node.attr}")
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "getattr" and len(node.args) > 1 \
                    and isinstance(node.args[1], ast.Constant) and node.args[1].value in fields:
                offenders.append(f"{path.relative_to(SRC)}:{node.lineno} getattr {node.args[1].value}")
    assert offenders == []


def test_metric_configuration_changes_no_outcome(tmp_path: Path) -> None:
    # The simulator is run through the CLI under two configurations that differ only in their metric
    # settings; every log must be byte-identical.
    from click.testing import CliRunner

    from loopgap.cli import cli

    outs = []
    for i, metrics in enumerate(("", "[metrics]\nmax_range_m = 30.0\nnusc_dist_th_m = 2.0\n")):
        cfg = tmp_path / f"c{i}.toml"
        cfg.write_text(metrics)
        out = tmp_path / f"run{i}"
        res = CliRunner().invoke(cli, ["--config", str(cfg), "simulate", "--out", str(out), "--models",
                                       "pointpillars@36h,pillarnet@72h", "--routes", "2", "--route-length", "80",
                                       "--jobs", "1"])
        assert res.exit_code == 0, res.output
        outs.append({p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*.mcap"))})
    assert outs[0] == outs[1] and len(outs[0]) == 4


def test_a_sampled_population_is_reproducible(tmp_path: Path) -> None:
    from loopgap.sim import resolve_models

    names = resolve_models(40, seed=5)
    assert len(names) == 40 and names == resolve_models(40, seed=5)
    assert resolve_models(80, seed=5)[:40] == names
    assert all(n.startswith("prior-s5-") for n in names)
    assert resolve_models(40, seed=6) != names
    runs = [simulate_study(tmp_path / f"r{i}", models=names[:2], routes=1, route_length_m=60.0, seed=5, jobs=1)
            for i in range(2)]
    a, b = (sorted(Path(r.out_dir).rglob("*.mcap")) for r in runs)
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
