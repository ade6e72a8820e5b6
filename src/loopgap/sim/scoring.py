"""Driving outcome by the CARLA leaderboard 1.0 criteria, evaluated every frame while an episode runs.

Each criterion follows scenario_runner's ``srunner/scenariomanager/scenarioatomics/atomic_criteria.py``
(read from the ``carla-scenario-runner`` 0.9.11 wheel on PyPI, the release beside CARLA 0.9.10/0.9.11 that
leaderboard 1.0 uses) and the leaderboard 1.0 ``route_scenario.py`` that instantiates them, transcribed to
the simulator's route frame (arc length ``s`` along the route, lateral offset ``lat``, left positive):

=========================  ================================================================================
criterion                  rule (constants as in scenario_runner)
=========================  ================================================================================
``CollisionTest``          a contact counts unless its other actor is the last one counted and less than
                           ``MAX_ID_TIME`` = 5 s passed since that count, or the **ego's location** is within
                           ``MIN_AREA_OF_COLLISION`` = 3 m (``<=``) of a location registered at an earlier
                           count. Registrations are forgotten once the ego is more than
                           ``MAX_AREA_OF_COLLISION`` = 5 m away from them. Static contacts (id 0 in CARLA) do
                           not set the last id. So one continuous contact of a pinned ego counts once.
``RunningRedLightTest``    the ego's tail crosses the stop line of a light that is red, in the light's lane
                           (its centre within 0.4 lane widths of it); each light counts at most once in a row
                           (``_last_red_light_id``).
``RunningStopTest``        a stop sign affects the ego while its trigger volume is within the ego's location
                           and the 20 route points (1 m apart) ahead; the stop is completed if the ego's speed
                           drops below 0.1 m/s while it is affected; an infraction is counted when the ego
                           leaves the sign's influence having been inside the trigger volume without stopping.
``OutsideRouteLanesTest``  the ego is outside its route lanes while its centre is farther than lane_width/2 +
                           ``ALLOWED_OUT_DISTANCE`` (1.3 m) from every driving and parking lane, or in the
                           oncoming lane outside a junction; the route distance driven meanwhile, as a
                           percentage of the route distance driven, multiplies the penalty by
                           ``1 - percentage / 100`` at the end (leaderboard 1.0 ``statistics_manager.py``).
``InRouteTest``            more than ``offroad_max`` = 30 m from the route, or more than 30 % of the route
                           (``MAX_ROUTE_PERCENTAGE``) driven farther than ``offroad_min`` = 15 m from it:
                           route deviation; ends the route.
``ActorSpeedAboveThreshold`` speed below 0.1 m/s for longer than the blocked time: blocked; ends the route.
route timeout              ``0.8 s/m x length + 5 s`` of simulated time; ends the route.
``RouteCompletionTest``    progress is the arc length passed; the route is completed when more than 99 % is
                           passed and the ego is within 10 m of the last route point (RC = 100).
=========================  ================================================================================

Penalties multiply (pedestrian 0.50, vehicle 0.60, static 0.65, red light 0.70, stop sign 0.80, outside lanes
``1 - pct/100``); route deviation, blocked and timeout carry none. Driving score = RC x penalty. The stop-sign
penalty is a setting: Longest6, as PlanT's ``statistics_manager_local.py`` scores it (``BENCHMARK=longest6``),
lists stop-sign infractions but multiplies by 1.0, and that is the default.

Nothing here looks at detector parameters or metrics: the outcome is what the driving did. The per-frame
criteria are vectorised over the episodes of a batch; the collision test is per episode because contacts are
rare events.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = [
    "ALLOWED_OUT_DISTANCE_M",
    "PENALTIES",
    "CollisionTest",
    "EpisodeScore",
    "Event",
    "InRouteTest",
    "OutsideRouteLanesTest",
    "RedLightTest",
    "StopTest",
]

#: Leaderboard 1.0 penalty multipliers per event type (``statistics_manager.py``); ``EpisodeScore`` may
#: override the stop sign's (Longest6: 1.0).
PENALTIES = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
}
MAX_ID_TIME_S = 5.0
MIN_AREA_M = 3.0
MAX_AREA_M = 5.0
#: ``OutsideRouteLanesTest.ALLOWED_OUT_DISTANCE``.
ALLOWED_OUT_DISTANCE_M = 1.3
#: ``RunningRedLightTest.DISTANCE_LIGHT``: lights farther than this from the ego are not checked.
DISTANCE_LIGHT_M = 15.0
#: ``RunningStopTest``: speed below which a stop counts; route points checked ahead (``multi_step`` x 1 m).
STOP_SPEED_MPS = 0.1
STOP_LOOKAHEAD_M = 20.0
#: ``InRouteTest`` (leaderboard 1.0: ``offroad_max=30``; ``offroad_min`` defaults to half of it).
OFFROAD_MAX_M = 30.0
OFFROAD_MIN_M = 15.0
MAX_ROUTE_PERCENTAGE = 30.0

_COUNT_KEY = {"collision_pedestrian": "collisions_pedestrian", "collision_vehicle": "collisions_vehicle",
              "collision_static": "collisions_static"}
_TYPE_WORD = {"collision_pedestrian": "walker", "collision_vehicle": "vehicle", "collision_static": "static"}


@dataclass(frozen=True)
class Event:
    """One infraction or termination (world position)."""

    frame: int
    type: str
    actor_id: int
    x_m: float
    y_m: float
    penalty: float
    description: str


@dataclass
class CollisionTest:
    """scenario_runner's ``CollisionTest`` for one ego (see the module docstring)."""

    registered: list[tuple[float, float]] = field(default_factory=list)
    last_id: int | None = None
    collision_time: float = 0.0

    def update(self, t_s: float, x_m: float, y_m: float) -> None:
        """Once per frame: forget registrations farther than 5 m and the last id after 5 s."""
        if self.registered:
            self.registered = [(x, y) for x, y in self.registered
                               if (x - x_m) ** 2 + (y - y_m) ** 2 <= MAX_AREA_M ** 2]
        if self.last_id is not None and t_s - self.collision_time > MAX_ID_TIME_S:
            self.last_id = None

    @property
    def idle(self) -> bool:
        """Nothing to forget: :meth:`update` would change nothing."""
        return not self.registered and self.last_id is None

    def counts(self, t_s: float, actor_id: int, x_m: float, y_m: float) -> bool:
        """A contact with ``actor_id`` (``-1``: static) with the ego at ``(x_m, y_m)``; whether it counts."""
        if actor_id >= 0 and self.last_id == actor_id:
            return False
        if any((x - x_m) ** 2 + (y - y_m) ** 2 <= MIN_AREA_M ** 2 for x, y in self.registered):
            return False
        self.collision_time = t_s
        self.registered.append((x_m, y_m))
        if actor_id >= 0:
            self.last_id = actor_id
        return True


@dataclass
class EpisodeScore:
    """Running penalty, infraction counts and collision test of one episode."""

    penalty: float = 1.0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("collisions_vehicle", "collisions_pedestrian", "collisions_static", "red_light", "stop_sign",
         "route_deviation", "blocked", "timeout"), 0))
    collisions: CollisionTest = field(default_factory=CollisionTest)
    #: Multiplier of a stop-sign infraction (leaderboard 1.0: 0.80; Longest6: 1.0, the infraction still listed).
    stop_sign_penalty: float = PENALTIES["stop_sign"]

    def collision(self, frame: int, t_s: float, kind: str, actor_id: int, x_m: float, y_m: float) -> Event | None:
        """Register a contact; returns the event if it counts (else ``None``).

        Args:
            frame: Frame index.
            t_s: Simulation time.
            kind: ``collision_vehicle``, ``collision_pedestrian`` or ``collision_static``.
            actor_id: The other actor (-1 for static).
            x_m: The ego's location (world frame), which ``CollisionTest`` registers.
            y_m: Its y.
        """
        if not self.collisions.counts(t_s, actor_id, x_m, y_m):
            return None
        pen = PENALTIES[kind]
        self.penalty *= pen
        self.counts[_COUNT_KEY[kind]] += 1
        desc = (f"Agent collided against object with type={_TYPE_WORD[kind]} and id={actor_id} "
                f"at (x={x_m:.3f}, y={y_m:.3f}, z=0.0)")
        return Event(frame, kind, actor_id, x_m, y_m, pen, desc)

    def infraction(self, frame: int, kind: str, x_m: float, y_m: float, description: str,
                   actor_id: int = -1) -> Event:
        """A red-light or stop-sign infraction (the location is the light's or sign's)."""
        pen = self.stop_sign_penalty if kind == "stop_sign" else PENALTIES[kind]
        self.penalty *= pen
        self.counts[kind] += 1
        return Event(frame, kind, actor_id, x_m, y_m, pen, description)

    def outside_lanes(self, frame: int, wrong_m: float, total_m: float, x_m: float, y_m: float) -> Event | None:
        """At the end: ``OutsideRouteLanesTest.terminate``; multiplies the penalty by ``1 - pct/100``."""
        if not wrong_m > 0 or not total_m > 0:
            return None
        pct = min(100.0, 100.0 * wrong_m / total_m)
        pen = 1.0 - pct / 100.0
        self.penalty *= pen
        desc = (f"Agent went outside its route lanes for about {wrong_m:.3f} meters "
                f"({pct:.2f}% of the completed route)")
        return Event(frame, "outside_route_lanes", -1, x_m, y_m, pen, desc)

    def termination(self, frame: int, kind: str, x_m: float, y_m: float, description: str) -> Event:
        """A route-ending event (``route_deviation``, ``blocked``, ``timeout``) or ``route_completed``."""
        if kind in self.counts:
            self.counts[kind] += 1
        return Event(frame, kind, -1, x_m, y_m, 1.0, description)

    def driving_score(self, route_completion: float) -> float:
        """``max(RC x penalty, 0)``, RC in [0, 100]."""
        return max(route_completion * self.penalty, 0.0)


class RedLightTest:
    """``RunningRedLightTest`` for ``B`` egos on one route.

    Args:
        stop_line_s: ``(J,)`` stop lines of the route's junctions.
        is_light: ``(J,)`` which junctions are signalised.
        batch: Number of egos.
        lane_half_m: Half the stop line's lateral extent (0.4 lane widths each side of the lane centre).
    """

    def __init__(self, stop_line_s: NDArrayFloat, is_light: NDArrayBool, batch: int, lane_half_m: float) -> None:
        self.line = stop_line_s[is_light]
        self.ids = np.flatnonzero(is_light)
        self.lane_half_m = lane_half_m
        self.last = np.full(batch, -1, dtype=np.int64)

    def step(self, idx: NDArrayInt, tail_prev_s: NDArrayFloat, tail_s: NDArrayFloat, lat: NDArrayFloat,
             red: NDArrayBool) -> list[tuple[int, int]]:
        """The egos ``idx`` moved their tail point from ``tail_prev_s`` to ``tail_s``; ``red`` ``(J,)`` is each
        junction's state for the route's approach. Returns ``(row in idx, junction)`` per infraction."""
        if self.line.size == 0:
            return []
        crossed = ((tail_prev_s[:, None] < self.line[None, :]) & (tail_s[:, None] >= self.line[None, :])
                   & red[self.ids][None, :] & (np.abs(lat)[:, None] <= self.lane_half_m)
                   & (self.ids[None, :] != self.last[idx][:, None]))
        out = []
        for j, li in zip(*np.nonzero(crossed), strict=True):
            self.last[idx[j]] = self.ids[li]
            out.append((int(j), int(self.ids[li])))
        return out


class StopTest:
    """``RunningStopTest`` for ``B`` egos on one route.

    Args:
        stop_line_s: ``(J,)`` stop lines of the route's junctions.
        is_stop: ``(J,)`` which junctions have a stop sign.
        zone_m: Length of the trigger volume before the stop line.
        batch: Number of egos.
    """

    def __init__(self, stop_line_s: NDArrayFloat, is_stop: NDArrayBool, zone_m: float, batch: int) -> None:
        self.hi = stop_line_s[is_stop]
        self.lo = self.hi - zone_m
        self.ids = np.flatnonzero(is_stop)
        self.target = np.full(batch, -1, dtype=np.int64)  # index into self.ids
        self.completed = np.zeros(batch, dtype=bool)
        self.inside = np.zeros(batch, dtype=bool)

    def _affected(self, s_centre: NDArrayFloat, k: NDArrayInt) -> NDArrayBool:
        # Any of the ego's location and the route points up to 20 m ahead inside the trigger volume.
        return (s_centre + STOP_LOOKAHEAD_M >= self.lo[k]) & (s_centre <= self.hi[k])

    def step(self, idx: NDArrayInt, s_centre: NDArrayFloat, speed: NDArrayFloat, along_lane: NDArrayBool
             ) -> list[tuple[int, int]]:
        """One frame for the egos ``idx`` (centre arc length, speed, whether they drive along the route's lane).
        Returns ``(row in idx, junction)`` per infraction."""
        if self.hi.size == 0:
            return []
        out: list[tuple[int, int]] = []
        tgt = self.target[idx]
        has = tgt >= 0
        if (~has).any():
            # Scan: the first sign that affects the ego (none while driving against the lane).
            scan = ((s_centre[:, None] + STOP_LOOKAHEAD_M >= self.lo[None, :]) & (s_centre[:, None] <= self.hi[None, :])
                    & along_lane[:, None])
            first = np.where(scan.any(axis=1), scan.argmax(axis=1), -1)
            tgt = np.where(has, tgt, first)
        k = np.maximum(tgt, 0)
        # A sign found this frame is dealt with from the next one on, as in scenario_runner's update().
        act = has & (tgt >= 0)
        done = self.completed[idx] | (act & (speed < STOP_SPEED_MPS))
        inside = self.inside[idx] | (act & (s_centre >= self.lo[k]) & (s_centre <= self.hi[k]))
        left = act & ~self._affected(s_centre, k)
        for j in np.flatnonzero(left & inside & ~done).tolist():
            out.append((j, int(self.ids[k[j]])))
        tgt = np.where(left, -1, tgt)
        self.target[idx] = tgt
        self.completed[idx] = np.where(left, False, done)
        self.inside[idx] = np.where(left, False, inside)
        return out


class OutsideRouteLanesTest:
    """``OutsideRouteLanesTest`` for ``B`` egos: route distance driven outside the route's lanes.

    Args:
        batch: Number of egos.
        lanes: ``(L, 2)`` lateral centre and width of every driving and parking lane of the road.
        wrong_lat_m: Egos whose centre is farther left than this are in the oncoming lane.
    """

    def __init__(self, batch: int, lanes: NDArrayFloat, wrong_lat_m: float) -> None:
        self.lanes = lanes
        self.wrong_lat_m = wrong_lat_m
        self.total_m = np.zeros(batch)
        self.wrong_m = np.zeros(batch)
        self.active = np.zeros(batch, dtype=bool)

    def step(self, idx: NDArrayInt, progress_m: NDArrayFloat, lat: NDArrayFloat, in_junction: NDArrayBool) -> None:
        """``progress_m``: route distance the egos ``idx`` passed since the last frame (the test adds it to the
        wrong distance when it was outside at the previous check, as scenario_runner does within one update)."""
        dist = np.abs(lat[:, None] - self.lanes[None, :, 0]) - 0.5 * self.lanes[None, :, 1]
        outside = (dist > ALLOWED_OUT_DISTANCE_M).all(axis=1)
        wrong = (lat > self.wrong_lat_m) & ~in_junction
        active = outside | wrong
        self.active[idx] = active
        self.total_m[idx] += progress_m
        self.wrong_m[idx] += np.where(active, progress_m, 0.0)


class InRouteTest:
    """``InRouteTest`` for ``B`` egos (leaderboard 1.0 settings); :meth:`step` says who deviated.

    Args:
        batch: Number of egos.
        route_length_m: The route's length.
    """

    def __init__(self, batch: int, route_length_m: float) -> None:
        self.length = route_length_m
        self.out_m = np.zeros(batch)

    def step(self, idx: NDArrayInt, progress_m: NDArrayFloat, dist_m: NDArrayFloat) -> NDArrayBool:
        """``dist_m``: each ego's distance from the route; returns ``(len(idx),)`` deviated."""
        self.out_m[idx] += np.where(dist_m >= OFFROAD_MIN_M, progress_m, 0.0)
        return (dist_m >= OFFROAD_MAX_M) | (100.0 * self.out_m[idx] / self.length > MAX_ROUTE_PERCENTAGE)
