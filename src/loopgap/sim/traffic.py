"""Traffic of a route: lead vehicles (IDM), oncoming vehicles, crossing vehicles at junctions, crossing
pedestrians and parked cars, plus the "ghost" sites where detectors hallucinate objects.

Two kinds of actors:

* **Path actors** follow the route polyline at a lateral offset and ignore the ego: lead vehicles (ego lane,
  IDM car-following; they stop at red lights, stop signs and the odd jam), oncoming vehicles (left lane,
  reverse direction, constant speed) and parked cars (parking lane, static; ``ENCROACH_FRACTION`` of them
  stand partly in the ego lane). Their motion does not depend on
  the ego, so it is precomputed once per route as a timetable shared by every detector's episode.
* **Followers** come up behind the ego in its lane and follow it (IDM with a reaction time and a braking
  limit), so an ego that brakes hard can be rear-ended; they turn off at junctions. Their parameters are
  drawn per route, their motion is integrated per episode (:class:`Followers`).
* **Movers** cross the route on a straight line once triggered by the ego: a vehicle at a junction starts so
  that it would meet an ego driving at the speed limit (the ego must yield, as in Longest6's junction
  scenarios); a pedestrian steps onto the road only when the ego is far enough away to clear the ego lane
  even if the ego came at the speed limit (gap acceptance), and otherwise waits until it has passed; an
  optional fraction of jaywalkers do not look. Trigger times are per episode, so the outcome depends on how
  the ego drove.

Everything is drawn from :func:`loopgap.sim.routes.route_seed` (the route's seed), never from a detector's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.geometry import BOX_YAW, wrap_angle
from loopgap.sim.routes import CONTROL_LIGHT, CONTROL_STOP, LANE_WIDTH_M, RED, YELLOW, Route, route_seed

__all__ = ["CAR", "PEDESTRIAN", "Followers", "Traffic", "make_traffic"]

CAR, PEDESTRIAN = 0, 1
KIND_LEAD, KIND_ONCOMING, KIND_PARKED, KIND_CROSSING, KIND_PEDESTRIAN = range(5)
KIND_NAMES = ("lead", "oncoming", "parked", "crossing", "pedestrian")
#: Parking-lane centre, to the right of the route centre.
PARKING_OFFSET_M = -(0.5 * LANE_WIDTH_M + 1.3)
#: Sidewalk lines where pedestrians wait (right of the ego lane; left of the oncoming lane).
SIDEWALK_RIGHT_M = -(0.5 * LANE_WIDTH_M + 3.5)
SIDEWALK_LEFT_M = 1.5 * LANE_WIDTH_M + 2.0
#: How far out on its road a crossing vehicle waits for its trigger.
CROSS_START_M = 28.0
#: Deceleration at which a lead vehicle still stops for a yellow light (otherwise it goes through).
LIGHT_DECEL_MPS2 = 3.5
#: Lead vehicles wait this long at a stop sign.
STOP_SIGN_WAIT_S = (1.0, 2.5)
#: Fraction of parked cars that stand badly, partly in the ego lane (the planner must nudge around them).
ENCROACH_FRACTION = 0.15


@dataclass(frozen=True)
class Traffic:
    """The actors of one route. Actor ``a`` has ground-truth id ``a``.

    Attributes:
        cls: ``(A,)`` class codes.
        size: ``(A, 3)`` length, width, height.
        kind: ``(A,)`` kind codes (``KIND_*``).
        n_path: Actors ``0 .. n_path-1`` are path actors, the rest movers.
        path_offset: ``(n_path,)`` lateral offset from the route centre (left positive).
        path_reverse: ``(n_path,)`` drives against the route direction.
        s_table: ``(T, n_path)`` arc length per frame; NaN while the actor is off the route.
        v_table: ``(T, n_path)`` speed per frame.
        p0: ``(M, 2)`` movers' start points; ``u``: ``(M, 2)`` unit directions.
        speed: ``(M,)`` movers' speeds; ``path_len``: ``(M,)`` their path lengths.
        trigger_s: ``(M,)`` ego arc length from which a mover may start.
        conflict_s: ``(M,)`` arc length where a mover's path crosses the route.
        gap_accept: ``(M,)`` the mover waits for a safe gap (pedestrians).
        clear_s: ``(M,)`` time a gap-accepting mover needs to clear the ego lane.
        ghost_xy: ``(G, 2)`` world positions of ghost sites; ``ghost_yaw`` ``(G,)``; ``ghost_size`` ``(G, 3)``;
        ghost_cls: ``(G,)`` class codes.
        followers: The route's schedule of vehicles behind the ego.
        dt_s: Timetable step.
    """

    cls: NDArrayInt
    size: NDArrayFloat
    kind: NDArrayInt
    n_path: int
    path_offset: NDArrayFloat
    path_reverse: NDArrayBool
    s_table: NDArrayFloat
    v_table: NDArrayFloat
    p0: NDArrayFloat
    u: NDArrayFloat
    speed: NDArrayFloat
    path_len: NDArrayFloat
    trigger_s: NDArrayFloat
    conflict_s: NDArrayFloat
    gap_accept: NDArrayBool
    clear_s: NDArrayFloat
    ghost_xy: NDArrayFloat
    ghost_yaw: NDArrayFloat
    ghost_size: NDArrayFloat
    ghost_cls: NDArrayInt
    followers: Followers
    dt_s: float

    @property
    def num_actors(self) -> int:
        """Actors in total."""
        return int(self.cls.size)

    def path_state(self, route: Route, frame: int) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
        """World boxes ``(n_path, 7)``, velocities ``(n_path, 2)`` and presence ``(n_path,)`` at a frame."""
        k = min(frame, self.s_table.shape[0] - 1)
        s = self.s_table[k]
        present = np.isfinite(s)
        s0 = np.where(present, s, 0.0)
        x, y, h = route.at(s0, self.path_offset)
        yaw = np.where(self.path_reverse, h + np.pi, h)
        v = self.v_table[k]
        boxes = np.zeros((s.size, 7))
        boxes[:, 0], boxes[:, 1] = x, y
        boxes[:, 2] = 0.5 * self.size[: s.size, 2]
        boxes[:, 3:6] = self.size[: s.size]
        boxes[:, BOX_YAW] = wrap_angle(yaw)
        vel = np.stack([v * np.cos(yaw), v * np.sin(yaw)], axis=1)
        return boxes, vel, present


def _idm_timetable(route: Route, s0: NDArrayFloat, v0: NDArrayFloat, length: NDArrayFloat,
                   stops: NDArrayFloat, waits: NDArrayFloat, frames: int, dt: float) -> tuple[NDArrayFloat,
                                                                                            NDArrayFloat]:
    """IDM car-following of the lead vehicles (front first) with scheduled stops (stop signs, jams) and the
    route's traffic lights (a lead stops at a red light, and at a yellow one if it can do so at
    ``LIGHT_DECEL_MPS2``); ``(T, n)`` s and v."""
    n = s0.size
    s_tab = np.full((frames, n), np.nan)
    v_tab = np.zeros((frames, n))
    if n == 0:
        return s_tab, v_tab
    a_max, b, s_min, headway = 1.5, 2.5, 2.5, 1.4
    s = s0.astype(np.float64).copy()
    v = np.zeros(n)
    stop_i = np.zeros(n, dtype=np.int64)
    waited = np.zeros(n)
    idx = np.arange(n)
    end = route.length_m + 30.0
    lights = route.junction_control == CONTROL_LIGHT
    light_line = route.stop_line_s[lights]
    for k in range(frames):
        s_tab[k] = np.where(s <= route.length_m, s, np.nan)
        v_tab[k] = v
        limit = np.interp(np.clip(s + 10.0, 0, route.length_m), route.s, route.target_speed)
        want = np.minimum(v0, limit)
        gap = np.full(n, np.inf)
        dv = np.zeros(n)
        gap[1:] = s[:-1] - s[1:] - 0.5 * (length[:-1] + length[1:])
        dv[1:] = v[1:] - v[:-1]
        stop_at = stops[idx, np.minimum(stop_i, stops.shape[1] - 1)]
        stop_at = np.where(stop_i < stops.shape[1], stop_at, np.inf)
        gap_stop = stop_at - s - 0.5 * length
        use_stop = gap_stop < gap
        gap = np.where(use_stop, gap_stop, gap)
        dv = np.where(use_stop, v, dv)
        at_stop = use_stop & (gap_stop < 4.0) & (v < 0.3)
        waited = np.where(at_stop, waited + dt, waited)
        wait_len = waits[idx, np.minimum(stop_i, waits.shape[1] - 1)]
        done = at_stop & (waited >= wait_len)
        stop_i = stop_i + done
        waited = np.where(done, 0.0, waited)
        if light_line.size:
            state = route.light_state(k * dt)[lights]
            gap_l = light_line[None, :] - (s + 0.5 * length)[:, None]
            can_stop = v[:, None] ** 2 <= 2.0 * LIGHT_DECEL_MPS2 * np.maximum(gap_l, 0.0)
            halt = (gap_l > -0.5) & ((state[None, :] == RED) | ((state[None, :] == YELLOW) & can_stop))
            g_light = np.where(halt, np.maximum(gap_l, 0.0), np.inf).min(axis=1)
            use_l = g_light < gap
            gap = np.where(use_l, g_light, gap)
            dv = np.where(use_l, v, dv)
        s_star = s_min + v * headway + v * dv / (2 * np.sqrt(a_max * b))
        acc = a_max * (1 - (v / np.maximum(want, 0.1)) ** 4 - (np.maximum(s_star, 0) / np.maximum(gap, 0.1)) ** 2)
        acc = np.clip(acc, -8.0, a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s = s + 0.5 * (v + v_new) * dt
        v = v_new
        if (s > end).all():
            break  # every lead has left the route; the rest of the table stays NaN
    return s_tab, v_tab


@dataclass(frozen=True)
class Followers:
    """Vehicles that come up behind the ego, one at a time (their motion depends on the ego, so the episode
    loop integrates it; every parameter is drawn from the route's seed, so every detector meets the same
    drivers).

    Follower ``k`` appears ``delay_s[k]`` after follower ``k - 1`` left (the first one after the start),
    ``spawn_gap_m[k]`` behind the ego at the ego's speed; it follows the ego by the IDM with time headway
    ``headway_s[k]``, reacting to what the ego did ``reaction_s[k]`` ago, braking at most ``max_decel_mps2[k]``;
    it turns off at the first junction it passes where ``leaves[k, j]``.

    Attributes:
        size: ``(K, 3)`` length, width, height.
        delay_s, spawn_gap_m, headway_s, reaction_s, max_decel_mps2: ``(K,)``.
        leaves: ``(K, J)`` bool.
    """

    size: NDArrayFloat
    delay_s: NDArrayFloat
    spawn_gap_m: NDArrayFloat
    headway_s: NDArrayFloat
    reaction_s: NDArrayFloat
    max_decel_mps2: NDArrayFloat
    leaves: NDArrayBool

    @property
    def count(self) -> int:
        """Followers in the route's schedule."""
        return int(self.delay_s.size)


def make_traffic(route: Route, seed: int, frames: int, dt_s: float, density: float = 1.0,
                 jaywalkers: float = 0.0) -> Traffic:
    """Draw the traffic of a route.

    Args:
        route: The route.
        seed: Base seed (the route's seed sequence is derived from it and the route id).
        frames: Timetable length (the episode's frame budget).
        dt_s: Frame period.
        density: Multiplier on every traffic density (on top of the town's).
        jaywalkers: Fraction of pedestrians who do not look: they step out timed to meet an ego at the speed
            limit (a "dynamic object crossing" scenario), like the junction-crossing vehicles.

    Returns:
        The traffic.
    """
    rng = np.random.default_rng(route_seed(seed, route.route_id).spawn(1)[0])
    L = route.length_m
    dens = route.town.traffic * density
    limit = route.town.speed_mps
    km = L / 1000.0

    def car_sizes(k: int) -> NDArrayFloat:
        return np.stack([rng.uniform(4.2, 5.2, k), rng.uniform(1.8, 2.1, k), rng.uniform(1.4, 1.8, k)], axis=1)

    # Lead vehicles: ahead in the ego lane, slower than the limit, with jams/red lights to stop at.
    n_lead = int(min(6, 1 + rng.poisson(1.5 * dens * max(km, 0.3))))
    lead_s0 = np.sort(rng.uniform(25.0, max(40.0, min(L - 30.0, 60.0 + 250.0 * km)), n_lead))[::-1]
    lead_v0 = limit * rng.uniform(0.6, 0.95, n_lead)
    lead_size = car_sizes(n_lead)
    n_stops = max(1, int(np.ceil(3 * km)))
    jams = np.sort(rng.uniform(40.0, max(50.0, L - 10.0), (n_lead, n_stops)), axis=1)
    # Jams are rarer now that lights stop traffic by themselves.
    keep = rng.random((n_lead, n_stops)) < 0.25 * min(dens, 1.5)
    jams = np.where(keep, jams, np.inf)
    jam_waits = rng.uniform(3.0, 10.0, (n_lead, n_stops))
    sign_line = route.stop_line_s[route.junction_control == CONTROL_STOP]
    sign_waits = rng.uniform(*STOP_SIGN_WAIT_S, (n_lead, sign_line.size))
    stops = np.concatenate([jams, np.broadcast_to(sign_line, (n_lead, sign_line.size))], axis=1)
    waits = np.concatenate([jam_waits, sign_waits], axis=1)
    order = np.argsort(stops, axis=1, kind="stable")
    stops = np.take_along_axis(stops, order, axis=1)
    waits = np.take_along_axis(waits, order, axis=1)
    lead_s, lead_v = _idm_timetable(route, lead_s0, lead_v0, lead_size[:, 0], stops, waits, frames, dt_s)

    # Oncoming: constant speed against the route, spawned over the expected duration.
    t_exp = 2.0 * L / limit + 30.0
    v_onc_mean = 0.9 * limit
    n_onc = int(rng.poisson(dens * (L + v_onc_mean * t_exp) / 90.0))
    v_onc = limit * rng.uniform(0.8, 1.0, n_onc)
    s_onc0 = rng.uniform(0.0, L + v_onc * t_exp)
    t = np.arange(frames)[:, None] * dt_s
    onc_s = s_onc0[None, :] - v_onc[None, :] * t
    onc_s = np.where((onc_s >= 0) & (onc_s <= L), onc_s, np.nan)
    onc_v = np.broadcast_to(v_onc, onc_s.shape).copy()

    # Parked cars, away from junctions.
    n_park = int(rng.poisson(12 * dens * km))
    s_park = rng.uniform(15.0, max(16.0, L - 5.0), n_park)
    if route.junction_s.size and n_park:
        near = np.abs(s_park[:, None] - route.junction_s[None, :]).min(axis=1) < 20.0
        s_park = s_park[~near]
    # Cars do not park on top of each other: keep those at least 6.5 m behind the previous kept one.
    s_park = np.sort(s_park)
    keep = np.ones(s_park.size, dtype=bool)
    last = -np.inf
    for i, sp in enumerate(s_park.tolist()):  # a few dozen cars per route, once per route
        keep[i] = sp - last >= 6.5
        last = sp if keep[i] else last
    s_park = s_park[keep]
    n_park = s_park.size
    park_s = np.broadcast_to(s_park, (frames, n_park)).copy()
    # Some stand badly: 0.8-1.6 m into the ego lane.
    park_offset = PARKING_OFFSET_M + np.where(rng.random(n_park) < ENCROACH_FRACTION,
                                              rng.uniform(0.8, 1.6, n_park), 0.0)

    n_path = n_lead + n_onc + n_park
    path_offset = np.concatenate([np.zeros(n_lead), np.full(n_onc, LANE_WIDTH_M), park_offset])
    path_reverse = np.concatenate([np.zeros(n_lead, bool), np.ones(n_onc, bool), rng.random(n_park) < 0.3])
    s_table = np.concatenate([lead_s, onc_s, park_s], axis=1)
    v_table = np.concatenate([lead_v, onc_v, np.zeros((frames, n_park))], axis=1)
    path_size = np.concatenate([lead_size, car_sizes(n_onc), car_sizes(n_park)])
    path_kind = np.concatenate([np.full(n_lead, KIND_LEAD), np.full(n_onc, KIND_ONCOMING),
                                np.full(n_park, KIND_PARKED)])

    # Crossing vehicles at junctions: timed to meet an ego at the speed limit.
    js = route.junction_s[route.junction_s > 40.0]
    js = js[rng.random(js.size) < min(0.9, 0.6 * dens)]
    n_cross = js.size
    cx, cy, ch = route.at(js)
    side = np.where(rng.random(n_cross) < 0.5, 1.0, -1.0)
    normal = np.stack([-np.sin(ch), np.cos(ch)], axis=1)
    cross_p0 = np.stack([cx, cy], axis=1) + normal * (side * CROSS_START_M)[:, None]
    cross_u = -normal * side[:, None]
    cross_v = rng.uniform(5.0, 8.0, n_cross)
    v_app = np.interp(np.maximum(js - 25.0, 0.0), route.s, route.target_speed)
    cross_trigger = js - v_app * (CROSS_START_M / cross_v) * rng.uniform(0.9, 1.2, n_cross) - 3.85

    # Pedestrians: cross from one sidewalk to the other when the gap to the ego looks safe.
    n_ped = int(rng.poisson(4.0 * dens * km))
    ps = rng.uniform(40.0, max(41.0, L - 20.0), n_ped)
    from_right = rng.random(n_ped) < 0.5
    y_from = np.where(from_right, SIDEWALK_RIGHT_M, SIDEWALK_LEFT_M)
    y_to = np.where(from_right, SIDEWALK_LEFT_M, SIDEWALK_RIGHT_M)
    px0, py0, ph = route.at(ps, y_from)
    ped_p0 = np.stack([px0, py0], axis=1)
    ped_normal = np.stack([-np.sin(ph), np.cos(ph)], axis=1)
    ped_u = ped_normal * np.sign(y_to - y_from)[:, None]
    ped_v = rng.uniform(1.0, 1.6, n_ped)
    ped_len = np.abs(y_to - y_from)
    # Time to get from the sidewalk past the far edge of the ego lane (+0.5 m).
    far_edge = np.where(from_right, 0.5 * LANE_WIDTH_M + 0.5, -(0.5 * LANE_WIDTH_M + 0.5))
    ped_clear = np.abs(far_edge - y_from) / ped_v
    ped_size = np.stack([rng.uniform(0.4, 0.6, n_ped), rng.uniform(0.4, 0.6, n_ped),
                         rng.uniform(1.6, 1.9, n_ped)], axis=1)

    # Ghost sites: where detectors see things that are not there (bushes, poles, reflections).
    n_ghost = int(rng.poisson(45 * km)) + 1
    gs = rng.uniform(10.0, L, n_ghost)
    g_off = rng.uniform(-6.0, 6.0, n_ghost)
    gx, gy, gh = route.at(gs, g_off)
    ghost_cls = (rng.random(n_ghost) < 0.15).astype(np.int64)
    ghost_size = np.where(ghost_cls[:, None] == PEDESTRIAN, np.array([0.5, 0.5, 1.7]), np.array([4.5, 1.9, 1.5]))

    # Vehicles behind the ego, one at a time.
    k_f = max(2, int(np.ceil(L / 100.0)))
    followers = Followers(
        size=car_sizes(k_f),
        delay_s=rng.uniform(3.0, 25.0, k_f) / max(dens, 0.1),
        spawn_gap_m=rng.uniform(12.0, 30.0, k_f),
        headway_s=rng.uniform(0.6, 1.6, k_f),
        reaction_s=rng.uniform(0.4, 1.2, k_f),
        max_decel_mps2=rng.uniform(4.5, 7.5, k_f),
        leaves=rng.random((k_f, route.junction_s.size)) < 0.5,
    )

    # Drawn last, so that the fraction changes nothing else of the route's traffic.
    jaywalk = rng.random(n_ped) < jaywalkers
    v_ped_app = np.interp(np.maximum(ps - 25.0, 0.0), route.s, route.target_speed)
    # Reach the ego lane's centre when an ego at the limit would reach the crossing.
    ped_trigger = np.where(jaywalk, ps - v_ped_app * np.abs(y_from) / ped_v - 3.85, ps - 45.0)

    return Traffic(
        cls=np.concatenate([np.zeros(n_path + n_cross, np.int64), np.ones(n_ped, np.int64)]),
        size=np.concatenate([path_size, car_sizes(n_cross), ped_size]),
        kind=np.concatenate([path_kind, np.full(n_cross, KIND_CROSSING), np.full(n_ped, KIND_PEDESTRIAN)]),
        n_path=n_path,
        path_offset=path_offset,
        path_reverse=path_reverse,
        s_table=s_table,
        v_table=v_table,
        p0=np.concatenate([cross_p0, ped_p0]).reshape(-1, 2),
        u=np.concatenate([cross_u, ped_u]).reshape(-1, 2),
        speed=np.concatenate([cross_v, ped_v]),
        path_len=np.concatenate([np.full(n_cross, 2 * CROSS_START_M), ped_len]),
        trigger_s=np.concatenate([cross_trigger, ped_trigger]),
        conflict_s=np.concatenate([js, ps]),
        gap_accept=np.concatenate([np.zeros(n_cross, bool), ~jaywalk]),
        clear_s=np.concatenate([np.zeros(n_cross), ped_clear]),
        ghost_xy=np.stack([gx, gy], axis=1),
        ghost_yaw=wrap_angle(gh + rng.uniform(-0.3, 0.3, n_ghost)),
        ghost_size=ghost_size,
        ghost_cls=ghost_cls,
        followers=followers,
        dt_s=dt_s,
    )
