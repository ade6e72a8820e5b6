"""Driving outcome by the CARLA leaderboard 1.0 rules (FIELD-NOTES §4), accumulated while an episode runs.

* Collisions come from ground-truth geometry (the ego's box overlapping an actor's box, or the ego leaving
  the road onto the kerb for ``static``). As in scenario_runner's ``CollisionTest``, the same actor is counted
  again only after ``MAX_ID_TIME_S`` = 5 s, and a collision within ``MIN_AREA_M`` = 3 m of a registered one is
  ignored; registrations are forgotten once the ego is more than ``MAX_AREA_M`` = 5 m away.
* The infraction penalty starts at 1 and is multiplied per event: pedestrian 0.50, vehicle 0.60, static
  0.65, red light 0.70, stop sign 0.80.
* Route deviation, blocked and timeout carry no multiplier; they end the route.
* Driving score = route completion x penalty; route completion is 100 when the route is completed.

Nothing here looks at detector parameters or metrics: the outcome is what the driving did.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["PENALTIES", "EpisodeScore", "Event"]

#: Leaderboard 1.0 penalty multipliers per event type.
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
class EpisodeScore:
    """Running score of one episode."""

    penalty: float = 1.0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("collisions_vehicle", "collisions_pedestrian", "collisions_static", "red_light", "stop_sign",
         "route_deviation", "blocked", "timeout"), 0))
    _last_hit_s: dict[int, float] = field(default_factory=dict)
    _registered: list[tuple[float, float]] = field(default_factory=list)

    def forget_far(self, x_m: float, y_m: float) -> None:
        """Drop registered collision locations more than ``MAX_AREA_M`` from the ego."""
        if self._registered:
            self._registered = [(x, y) for x, y in self._registered
                                if (x - x_m) ** 2 + (y - y_m) ** 2 <= MAX_AREA_M ** 2]

    def collision(self, frame: int, t_s: float, kind: str, actor_id: int, x_m: float, y_m: float) -> Event | None:
        """Register a contact; returns the event if it counts (else ``None``).

        Args:
            frame: Frame index.
            t_s: Simulation time.
            kind: ``collision_vehicle``, ``collision_pedestrian`` or ``collision_static``.
            actor_id: The other actor (-1 for static).
            x_m, y_m: Where (world frame).
        """
        if actor_id >= 0:
            last = self._last_hit_s.get(actor_id)
            if last is not None and t_s - last < MAX_ID_TIME_S:
                return None
        if any((x - x_m) ** 2 + (y - y_m) ** 2 < MIN_AREA_M ** 2 for x, y in self._registered):
            return None
        if actor_id >= 0:
            self._last_hit_s[actor_id] = t_s
        self._registered.append((x_m, y_m))
        pen = PENALTIES[kind]
        self.penalty *= pen
        self.counts[_COUNT_KEY[kind]] += 1
        desc = (f"Agent collided against object with type={_TYPE_WORD[kind]} and id={actor_id} "
                f"at (x={x_m:.1f}, y={y_m:.1f}, z=0.0)")
        return Event(frame, kind, actor_id, x_m, y_m, pen, desc)

    def termination(self, frame: int, kind: str, x_m: float, y_m: float, description: str) -> Event:
        """A route-ending event (``route_deviation``, ``blocked``, ``timeout``) or ``route_completed``."""
        if kind in self.counts:
            self.counts[kind] += 1
        return Event(frame, kind, -1, x_m, y_m, 1.0, description)

    def driving_score(self, route_completion: float) -> float:
        """``max(RC x penalty, 0)``, RC in [0, 100]."""
        return max(route_completion * self.penalty, 0.0)
