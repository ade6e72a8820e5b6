"""Towns and routes: procedurally generated road polylines with junctions, lane geometry, speed limits,
traffic lights and stop signs.

A town is a style (block length, speed limit, traffic density, how its junctions are controlled); a route is a
polyline through that town, sampled every metre: straight blocks joined at junctions, where the route goes
straight on or turns left or right along a quarter circle. Target speeds are the town's limit on straights and
the curve speed ``sqrt(a_lat * radius)`` in turns. Lanes: the ego drives on the route centre line; the oncoming
lane is ``LANE_WIDTH_M`` to the left, the parking lane beyond the right lane edge, sidewalks beyond that.

**Routes never cross themselves.** The route's heading stays within a quarter turn of its initial heading (a
left turn is only taken while the route is not already heading left of its start, and likewise right), so the
route advances monotonically along its initial direction. Two vertical runs are then separated by at least one
straight block, and no two parts of a route come closer than ~0.7 blocks except consecutive ones; there is no
junction where the route meets itself (there is none to give right of way at).

**Junction control.** Each junction is uncontrolled, signalised or has a stop sign (probabilities per town).
A traffic light cycles green -> yellow (``YELLOW_S``) -> red for the route's approach, with a green time and
a phase offset drawn per junction; red lasts as long as the crossing road's green plus its yellow. Its stop
line is ``STOP_LINE_BACK_M`` before the junction entry. A stop sign has the same stop line; its trigger
volume is the ``STOP_ZONE_M`` before it. Light states are a pure function of time, never of the ego.

Everything is a pure function of ``(seed, route_id)``, so every detector meets the same routes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayFloat

__all__ = ["CONTROL_LIGHT", "CONTROL_NONE", "CONTROL_STOP", "GREEN", "LANE_WIDTH_M", "RED", "STOP_LINE_BACK_M",
           "STOP_ZONE_M", "TOWNS", "YELLOW", "YELLOW_S", "Route", "Town", "make_route", "route_seed"]

#: Lane width; the oncoming lane's centre is this far left of the route.
LANE_WIDTH_M = 3.5
#: Sample spacing of the route polyline.
SPACING_M = 1.0
#: Comfortable lateral acceleration that sets curve speeds.
LATERAL_ACCEL_MPS2 = 2.5
#: Junction control codes.
CONTROL_NONE, CONTROL_LIGHT, CONTROL_STOP = 0, 1, 2
#: Light states.
GREEN, YELLOW, RED = 0, 1, 2
#: CARLA's default yellow time (``carla.TrafficLight.set_yellow_time`` defaults to 3 s in the 0.9 series).
YELLOW_S = 3.0
#: Green time of one approach, drawn per junction (the crossing road's green is drawn alike).
GREEN_RANGE_S = (7.0, 13.0)
#: Stop line distance before the junction entry (where crossing traffic passes).
STOP_LINE_BACK_M = 5.0
#: Length of a stop sign's trigger volume before its stop line.
STOP_ZONE_M = 4.0


@dataclass(frozen=True)
class Town:
    """A town style.

    Attributes:
        name: CARLA-like name.
        block_m: Mean distance between junctions.
        speed_mps: Speed limit on straights.
        traffic: Traffic density multiplier.
        turn_radius_m: Radius of turns at junctions.
        p_light: Probability that a junction is signalised.
        p_stop: Probability that a junction has a stop sign (the rest are uncontrolled).
    """

    name: str
    block_m: float
    speed_mps: float
    traffic: float
    turn_radius_m: float
    p_light: float = 0.5
    p_stop: float = 0.25


#: Six towns, like Longest6's Town01-Town06 (small town, village, city, highway-ish loop, city, suburb).
#: Small towns have more stop signs, cities more lights, the highway-ish Town04 and suburban Town06 fewer of both.
TOWNS: tuple[Town, ...] = (
    Town("Town01", 110.0, 8.3, 1.0, 9.0, 0.45, 0.30),
    Town("Town02", 80.0, 8.3, 0.8, 8.0, 0.35, 0.40),
    Town("Town03", 120.0, 9.7, 1.3, 10.0, 0.60, 0.20),
    Town("Town04", 200.0, 12.5, 1.0, 14.0, 0.40, 0.15),
    Town("Town05", 130.0, 9.7, 1.2, 10.0, 0.60, 0.20),
    Town("Town06", 170.0, 11.1, 0.9, 12.0, 0.35, 0.25),
)


@dataclass(frozen=True)
class Route:
    """A route in the world frame, sampled every ``SPACING_M``.

    Attributes:
        route_id: Index.
        town: The town.
        xy: ``(R, 2)`` centre-line points.
        s: ``(R,)`` arc length at each point.
        heading: ``(R,)`` direction of travel, rad.
        target_speed: ``(R,)`` speed limit from each point on, m/s.
        junction_s: ``(J,)`` arc lengths of the junction centres.
        junction_turn: ``(J,)`` -1 right, 0 straight, +1 left.
        junction_control: ``(J,)`` ``CONTROL_NONE``, ``CONTROL_LIGHT`` or ``CONTROL_STOP``.
        light_green_s: ``(J,)`` green time of the route's approach (lights only).
        light_cycle_s: ``(J,)`` full cycle (green + yellow + red).
        light_offset_s: ``(J,)`` phase of the cycle at t = 0.
    """

    route_id: int
    town: Town
    xy: NDArrayFloat
    s: NDArrayFloat
    heading: NDArrayFloat
    target_speed: NDArrayFloat
    junction_s: NDArrayFloat
    junction_turn: np.ndarray
    junction_control: np.ndarray
    light_green_s: NDArrayFloat
    light_cycle_s: NDArrayFloat
    light_offset_s: NDArrayFloat

    @property
    def length_m(self) -> float:
        """Length along the polyline."""
        return float(self.s[-1])

    @property
    def stop_line_s(self) -> NDArrayFloat:
        """``(J,)`` arc length of each junction's stop line."""
        return np.maximum(self.junction_s - STOP_LINE_BACK_M, 0.0)

    def light_state(self, t_s: float) -> np.ndarray:
        """``(J,)`` state (``GREEN``, ``YELLOW``, ``RED``) of every junction's light for the route's approach at
        time ``t_s``; uncontrolled and stop-sign junctions read ``GREEN``."""
        phase = np.mod(t_s + self.light_offset_s, self.light_cycle_s)
        state = np.where(phase < self.light_green_s, GREEN,
                         np.where(phase < self.light_green_s + YELLOW_S, YELLOW, RED))
        return np.where(self.junction_control == CONTROL_LIGHT, state, GREEN)

    def at(self, s: NDArrayFloat, offset_m: NDArrayFloat | float = 0.0) -> tuple[NDArrayFloat, NDArrayFloat,
                                                                                     NDArrayFloat]:
        """World ``x, y, heading`` at arc lengths ``s`` (any shape), ``offset_m`` to the left of the centre."""
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        # Headings are unwrapped at construction, so interpolating them is safe.
        h = np.interp(s, self.s, self.heading)
        return x - np.sin(h) * offset_m, y + np.cos(h) * offset_m, h


def route_seed(seed: int, route_id: int) -> np.random.SeedSequence:
    """The seed sequence of one route's map and traffic (shared by every detector)."""
    return np.random.SeedSequence([int(seed), int(route_id), 0x5EED])


def make_route(route_id: int, length_m: float, seed: int, town: Town | None = None) -> Route:
    """Generate route ``route_id`` (its town is ``TOWNS[route_id // 6 % 6]`` unless given).

    Args:
        route_id: Route index.
        length_m: Route length.
        seed: Base seed.
        town: Town style override.

    Returns:
        The route.
    """
    if not length_m > 10:
        raise ValueError(f"route length must be > 10 m, got {length_m}")
    town = town or TOWNS[(route_id // 6) % len(TOWNS)]
    rng = np.random.default_rng(route_seed(seed, route_id))
    n = int(np.ceil(length_m / SPACING_M)) + 1
    curvature = np.zeros(n)
    speed = np.full(n, town.speed_mps)
    junctions: list[float] = []
    turns: list[int] = []
    s = rng.uniform(0.4, 1.0) * town.block_m
    arc = 0.5 * np.pi * town.turn_radius_m
    v_curve = min(town.speed_mps, float(np.sqrt(LATERAL_ACCEL_MPS2 * town.turn_radius_m)))
    rel = 0  # quarter turns away from the initial heading; kept in {-1, 0, 1} so the route never crosses itself
    while s < length_m - 20.0:
        p = np.array([0.25 if rel > -1 else 0.0, 0.5, 0.25 if rel < 1 else 0.0])
        turn = int(rng.choice([-1, 0, 1], p=p / p.sum()))
        rel += turn
        junctions.append(s)
        turns.append(turn)
        if turn:
            i0, i1 = int(s / SPACING_M), min(n, int((s + arc) / SPACING_M))
            curvature[i0:i1] = turn / town.turn_radius_m
            speed[i0:i1] = v_curve
            s += arc
        s += rng.uniform(0.7, 1.3) * town.block_m
    heading0 = rng.uniform(-np.pi, np.pi)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(curvature[:-1] * SPACING_M)])
    mid = heading[:-1] + 0.5 * curvature[:-1] * SPACING_M
    xy = np.zeros((n, 2))
    xy[1:, 0] = np.cumsum(np.cos(mid) * SPACING_M)
    xy[1:, 1] = np.cumsum(np.sin(mid) * SPACING_M)
    xy += rng.uniform(-500.0, 500.0, size=2)
    s_arr = np.arange(n) * SPACING_M
    s_arr[-1] = length_m
    # Junction control, drawn after the geometry so that it changes nothing of it.
    j = len(junctions)
    u = rng.random(j)
    control = np.where(u < town.p_light, CONTROL_LIGHT, np.where(u < town.p_light + town.p_stop, CONTROL_STOP,
                                                                  CONTROL_NONE))
    green = rng.uniform(*GREEN_RANGE_S, j)
    cross_green = rng.uniform(*GREEN_RANGE_S, j)
    cycle = green + cross_green + 2 * YELLOW_S
    offset = rng.uniform(0.0, 1.0, j) * cycle
    return Route(route_id, town, xy, s_arr, heading, speed, np.asarray(junctions, dtype=np.float64),
                 np.asarray(turns, dtype=np.int64), control.astype(np.int64), green, cycle, offset)
