"""Towns and routes: procedurally generated road polylines with junctions, lane geometry and speed limits.

A town is a style (block length, speed limit, traffic density); a route is a polyline through that town,
sampled every metre: straight blocks joined at junctions, where the route goes straight on or turns left or
right along a quarter circle. Target speeds are the town's limit on straights and the curve speed
``sqrt(a_lat * radius)`` in turns. Lanes: the ego drives on the route centre line; the oncoming lane is
``lane_width_m`` to the left, the parking lane beyond the right lane edge, sidewalks beyond that.

Everything is a pure function of ``(seed, route_id)``, so every detector meets the same routes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayFloat

__all__ = ["LANE_WIDTH_M", "TOWNS", "Route", "Town", "make_route", "route_seed"]

#: Lane width; the oncoming lane's centre is this far left of the route.
LANE_WIDTH_M = 3.5
#: Sample spacing of the route polyline.
SPACING_M = 1.0
#: Comfortable lateral acceleration that sets curve speeds.
LATERAL_ACCEL_MPS2 = 2.5


@dataclass(frozen=True)
class Town:
    """A town style.

    Attributes:
        name: CARLA-like name.
        block_m: Mean distance between junctions.
        speed_mps: Speed limit on straights.
        traffic: Traffic density multiplier.
        turn_radius_m: Radius of turns at junctions.
    """

    name: str
    block_m: float
    speed_mps: float
    traffic: float
    turn_radius_m: float


#: Six towns, like Longest6's Town01-Town06 (small town, village, city, highway-ish loop, city, suburb).
TOWNS: tuple[Town, ...] = (
    Town("Town01", 110.0, 8.3, 1.0, 9.0),
    Town("Town02", 80.0, 8.3, 0.8, 8.0),
    Town("Town03", 120.0, 9.7, 1.3, 10.0),
    Town("Town04", 200.0, 12.5, 1.0, 14.0),
    Town("Town05", 130.0, 9.7, 1.2, 10.0),
    Town("Town06", 170.0, 11.1, 0.9, 12.0),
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
    """

    route_id: int
    town: Town
    xy: NDArrayFloat
    s: NDArrayFloat
    heading: NDArrayFloat
    target_speed: NDArrayFloat
    junction_s: NDArrayFloat
    junction_turn: np.ndarray

    @property
    def length_m(self) -> float:
        """Length along the polyline."""
        return float(self.s[-1])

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
    while s < length_m - 20.0:
        turn = int(rng.choice([-1, 0, 1], p=[0.25, 0.5, 0.25]))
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
    return Route(route_id, town, xy, s_arr, heading, speed, np.asarray(junctions), np.asarray(turns))
