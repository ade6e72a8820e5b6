"""Control: PlanT's PID on the waypoints, and a kinematic bicycle model of the ego, vectorised over scenes.

PID (PlanT ``model.py: control_pid``, FIELD-NOTES §5), per scene and frame:

* ``desired_speed = ||wp0 - wp1|| * 2`` (the waypoints are 0.5 s apart);
* brake when ``desired_speed < 0.4`` or ``speed / desired_speed > 1.1``;
* ``throttle = clip(speed_pid(clip(desired_speed - speed, 0, 0.25)), 0, 0.75)``, zero when braking;
* ``aim = (wp0 + wp1) / 2``, ``angle = degrees(atan2(aim_y, aim_x)) / 90`` (zero when braking),
  ``steer = clip(turn_pid(angle), -1, 1)``.

Each PID keeps a window of its last 20 errors; the integral term is the window's mean and the derivative the
last difference (both zero until two errors are known). Gains: speed K_P 5.0, K_I 0.5, K_D 1.0; turn K_P
0.9, K_I 0.75, K_D 0.3. Steering is positive to the left (the ego frame's y is left), so the sign convention
matches CARLA's after its y axis is mirrored.

The bicycle model integrates the rear-axle pose (x, y, yaw) with ``yaw_rate = v tan(delta) / wheelbase``,
``delta = steer * max_steer_rad``, and a longitudinal acceleration of ``throttle_accel * throttle -
rolling - drag * v^2`` or ``-brake_decel * brake``. Speed never goes negative (no reverse gear).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.geometry import wrap_angle

__all__ = ["BicycleModel", "ControllerConfig", "PIDBank", "PlantController", "VehicleConfig"]


@dataclass(frozen=True)
class ControllerConfig:
    """PlanT's controller constants.

    Attributes:
        speed_gains: K_P, K_I, K_D of the speed PID.
        turn_gains: K_P, K_I, K_D of the steering PID.
        window: Errors kept by each PID.
        brake_speed_mps: Brake below this desired speed.
        brake_ratio: Brake when speed / desired speed exceeds this.
        clip_delta_mps: Largest speed error fed to the speed PID.
        max_throttle: Throttle ceiling.
    """

    speed_gains: tuple[float, float, float] = (5.0, 0.5, 1.0)
    turn_gains: tuple[float, float, float] = (0.9, 0.75, 0.3)
    window: int = 20
    brake_speed_mps: float = 0.4
    brake_ratio: float = 1.1
    clip_delta_mps: float = 0.25
    max_throttle: float = 0.75


@dataclass(frozen=True)
class VehicleConfig:
    """Ego vehicle of the bicycle model (CARLA's Lincoln MKZ, approximately).

    Attributes:
        wheelbase_m: Axle distance.
        max_steer_rad: Wheel angle at steer = 1.
        throttle_accel_mps2: Acceleration at full throttle before resistance.
        brake_decel_mps2: Deceleration at full brake.
        rolling_mps2: Constant resistance while moving.
        drag_per_m: Quadratic resistance coefficient (m/s² per (m/s)²).
    """

    wheelbase_m: float = 2.9
    max_steer_rad: float = 1.2
    throttle_accel_mps2: float = 4.0
    brake_decel_mps2: float = 7.0
    rolling_mps2: float = 0.1
    drag_per_m: float = 0.002


class PIDBank:
    """``B`` independent PIDs with PlanT's windowed integral.

    Args:
        gains: K_P, K_I, K_D.
        batch: Number of controllers.
        window: Errors kept.
    """

    def __init__(self, gains: tuple[float, float, float], batch: int, window: int) -> None:
        self.kp, self.ki, self.kd = (float(g) for g in gains)
        self._err = np.zeros((batch, window))
        self._count = np.zeros(batch, dtype=np.int64)
        self._window = window

    def step(self, error: NDArrayFloat, idx: NDArrayInt | None = None) -> NDArrayFloat:
        """One step with errors of the controllers ``idx`` (default all); returns their outputs.

        Args:
            error: ``(len(idx),)`` errors.
            idx: Which controllers step; the others keep their state.
        """
        rows = np.arange(self._count.size) if idx is None else np.asarray(idx)
        err = self._err[rows]
        err[:, :-1] = err[:, 1:]
        err[:, -1] = error
        n = np.minimum(self._count[rows] + 1, self._window)
        self._err[rows] = err
        self._count[rows] = n
        valid = np.arange(self._window)[None, :] >= (self._window - n)[:, None]
        integral = np.where(n >= 2, (err * valid).sum(axis=1) / np.maximum(n, 1), 0.0)
        derivative = np.where(n >= 2, err[:, -1] - err[:, -2], 0.0)
        return self.kp * error + self.ki * integral + self.kd * derivative


class PlantController:
    """PlanT's ``control_pid`` for ``B`` scenes at once.

    Args:
        cfg: Constants.
        batch: Number of scenes.
    """

    def __init__(self, cfg: ControllerConfig, batch: int) -> None:
        self.cfg = cfg
        self.speed_pid = PIDBank(cfg.speed_gains, batch, cfg.window)
        self.turn_pid = PIDBank(cfg.turn_gains, batch, cfg.window)

    def step(self, waypoints: NDArrayFloat, speed_mps: NDArrayFloat, idx: NDArrayInt | None = None
             ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Controls for ``(B', K, 2)`` waypoints (ego frame) and ``(B',)`` speeds of the scenes ``idx``.

        Args:
            waypoints: Waypoints of the scenes that step.
            speed_mps: Their speeds.
            idx: Which scenes step (default all); the others' PID windows are left alone.

        Returns:
            ``(steer, throttle, brake)``, each ``(B,)``: steer in [-1, 1], throttle in [0, 0.75], brake 0 or 1.
        """
        cfg = self.cfg
        wp0, wp1 = waypoints[:, 0], waypoints[:, 1]
        desired = np.hypot(wp0[:, 0] - wp1[:, 0], wp0[:, 1] - wp1[:, 1]) * 2.0
        ratio = np.divide(speed_mps, desired, out=np.full_like(desired, np.inf), where=desired > 0)
        brake = (desired < cfg.brake_speed_mps) | (ratio > cfg.brake_ratio)
        delta = np.clip(desired - speed_mps, 0.0, cfg.clip_delta_mps)
        throttle = np.clip(self.speed_pid.step(delta, idx), 0.0, cfg.max_throttle)
        throttle = np.where(brake, 0.0, throttle)
        aim = 0.5 * (wp0 + wp1)
        angle = np.degrees(np.arctan2(aim[:, 1], aim[:, 0])) / 90.0
        angle = np.where(brake, 0.0, angle)
        steer = np.clip(self.turn_pid.step(angle, idx), -1.0, 1.0)
        return steer, throttle, brake.astype(np.float64)


class BicycleModel:
    """Kinematic bicycle (rear-axle reference) for ``B`` vehicles.

    Args:
        cfg: Vehicle constants.
        x_m, y_m, yaw_rad, speed_mps: ``(B,)`` initial states in the world frame.
    """

    def __init__(self, cfg: VehicleConfig, x_m: NDArrayFloat, y_m: NDArrayFloat, yaw_rad: NDArrayFloat,
                 speed_mps: NDArrayFloat) -> None:
        self.cfg = cfg
        self.x = np.array(x_m, dtype=np.float64)
        self.y = np.array(y_m, dtype=np.float64)
        self.yaw = np.array(yaw_rad, dtype=np.float64)
        self.speed = np.array(speed_mps, dtype=np.float64)

    def step(self, steer: NDArrayFloat, throttle: NDArrayFloat, brake: NDArrayFloat, dt_s: float,
             active: NDArrayBool | None = None) -> None:
        """Advance ``dt_s`` seconds (semi-implicit Euler); vehicles where ``active`` is False do not move."""
        cfg = self.cfg
        moving = self.speed > 0
        accel = np.where(brake > 0, -cfg.brake_decel_mps2 * brake,
                         cfg.throttle_accel_mps2 * throttle - np.where(moving, cfg.rolling_mps2, 0.0)
                         - cfg.drag_per_m * self.speed ** 2)
        v = np.maximum(self.speed + accel * dt_s, 0.0)
        v_mid = 0.5 * (self.speed + v)
        yaw_rate = v_mid * np.tan(steer * cfg.max_steer_rad) / cfg.wheelbase_m
        yaw_mid = self.yaw + 0.5 * yaw_rate * dt_s
        x = self.x + v_mid * np.cos(yaw_mid) * dt_s
        y = self.y + v_mid * np.sin(yaw_mid) * dt_s
        yaw = wrap_angle(self.yaw + yaw_rate * dt_s)
        if active is not None:
            x, y = np.where(active, x, self.x), np.where(active, y, self.y)
            yaw, v = np.where(active, yaw, self.yaw), np.where(active, v, self.speed)
        self.x, self.y, self.yaw, self.speed = x, y, yaw, v
