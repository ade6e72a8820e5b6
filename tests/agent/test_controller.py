"""PlanT's PID and the kinematic bicycle model."""

from __future__ import annotations

import numpy as np

from loopgap.agent.controller import BicycleModel, ControllerConfig, PIDBank, PlantController, VehicleConfig


def test_pid_window_mean_and_last_difference() -> None:
    # Errors 1, 2, 4 with K = (5, 0.5, 1): step 1 -> 5*1 (no I/D yet); step 2 -> 10 + 0.5*1.5 + 1*1 = 11.75;
    # step 3 -> 20 + 0.5*(7/3) + 1*2 = 23.1667.
    pid = PIDBank((5.0, 0.5, 1.0), 1, 20)
    out = [float(pid.step(np.array([e]))[0]) for e in (1.0, 2.0, 4.0)]
    np.testing.assert_allclose(out, [5.0, 11.75, 20 + 0.5 * 7 / 3 + 2.0])


def test_pid_window_forgets_old_errors() -> None:
    pid = PIDBank((0.0, 1.0, 0.0), 1, 3)
    for e in (9.0, 1.0, 1.0, 1.0):
        out = pid.step(np.array([e]))
    np.testing.assert_allclose(out, [1.0])  # the 9 left the 3-error window


def test_pid_idx_steps_only_some() -> None:
    pid = PIDBank((0.0, 1.0, 0.0), 2, 20)
    pid.step(np.array([1.0, 3.0]))
    out = pid.step(np.array([5.0]), idx=np.array([1]))
    np.testing.assert_allclose(out, [4.0])  # mean(3, 5); controller 0 untouched
    np.testing.assert_allclose(pid.step(np.array([1.0, 1.0])), [1.0, 3.0])


def test_plant_brake_rules() -> None:
    ctrl = PlantController(ControllerConfig(), 3)
    # Desired speeds ||wp0 - wp1|| * 2: 0.3 (< 0.4: brake), 5.0 at speed 6 (ratio 1.2 > 1.1: brake), 5.0 at 4.
    wp = np.zeros((3, 4, 2))
    wp[0, :, 0] = [0.15, 0.30, 0.45, 0.6]
    wp[1:, :, 0] = [2.5, 5.0, 7.5, 10.0]
    steer, throttle, brake = ctrl.step(wp, np.array([1.0, 6.0, 4.0]))
    np.testing.assert_array_equal(brake, [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(throttle[:2], [0.0, 0.0])
    # delta = clip(5 - 4, 0, 0.25) = 0.25 -> 5 * 0.25 = 1.25, clipped to 0.75.
    np.testing.assert_allclose(throttle[2], 0.75)
    np.testing.assert_allclose(steer, 0.0)


def test_plant_steers_towards_aim_point() -> None:
    ctrl = PlantController(ControllerConfig(), 1)
    wp = np.array([[[2.5, 0.5], [5.0, 1.0], [7.5, 1.5], [10.0, 2.0]]])
    steer, _, _ = ctrl.step(wp, np.array([4.0]))
    # aim (3.75, 0.75): angle = degrees(atan2(0.75, 3.75)) / 90 = 0.12566; first step is K_P only.
    np.testing.assert_allclose(steer, 0.9 * np.degrees(np.arctan2(0.75, 3.75)) / 90.0)


def test_bicycle_straight_and_circle() -> None:
    cfg = VehicleConfig(drag_per_m=0.0, rolling_mps2=0.0)
    car = BicycleModel(cfg, np.zeros(2), np.zeros(2), np.zeros(2), np.array([10.0, 10.0]))
    steer = np.array([0.0, 0.1])
    for _ in range(100):
        car.step(steer, np.zeros(2), np.zeros(2), 0.01)
    # Straight: 10 m in 1 s. Turning: yaw rate v tan(0.12) / 2.9.
    np.testing.assert_allclose([car.x[0], car.y[0], car.yaw[0]], [10.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(car.yaw[1], 10.0 * np.tan(0.1 * cfg.max_steer_rad) / cfg.wheelbase_m, rtol=1e-9)
    radius = cfg.wheelbase_m / np.tan(0.1 * cfg.max_steer_rad)
    np.testing.assert_allclose(np.hypot(car.x[1], car.y[1] - radius), radius, rtol=1e-6)


def test_bicycle_brakes_to_standstill_not_reverse() -> None:
    car = BicycleModel(VehicleConfig(), np.zeros(1), np.zeros(1), np.zeros(1), np.array([1.0]))
    for _ in range(10):
        car.step(np.zeros(1), np.zeros(1), np.ones(1), 0.1)
    assert car.speed[0] == 0.0
    # v^2 / (2 * 7) = 1/14 m, semi-implicit: a little more than that but well under 0.2 m.
    assert 0.0 < car.x[0] < 0.2
