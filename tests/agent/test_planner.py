"""Planner: stopping behind a stopped lead, yielding to a crossing pedestrian, batching, TorchScript."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from loopgap.agent.controller import BicycleModel, ControllerConfig, PlantController, VehicleConfig
from loopgap.agent.planner import (
    NUM_WAYPOINTS,
    ROUTE_POINTS,
    PlannerConfig,
    RulePlanner,
    TorchScriptPlanner,
    load_torchscript_planner,
)

FRONT = PlannerConfig().ego_front_m


def _straight_route(target: float = 10.0, b: int = 1) -> torch.Tensor:
    r = torch.zeros(b, ROUTE_POINTS, 3)
    r[:, :, 0] = torch.arange(ROUTE_POINTS, dtype=torch.float32)
    r[:, :, 2] = target
    return r


def _obj(x: float, y: float, yaw: float, length: float, w: float, vx: float, vy: float, cls: int) -> list[float]:
    return [x, y, yaw, length, w, vx, vy, float(cls)]


def _plan(objs: list[list[float]], speed: float, target: float = 10.0) -> torch.Tensor:
    o = torch.tensor([objs] if objs else [[[0.0] * 8]], dtype=torch.float32).reshape(1, -1, 8)
    mask = torch.tensor([[True] * len(objs)] if objs else [[False]])
    return RulePlanner()(_straight_route(target), o, mask, torch.tensor([speed]))


def _drive(objects_at: object, seconds: float, speed0: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop on a straight road along world +x: planner -> PlanT PID -> bicycle. ``objects_at(t, x)``
    returns the object rows in the ego frame; returns ego x and speed per step."""
    planner = RulePlanner()
    ctrl = PlantController(ControllerConfig(), 1)
    ego = BicycleModel(VehicleConfig(), np.zeros(1), np.zeros(1), np.zeros(1), np.array([speed0]))
    xs, vs = [], []
    dt = 0.1
    for k in range(int(seconds / dt)):
        t = k * dt
        route = _straight_route()
        route[0, :, 1] = torch.tensor(-ego.y[0], dtype=torch.float32)
        rows = objects_at(t, float(ego.x[0]))  # type: ignore[operator]
        o = torch.tensor(rows, dtype=torch.float32).reshape(1, -1, 8)
        mask = torch.ones(1, o.shape[1], dtype=torch.bool)
        wp = planner(route, o, mask, torch.tensor(ego.speed, dtype=torch.float32))
        steer, thr, brk = ctrl.step(wp.double().numpy(), ego.speed)
        ego.step(steer, thr, brk, dt)
        xs.append(float(ego.x[0]))
        vs.append(float(ego.speed[0]))
    return np.array(xs), np.array(vs)


def test_free_road_follows_route_at_target_speed() -> None:
    wp = _plan([], speed=10.0)
    assert wp.shape == (1, NUM_WAYPOINTS, 2)
    # At the target speed with no obstacle the IDM free term is 0: 5 m per 0.5 s, on the centre line.
    np.testing.assert_allclose(wp[0, :, 0].numpy(), [5, 10, 15, 20], atol=1e-3)
    np.testing.assert_allclose(wp[0, :, 1].numpy(), 0, atol=1e-6)


def test_stops_behind_stopped_lead() -> None:
    # A stopped car whose rear is 30 m ahead of the front bumper; the ego comes in at 8 m/s.
    lead_x = 30.0 + FRONT + 2.25

    def objs(t: float, x: float) -> list[list[float]]:
        return [_obj(lead_x - x, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0, 0)]

    xs, vs = _drive(objs, 15.0)
    gap = lead_x - 2.25 - (xs + FRONT)
    assert vs[-1] < 0.05
    assert gap.min() > 0.5, "the ego touched the stopped car"
    assert gap[-1] < 8.0, "the ego stopped far too early"


def test_follows_moving_lead_without_collision() -> None:
    def objs(t: float, x: float) -> list[list[float]]:
        return [_obj(20.0 + 5.0 * t - x, 0.0, 0.0, 4.5, 1.9, 5.0, 0.0, 0)]

    xs, vs = _drive(objs, 20.0, speed0=9.0)
    gap = 20.0 + 5.0 * np.arange(1, xs.size + 1) * 0.1 - 2.25 - (xs + FRONT)
    assert gap.min() > 1.0
    assert abs(vs[-1] - 5.0) < 0.6


def test_yields_to_crossing_pedestrian_when_it_sees_it() -> None:
    # A pedestrian 20 m ahead walks from the right kerb (y = -5) across at 1.4 m/s.
    def ped(t: float, x: float) -> list[list[float]]:
        return [_obj(20.0 + FRONT - x, -5.0 + 1.4 * t, np.pi / 2, 0.5, 0.5, 0.0, 1.4, 1)]

    def nothing(t: float, x: float) -> list[list[float]]:
        return [_obj(200.0, 200.0, 0.0, 0.5, 0.5, 0.0, 0.0, 1)]

    xs, vs = _drive(ped, 12.0)
    t = np.arange(1, xs.size + 1) * 0.1
    ped_y = -5.0 + 1.4 * t
    in_lane = np.abs(ped_y) < 1.05 + 0.25
    # While the pedestrian is in the ego's lane, the ego's front has not reached it.
    assert (xs[in_lane] + FRONT < 20.0 + FRONT - 0.25).all()
    assert vs.min() < 3.0
    xs_blind, _ = _drive(nothing, 12.0)
    assert xs_blind[in_lane].max() + FRONT > 20.0 + FRONT, "without the pedestrian the ego would pass through"


def test_ignores_parked_car_beside_the_lane() -> None:
    wp = _plan([_obj(15.0, -3.05, 0.0, 4.5, 1.9, 0.0, 0.0, 0)], speed=10.0)
    np.testing.assert_allclose(wp[0, :, 0].numpy(), [5, 10, 15, 20], atol=1e-3)


def _random_batch(b: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    route = _straight_route(b=b)
    route[:, :, 1] = 0.002 * (route[:, :, 0] ** 2) * torch.randn(b, 1, generator=g)
    route[:, :, 2] = 6 + 6 * torch.rand(b, 1, generator=g)
    n = 7
    objs = torch.zeros(b, n, 8)
    objs[:, :, 0] = 60 * torch.rand(b, n, generator=g) - 10
    objs[:, :, 1] = 12 * torch.rand(b, n, generator=g) - 6
    objs[:, :, 2] = 6.28 * torch.rand(b, n, generator=g) - 3.14
    objs[:, :, 3] = 4.5
    objs[:, :, 4] = 1.9
    objs[:, :, 5:7] = 6 * torch.rand(b, n, 2, generator=g) - 3
    mask = torch.rand(b, n, generator=g) < 0.7
    speed = 12 * torch.rand(b, generator=g)
    return route, objs, mask, speed


def test_batched_equals_per_scene() -> None:
    planner = RulePlanner()
    route, objs, mask, speed = _random_batch(24, 0)
    batched = planner(route, objs, mask, speed)
    for i in range(route.shape[0]):
        # Per scene, with only that scene's real objects (no padding at all).
        m = mask[i]
        single = planner(
            route[i : i + 1],
            objs[i : i + 1, m] if m.any() else objs[i : i + 1, :1],
            m[m].unsqueeze(0) if m.any() else torch.zeros(1, 1, dtype=torch.bool),
            speed[i : i + 1],
        )
        assert torch.equal(batched[i], single[0]), i


# torch 2.13 deprecates scripting and saving; the round trip is still what a user's PlanT-like planner does.
_JIT_DEPRECATED = pytest.mark.filterwarnings("ignore:`torch.jit.:DeprecationWarning")


@_JIT_DEPRECATED
def test_torchscript_round_trip(tmp_path: object) -> None:
    path = str(tmp_path) + "/planner.pt"  # type: ignore[operator]
    torch.jit.save(torch.jit.script(RulePlanner()), path)
    loaded = load_torchscript_planner(path)
    route, objs, mask, speed = _random_batch(8, 1)
    assert torch.equal(loaded(route, objs, mask, speed), RulePlanner()(route, objs, mask, speed))


@_JIT_DEPRECATED
def test_torchscript_planner_checks_output_shape() -> None:
    class Bad(torch.nn.Module):
        def forward(
            self, route: torch.Tensor, objects: torch.Tensor, mask: torch.Tensor, speed: torch.Tensor
        ) -> torch.Tensor:
            return route[:, :3, 0]

    wrapped = TorchScriptPlanner(torch.jit.script(Bad()))
    with pytest.raises(ValueError, match=r"\(B, K, 2\)"):
        wrapped(*_random_batch(2, 2))
