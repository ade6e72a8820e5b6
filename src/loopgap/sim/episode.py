"""The closed loop: many episodes of one route stepped in lockstep, each recorded through ``EpisodeWriter``.

Every frame, for every running episode:

    world (GT) -> detector profile -> score threshold + NMS -> tracker -> planner -> PID -> bicycle model

The world, the detector, NMS, the planner (one torch call for all episodes, plus the same planner on ground
truth, logged only) and the controller are vectorised over the episodes of the batch; the tracker and the
writers are per episode. Collisions are checked on ground-truth boxes at every frame, before the ego moves.
An episode ends when its route is completed, or it deviates (> 30 m), is blocked (standstill) or times out;
its outcome is scored from what happened (:mod:`loopgap.sim.scoring`).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from loopgap import routes
from loopgap.agent.controller import BicycleModel, ControllerConfig, PlantController, VehicleConfig
from loopgap.agent.planner import ROUTE_POINTS, ROUTE_SPACING_M, WAYPOINT_DT_S, Planner
from loopgap.agent.postprocess import PostprocessConfig, bev_overlap, postprocess
from loopgap.agent.tracker import Tracker, TrackerConfig, Tracks
from loopgap.config import AgentConfig, SimConfig
from loopgap.geometry import (
    BEV_OF_BOX,
    bev_area_intersection_pairs,
    world_to_ego_points,
    world_to_ego_velocities,
    world_to_ego_yaws,
    wrap_angle,
)
from loopgap.logs import EpisodeMeta, EpisodeWriter
from loopgap.logs.contract import CLASSES
from loopgap.sim import foxglove as fox
from loopgap.sim.detector import DetectorState, Phantoms, PlannerDelay, detect, get_profile, phantom_sites
from loopgap.sim.lidar import synth_cloud
from loopgap.sim.routes import CONTROL_LIGHT, CONTROL_STOP, GREEN, LANE_WIDTH_M, RED, STOP_ZONE_M, YELLOW, Route
from loopgap.sim.scoring import (
    STOP_SPEED_MPS,
    EpisodeScore,
    Event,
    InRouteTest,
    OutsideRouteLanesTest,
    RedLightTest,
    StopTest,
)
from loopgap.sim.traffic import KIND_PARKED, PARKING_OFFSET_M, PEDESTRIAN, Followers, Traffic

__all__ = ["EGO_LENGTH_M", "EGO_WIDTH_M", "EpisodeOutcome", "EpisodeSpec", "run_route_batch"]

EGO_LENGTH_M = 4.9
EGO_WIDTH_M = 2.1
EGO_HEIGHT_M = 1.5
#: Rear axle (the ego frame's origin) to the box centre.
EGO_CENTRE_X_M = 1.4
#: Beyond this lateral offset the ego is on the kerb (a static collision).
KERB_OFFSET_M = 5.0
BLOCKED_SPEED_MPS = 0.1
#: A pedestrian does not step out in front of a car closer than this, even a stopped one.
PED_MIN_GAP_M = 12.0
#: Pedestrians look for a gap once the ego is this close to their crossing.
PED_LOOK_M = 80.0
#: The blocked rule is scaled to the route length, but never below this: a lawful wait at a red light (at most
#: ~19 s) or a stop sign must not count as blocked.
MIN_BLOCKED_S = 30.0
#: ``RouteCompletionTest.DISTANCE_THRESHOLD``: the ego must come this close to the last route point.
COMPLETION_DISTANCE_M = 10.0
#: The planner stops for a yellow light if it can at this deceleration (else it goes on).
LIGHT_STOP_DECEL_MPS2 = 3.0
#: Where the ego's front bumper stands before a stop line.
STOP_BEFORE_LINE_M = 0.5
#: A stop sign counts as obeyed by the planner once it stood (< 0.1 m/s) with its front this close to the line.
STOP_DONE_M = 6.0
#: Width of the parking lane (for ``OutsideRouteLanesTest``).
PARKING_WIDTH_M = 2.6
#: Followers farther behind than this turn off.
FOLLOWER_GIVE_UP_M = 80.0
#: Junctions count as such (no wrong-lane check) from their entry to this far past the end of a turn.
JUNCTION_EXIT_M = 10.0
#: Route points logged on ``/route`` (every n-th of the 1 m samples).
ROUTE_LOG_STEP = 2
#: The ego's BEV box in its own frame (``geometry.BEV_COLUMNS``), and its rear bumper behind the rear axle.
_EGO_BEV = np.array([[EGO_CENTRE_X_M, 0.0, EGO_LENGTH_M, EGO_WIDTH_M, 0.0]])
_EGO_REAR_BACK_M = 0.5 * EGO_LENGTH_M - EGO_CENTRE_X_M


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: a model on the batch's route."""

    model: str
    repetition: int
    path: Path


@dataclass(frozen=True)
class EpisodeOutcome:
    """What an episode produced (also written as ``/episode/outcome``)."""

    model: str
    route_id: int
    town: str
    repetition: int
    path: str
    status: str
    driving_score: float
    route_completion: float
    infraction_penalty: float
    collisions_vehicle: int
    collisions_pedestrian: int
    collisions_static: int
    frames: int
    duration_s: float

    @property
    def collisions(self) -> int:
        """All collisions."""
        return self.collisions_vehicle + self.collisions_pedestrian + self.collisions_static


def episode_seed(seed: int, route_id: int, model: str, repetition: int, stream: int = 0) -> np.random.SeedSequence:
    """The seed of one episode's random stream (detector noise, or ``stream=1``: the LiDAR cloud)."""
    return np.random.SeedSequence([int(seed), int(route_id), zlib.crc32(model.encode()), int(repetition), stream])


def phantom_seed(seed: int, route_id: int, model: str) -> np.random.SeedSequence:
    """The seed of a detector's persistent false positives on a route: the same in every repetition, as a real
    detector hallucinates the same structures whenever it drives by."""
    return np.random.SeedSequence([int(seed), int(route_id), zlib.crc32(model.encode()), 0x9A47])


def _ego_poses(pose: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """The ``(B,)`` arrays ``(x, y, yaw)`` of a batch's ego poses as ``(B, 1, 3)``, which the
    :mod:`loopgap.geometry` transforms broadcast over each episode's ``A`` objects."""
    return np.stack(pose, axis=-1)[:, None]


class _Projector:
    """Arc length and lateral offset of ego positions on the route (windowed search, monotone)."""

    def __init__(self, route: Route) -> None:
        self.route = route
        self.xy = route.xy
        self.tan = np.stack([np.cos(route.heading), np.sin(route.heading)], axis=1)

    def project(self, x: np.ndarray, y: np.ndarray, s_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.xy.shape[0]
        base = np.clip(np.round(s_prev).astype(np.int64) - 3, 0, n - 1)
        win = np.clip(base[:, None] + np.arange(20)[None, :], 0, n - 1)
        d2 = (self.xy[win, 0] - x[:, None]) ** 2 + (self.xy[win, 1] - y[:, None]) ** 2
        i = win[np.arange(win.shape[0]), np.argmin(d2, axis=1)]
        rx, ry = x - self.xy[i, 0], y - self.xy[i, 1]
        along = self.route.s[i] + rx * self.tan[i, 0] + ry * self.tan[i, 1]
        lat = self.tan[i, 0] * ry - self.tan[i, 1] * rx
        return np.clip(along, 0.0, self.route.length_m), lat

    def ahead(self, s: np.ndarray, pose: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
        """``(B, ROUTE_POINTS, 3)`` route ahead in each ego frame (straight extension past the end)."""
        route = self.route
        ss = s[:, None] + ROUTE_SPACING_M * np.arange(ROUTE_POINTS)[None, :]
        inside = np.minimum(ss, route.length_m)
        x, y, h = route.at(inside)
        extra = ss - inside
        x = x + np.cos(h) * extra
        y = y + np.sin(h) * extra
        v = np.interp(inside, route.s, route.target_speed)
        rel = world_to_ego_points(np.stack([x, y], axis=-1), _ego_poses(pose))
        return np.concatenate([rel, v[..., None]], axis=-1)


def _pack_planner_inputs(rows: np.ndarray, slot: np.ndarray, gt: np.ndarray, gt_vel: np.ndarray,
                         gt_cls: np.ndarray, gt_sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Padded planner objects ``(2B, N, 8)`` float32 and mask ``(2B, N)``: the ``B`` perception scenes (tracks
    ``rows`` ``(M, 8)``, sorted by scene ``slot``) then the ``B`` ground-truth scenes (``gt_sel`` of ``gt``)."""
    b = gt.shape[0]
    p_count = np.bincount(slot, minlength=b)
    g_count = gt_sel.sum(axis=1)
    n = max(1, int(p_count.max(initial=0)), int(g_count.max(initial=0)))
    out = np.zeros((2 * b, n, 8), dtype=np.float32)
    mask = np.zeros((2 * b, n), dtype=bool)
    pos = np.arange(slot.size) - np.searchsorted(slot, slot, side="left")
    out[slot, pos] = rows
    mask[slot, pos] = True
    gb, ga = np.nonzero(gt_sel)
    gpos = np.arange(gb.size) - np.searchsorted(gb, gb, side="left")
    g = gt[gb, ga]
    out[b + gb, gpos, :5] = g[:, [0, 1, 6, 3, 4]]
    out[b + gb, gpos, 5:7] = gt_vel[gb, ga]
    out[b + gb, gpos, 7] = gt_cls[ga]
    mask[b + gb, gpos] = True
    return out, mask


def _planner_rows(boxes: np.ndarray, vel: np.ndarray, cls: np.ndarray) -> np.ndarray:
    """``(N, 8)`` planner object rows from boxes ``(N, 7)``, velocities and classes."""
    return np.concatenate([boxes[:, [0, 1, 6, 3, 4]], vel, cls[:, None].astype(np.float64)], axis=1)


#: Ego poses within this distance of an actor's centre get the exact box-overlap test.
COLLISION_CHECK_RADIUS_M = 8.0
#: BEV overlap area (m^2) from which two boxes are in contact (touching corners are not a collision).
CONTACT_AREA_M2 = 1e-3
#: A pedestrian crosses only if the ego reaches the crossing this much later than the pedestrian clears it.
PED_CLEAR_MARGIN_S = 1.5
#: A crossing this far behind the ego's front is no longer in its way.
PED_BEHIND_M = -3.0
#: A pinned ego (a car in front) is held in place unless it steers away harder than this.
PINNED_STEER = 0.2
#: ``RunningRedLightTest`` checks the lane within this share of a lane width of the stop line's centre.
RED_LIGHT_LANE_SHARE = 0.4
#: The tail point whose crossing of a stop line ``RunningRedLightTest`` checks: 0.8 half-lengths behind the
#: box centre, measured from the rear axle (the ego frame's origin).
TAIL_BACK_M = EGO_CENTRE_X_M - 0.8 * 0.5 * EGO_LENGTH_M
#: A junction counts from this far before its entry (for the wrong-lane check).
JUNCTION_ENTRY_M = 2.0
#: A stop line counts as passed once the ego's front is this far beyond it.
LINE_PASSED_M = -1.0
#: ``RouteCompletionTest``: the share of the route that must be passed.
COMPLETION_SHARE = 0.99


@dataclass(frozen=True)
class _Setup:
    """What stays fixed while a batch runs: the route's world and rules, and the agent's settings."""

    route: Route
    traffic: Traffic
    specs: Sequence[EpisodeSpec]
    sim: SimConfig
    agent: AgentConfig
    planner: Planner
    lidar: bool
    foxglove: bool
    dt: float
    timeout_s: float
    blocked_s: float
    max_frames: int
    post_cfg: PostprocessConfig
    visible: np.ndarray  # (C,) which classes the planner sees
    oracle: np.ndarray  # (B,) episodes whose planner is handed the ground truth
    n_tr: int  # traffic actors (path followers, then movers); followers come after them
    n_act: int
    cls_all: np.ndarray  # (n_act,)
    map_static: np.ndarray  # (n_act,) parked cars: static meshes in CARLA
    size: np.ndarray  # (n_act, 3)
    mover_yaw: np.ndarray  # (movers,)
    limit_at_conflict: np.ndarray  # (movers,) the speed limit where each mover crosses the route
    line: np.ndarray  # (J,) stop lines (arc length)
    line_x: np.ndarray
    line_y: np.ndarray
    is_light: np.ndarray  # (J,)
    is_stop: np.ndarray  # (J,)
    j_lo: np.ndarray  # (J,) where each junction counts as such, for the wrong-lane check
    j_hi: np.ndarray
    projector: _Projector
    phantoms: _PhantomTable

    @property
    def b(self) -> int:
        """Episodes in the batch."""
        return len(self.specs)

    @property
    def movers(self) -> int:
        """Actors that cross the route once (pedestrians and crossing vehicles)."""
        return self.n_tr - self.traffic.n_path


@dataclass
class _State:
    """What the frames change: the agents, the criteria, the writers and the per-episode progress (``(B, ...)``)."""

    det_state: DetectorState
    tracker: Tracker
    delay: PlannerDelay
    controller: PlantController
    ego: BicycleModel
    followers: _FollowerState
    scores: list[EpisodeScore]
    writers: list[EpisodeWriter]
    lidar_rngs: list[np.random.Generator]
    red_test: RedLightTest
    stop_test: StopTest
    out_test: OutsideRouteLanesTest
    route_test: InRouteTest
    stop_done: np.ndarray  # (B, J) the ego stood at this stop sign
    light_stop: np.ndarray  # (B, J) the planner decided to stop for this yellow light
    light_seen: np.ndarray  # (B, J) this yellow phase was seen (the decision is taken)
    tail_prev: np.ndarray  # (B,)
    t_start: np.ndarray  # (B, movers) when each mover set off in each episode (inf: not yet)
    removed: np.ndarray  # (B, n_act) actors out of the scene (a pedestrian knocked over)
    s_ego: np.ndarray
    best_s: np.ndarray
    still_s: np.ndarray
    running: np.ndarray
    outcomes: list[EpisodeOutcome | None]


@dataclass
class _Frame:
    """One frame of the running episodes ``ia``; arrays are over them (``na`` rows)."""

    k: int
    t: float
    ia: np.ndarray
    pose: tuple[np.ndarray, np.ndarray, np.ndarray]
    s: np.ndarray  # (na,) arc length of each ego on the route (projected this frame)
    lat: np.ndarray
    progress: np.ndarray
    speed: np.ndarray
    gt: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (na, n_act, 7) boxes in each ego frame
    rvel: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (na, n_act, 2)
    rel: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (na, n_act, 2)
    near: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (na, n_act) present within gt_radius_m
    new_events: list[list[Event]] = field(default_factory=list)
    pinned: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deviated: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lights: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def na(self) -> int:
        """Running episodes."""
        return int(self.ia.size)


@dataclass(frozen=True)
class _Perception:
    """The frame's detections after NMS (``d_*``, concatenated, ``bounds`` per episode) and confirmed tracks."""

    d_boxes: np.ndarray
    d_cls: np.ndarray
    d_scores: np.ndarray
    d_vel: np.ndarray
    bounds: np.ndarray
    shown: Tracks
    s_slot: np.ndarray
    t_bounds: np.ndarray


def run_route_batch(
    route: Route,
    traffic: Traffic,
    specs: Sequence[EpisodeSpec],
    *,
    seed: int,
    sim: SimConfig,
    agent: AgentConfig,
    planner: Planner,
    planner_name: str = "loopgap-rule",
    lidar: bool = False,
    foxglove: bool = False,
    on_episode_done: Callable[[EpisodeOutcome], None] | None = None,
) -> list[EpisodeOutcome]:
    """Run every episode of ``specs`` on ``route`` in lockstep, writing one MCAP file each.

    Each frame runs the phases in order: observe (where each ego is on the route), world (ground truth),
    criteria (before anything moves), perceive, map hazards, plan, control, log, terminate, move.

    Args:
        route: The route.
        traffic: Its traffic (timetable at least as long as the timeout).
        specs: The episodes (model, repetition, output path).
        seed: Base seed (episode streams derive from it).
        sim: Simulator settings (frame rate, blocked and timeout rules, GT radius).
        agent: Agent settings (post-processing, tracker, visible classes).
        planner: Planner implementing the tensor interface.
        planner_name: Written into the episode metadata.
        lidar: Also write a synthetic point cloud per frame.
        foxglove: Also write a Foxglove SceneUpdate per frame.
        on_episode_done: Called with each outcome as soon as its episode ends.

    Returns:
        The outcomes, in ``specs`` order.
    """
    setup = _make_setup(route, traffic, specs, seed=seed, sim=sim, agent=agent, planner=planner, lidar=lidar,
                        foxglove=foxglove)
    st = _make_state(setup, seed, planner_name)
    try:
        for k in range(setup.max_frames):
            ia = np.flatnonzero(st.running)
            if ia.size == 0:
                break
            fr = _observe(setup, st, k, ia)
            _world(setup, st, fr)
            _criteria(setup, st, fr)
            perc = _perceive(setup, st, fr)
            stand = _stand_distance(setup, st, fr)
            wp_perc, wp_gt = _plan(setup, st, fr, perc, stand)
            controls = st.controller.step(wp_perc, fr.speed, idx=ia)
            _log(setup, st, fr, perc, wp_perc, wp_gt, controls)
            _terminate(setup, st, fr, on_episode_done)
            _move(setup, st, fr, controls)
    finally:
        for w in st.writers:
            w.close()
    return [o for o in st.outcomes if o is not None]


def _make_setup(route: Route, traffic: Traffic, specs: Sequence[EpisodeSpec], *, seed: int, sim: SimConfig,
                agent: AgentConfig, planner: Planner, lidar: bool, foxglove: bool) -> _Setup:
    length = route.length_m
    timeout_s = sim.timeout_s_per_m * length + sim.timeout_offset_s
    visible = np.zeros(len(CLASSES), dtype=bool)
    for name in agent.planner_classes:
        visible[CLASSES.index(name)] = True
    profiles = [get_profile(sp.model) for sp in specs]
    fol = traffic.followers
    n_tr, n_fol = traffic.num_actors, fol.count
    movers = n_tr - traffic.n_path
    line = route.stop_line_s
    line_x, line_y, _ = route.at(line)  # where infractions are reported (the light's or sign's stop line)
    arc = np.where(route.junction_turn != 0, 0.5 * np.pi * route.town.turn_radius_m, 0.0)
    return _Setup(
        route=route, traffic=traffic, specs=specs, sim=sim, agent=agent, planner=planner, lidar=lidar,
        foxglove=foxglove, dt=1.0 / sim.hz, timeout_s=timeout_s,
        blocked_s=max(MIN_BLOCKED_S, sim.blocked_time_s * length / sim.blocked_reference_m),
        max_frames=int(np.ceil(timeout_s * sim.hz)) + 1,
        post_cfg=PostprocessConfig(agent.score_threshold, agent.nms_iou), visible=visible,
        oracle=np.array([p.oracle_planner for p in profiles], dtype=bool),
        n_tr=n_tr, n_act=n_tr + n_fol,
        cls_all=np.concatenate([traffic.cls, np.zeros(n_fol, np.int64)]),
        # Parked cars stand for the parked vehicles baked into CARLA's towns: static meshes, not actors
        # (carla-simulator/carla#2343). The collision sensor reports such a mesh as a fake actor with id 0 and
        # type "static.<tag>" ("static.vehicle"; ActorRegistry.cpp, FindOrFake/MakeView), which CollisionTest
        # counts as a static collision and never remembers as its last id.
        map_static=np.concatenate([traffic.kind == KIND_PARKED, np.zeros(n_fol, bool)]),
        size=np.concatenate([traffic.size, fol.size]),
        mover_yaw=np.arctan2(traffic.u[:, 1], traffic.u[:, 0]) if movers else np.zeros(0),
        # Pedestrians judge the gap as if the car came at least at the speed limit: they do not bet on a slow
        # or waiting car staying slow (which the default planner, blind to pedestrians like PlanT, would punish).
        limit_at_conflict=(np.interp(traffic.conflict_s, route.s, route.target_speed) if movers else np.zeros(0)),
        line=line, line_x=line_x, line_y=line_y, is_light=route.junction_control == CONTROL_LIGHT,
        is_stop=route.junction_control == CONTROL_STOP, j_lo=route.junction_s - JUNCTION_ENTRY_M,
        j_hi=route.junction_s + arc + JUNCTION_EXIT_M, projector=_Projector(route),
        # Persistent false positives: world-anchored, one set per (route, detector).
        phantoms=_PhantomTable.build(route, [phantom_sites(p, phantom_seed(seed, route.route_id, sp.model), length)
                                             for p, sp in zip(profiles, specs, strict=True)]),
    )


def _make_state(setup: _Setup, seed: int, planner_name: str) -> _State:
    route, sim, agent, b = setup.route, setup.sim, setup.agent, setup.b
    specs = setup.specs
    rngs = [np.random.default_rng(episode_seed(seed, route.route_id, sp.model, sp.repetition)) for sp in specs]
    lidar_rngs = [np.random.default_rng(episode_seed(seed, route.route_id, sp.model, sp.repetition, 1))
                  for sp in specs]
    trk_cfg = TrackerConfig((agent.tracker_gate_car_m, agent.tracker_gate_pedestrian_m), agent.tracker_max_misses,
                            agent.min_track_hits)
    writers = []
    keep = np.unique(np.append(np.arange(0, route.s.size, ROUTE_LOG_STEP), route.s.size - 1))
    for sp in specs:
        sp.path.parent.mkdir(parents=True, exist_ok=True)
        w = EpisodeWriter(sp.path, EpisodeMeta(model=sp.model, route_id=routes.route_id(route.route_id),
                                               town=route.town.name,
                                               repetition=sp.repetition, hz=sim.hz,
                                               detector=get_profile(sp.model).architecture,
                                               planner=planner_name, seed=seed))
        w.write_route(0, route_id=route.route_id, town=route.town.name, x_m=route.xy[keep, 0],
                      y_m=route.xy[keep, 1], target_speed_mps=route.target_speed[keep], length_m=route.length_m)
        writers.append(w)
    lanes = np.array([[0.0, LANE_WIDTH_M], [LANE_WIDTH_M, LANE_WIDTH_M], [PARKING_OFFSET_M, PARKING_WIDTH_M]])
    j = setup.line.size
    return _State(
        det_state=DetectorState([get_profile(sp.model) for sp in specs], rngs, setup.n_act,
                                setup.traffic.ghost_xy.shape[0], setup.phantoms.counts),
        tracker=Tracker(trk_cfg, setup.dt, n_scenes=b), delay=PlannerDelay([get_profile(sp.model) for sp in specs]),
        controller=PlantController(ControllerConfig(), b),
        ego=BicycleModel(VehicleConfig(), np.full(b, route.xy[0, 0]), np.full(b, route.xy[0, 1]),
                         np.full(b, route.heading[0]), np.zeros(b)),
        followers=_FollowerState(setup.traffic.followers, b, setup.dt),
        scores=[EpisodeScore(stop_sign_penalty=sim.stop_sign_penalty) for _ in specs], writers=writers,
        lidar_rngs=lidar_rngs,
        red_test=RedLightTest(setup.line, setup.is_light, b, RED_LIGHT_LANE_SHARE * LANE_WIDTH_M),
        stop_test=StopTest(setup.line, setup.is_stop, STOP_ZONE_M, b),
        out_test=OutsideRouteLanesTest(b, lanes, 0.5 * LANE_WIDTH_M), route_test=InRouteTest(b, route.length_m),
        stop_done=np.zeros((b, j), dtype=bool), light_stop=np.zeros((b, j), dtype=bool),
        light_seen=np.zeros((b, j), dtype=bool), tail_prev=np.full(b, -np.inf),
        t_start=np.full((b, setup.movers), np.inf), removed=np.zeros((b, setup.n_act), dtype=bool),
        s_ego=np.zeros(b), best_s=np.zeros(b), still_s=np.zeros(b), running=np.ones(b, dtype=bool),
        outcomes=[None] * b,
    )


def _observe(setup: _Setup, st: _State, k: int, ia: np.ndarray) -> _Frame:
    """Where each running ego is on the route, and how far it got."""
    ego = st.ego
    pose = (ego.x[ia], ego.y[ia], ego.yaw[ia])
    s, lat = setup.projector.project(ego.x[ia], ego.y[ia], st.s_ego[ia])
    st.s_ego[ia] = s
    progress = np.maximum(s - st.best_s[ia], 0.0)
    st.best_s[ia] = np.maximum(st.best_s[ia], s)
    speed = ego.speed[ia]
    st.followers.record(ia, k, s, speed)
    return _Frame(k=k, t=k * setup.dt, ia=ia, pose=pose, s=s, lat=lat, progress=progress, speed=speed)


def _movers(setup: _Setup, st: _State, fr: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World positions ``(na, M, 2)``, velocities and presence of the actors that cross the route once: each sets
    off when its gap rule (or its trigger, for a careless one) says so, in each episode separately."""
    traffic, ia, na, m = setup.traffic, fr.ia, fr.na, setup.movers
    if not m:
        return np.zeros((na, 0, 2)), np.zeros((na, 0, 2)), np.zeros((na, 0), dtype=bool)
    s_front = fr.s + EGO_CENTRE_X_M + 0.5 * EGO_LENGTH_M
    waiting = ~np.isfinite(st.t_start[ia])
    dist = traffic.conflict_s[None, :] - s_front[:, None]
    tta = dist / np.maximum(fr.speed[:, None], setup.limit_at_conflict[None, :])
    gap_ok = (((dist > PED_MIN_GAP_M) & (dist <= PED_LOOK_M) & (tta > traffic.clear_s[None, :] + PED_CLEAR_MARGIN_S))
              | (dist < PED_BEHIND_M))
    go = np.where(traffic.gap_accept[None, :], gap_ok, s_front[:, None] >= traffic.trigger_s[None, :])
    ts = st.t_start[ia]
    ts[waiting & go] = fr.t
    st.t_start[ia] = ts
    travelled = np.clip(traffic.speed[None, :] * (fr.t - ts), 0.0, traffic.path_len[None, :])
    travelled = np.where(np.isfinite(ts), travelled, 0.0)
    moving = np.isfinite(ts) & (travelled < traffic.path_len[None, :])
    mxy = traffic.p0[None] + traffic.u[None] * travelled[..., None]
    mvel = np.where(moving[..., None], traffic.u[None] * traffic.speed[None, :, None], 0.0)
    return mxy, mvel, travelled < traffic.path_len[None, :]


def _world(setup: _Setup, st: _State, fr: _Frame) -> None:
    """The ground truth of the frame in each ego frame: boxes, velocities, and which are within range."""
    route, traffic, ia, na = setup.route, setup.traffic, fr.ia, fr.na
    n_path, m = traffic.n_path, setup.movers
    pb, pv, pp = traffic.path_state(route, fr.k)
    mxy, mvel, m_present = _movers(setup, st, fr)
    fxy, fyaw, fvel, f_present = st.followers.world(route, ia)
    wxy = np.concatenate([np.broadcast_to(pb[None, :, :2], (na, n_path, 2)), mxy, fxy], axis=1)
    wyaw = np.concatenate([np.broadcast_to(pb[None, :, 6], (na, n_path)),
                           np.broadcast_to(setup.mover_yaw[None, :], (na, m)), fyaw], axis=1)
    wvel = np.concatenate([np.broadcast_to(pv[None], (na, n_path, 2)), mvel, fvel], axis=1)
    present = np.concatenate([np.broadcast_to(pp[None], (na, n_path)), m_present, f_present],
                             axis=1) & ~st.removed[ia]
    ego_pose = _ego_poses(fr.pose)
    rel, ryaw = world_to_ego_points(wxy, ego_pose), world_to_ego_yaws(wyaw, ego_pose)
    fr.rvel = world_to_ego_velocities(wvel, ego_pose)
    gt = np.zeros((na, setup.n_act, 7))
    gt[..., :2] = rel
    gt[..., 2] = 0.5 * setup.size[None, :, 2]
    gt[..., 3:6] = setup.size[None]
    gt[..., 6] = ryaw
    fr.gt, fr.rel = gt, rel
    fr.near = present & (np.hypot(rel[..., 0], rel[..., 1]) <= setup.sim.gt_radius_m)


def _collisions(setup: _Setup, st: _State, fr: _Frame) -> None:
    """``CollisionTest`` on the ground-truth boxes: contact with actors and parked cars, and the kerb."""
    ia, pose, k, t = fr.ia, fr.pose, fr.k, fr.t
    for j in range(fr.na):
        cz = st.scores[ia[j]].collisions
        if not cz.idle:
            cz.update(t, float(pose[0][j]), float(pose[1][j]))
    fr.pinned = np.zeros(fr.na, dtype=bool)
    close = fr.near & (np.hypot(fr.rel[..., 0] - EGO_CENTRE_X_M, fr.rel[..., 1]) < COLLISION_CHECK_RADIUS_M)
    if close.any():
        bi, ai = np.nonzero(close)
        other = fr.gt[bi, ai][:, BEV_OF_BOX]
        mine = np.repeat(_EGO_BEV, bi.size, axis=0)
        hit = bev_overlap(mine, other)
        if hit.any():
            hit[hit] = bev_area_intersection_pairs(mine[hit], other[hit]) > CONTACT_AREA_M2
        for j, a_id in zip(bi[hit].tolist(), ai[hit].tolist(), strict=True):
            e = ia[j]
            is_ped = setup.cls_all[a_id] == PEDESTRIAN
            if setup.map_static[a_id]:
                kind, other_id = "collision_static", -1
            else:
                kind, other_id = ("collision_pedestrian" if is_ped else "collision_vehicle"), a_id
            ev = st.scores[e].collision(k, t, kind, other_id, float(pose[0][j]), float(pose[1][j]))
            if ev is not None:
                fr.new_events[j].append(ev)
            if is_ped:
                st.removed[e, a_id] = True  # knocked over: out of the scene
            elif a_id >= setup.n_tr:
                st.followers.hit[e] = True  # rear-ended: the follower cannot drive through the ego
            elif fr.rel[j, a_id, 0] > EGO_CENTRE_X_M:
                fr.pinned[j] = True  # the ego cannot drive through a car
    for j in np.flatnonzero(np.abs(fr.lat) > KERB_OFFSET_M).tolist():
        ev = st.scores[ia[j]].collision(k, t, "collision_static", -1, float(pose[0][j]), float(pose[1][j]))
        if ev is not None:
            fr.new_events[j].append(ev)


def _criteria(setup: _Setup, st: _State, fr: _Frame) -> None:
    """Every leaderboard criterion on the frame, before anything moves (:mod:`loopgap.sim.scoring`)."""
    route, ia, lat = setup.route, fr.ia, fr.lat
    fr.new_events = [[] for _ in range(fr.na)]
    _collisions(setup, st, fr)
    fr.lights = route.light_state(fr.t)
    s_ego = fr.s
    tail = s_ego + TAIL_BACK_M
    s_centre = s_ego + EGO_CENTRE_X_M
    along_lane = (np.abs(lat) < 0.5 * LANE_WIDTH_M) & (np.cos(wrap_angle(fr.pose[2] - np.interp(
        s_ego, route.s, route.heading))) > 0.0)
    ran = [("red_light", "Agent ran a red light {id}", hit)
           for hit in st.red_test.step(ia, st.tail_prev[ia], tail, lat, fr.lights == RED)]
    ran += [("stop_sign", "Agent ran a stop with id={id}", hit)
            for hit in st.stop_test.step(ia, s_centre, fr.speed, along_lane)]
    st.tail_prev[ia] = tail
    for kind, what, (j, jn) in ran:
        lx, ly = float(setup.line_x[jn]), float(setup.line_y[jn])
        fr.new_events[j].append(st.scores[ia[j]].infraction(
            fr.k, kind, lx, ly, what.format(id=jn) + f" at (x={lx:.3f}, y={ly:.3f}, z=0.0)", actor_id=int(jn)))
    in_junction = ((s_centre[:, None] >= setup.j_lo[None, :]) & (s_centre[:, None] <= setup.j_hi[None, :])).any(axis=1)
    st.out_test.step(ia, fr.progress, lat, in_junction)
    fr.deviated = st.route_test.step(ia, fr.progress, np.abs(lat))


def _perceive(setup: _Setup, st: _State, fr: _Frame) -> _Perception:
    """Detector profile -> score threshold + NMS -> tracker, for every running episode."""
    traffic, ia, na, pose = setup.traffic, fr.ia, fr.na, fr.pose
    # Only actors and ghost sites in range of some episode are handed to the detector.
    acols = np.flatnonzero(fr.near.any(axis=0))
    # (n_ghost,) world sites against (na, 1, 3) poses broadcast to (na, n_ghost).
    ego_pose = _ego_poses(pose)
    grel_all = world_to_ego_points(traffic.ghost_xy, ego_pose)
    gyaw_all = world_to_ego_yaws(traffic.ghost_yaw, ego_pose)
    gcols = np.flatnonzero((np.hypot(grel_all[..., 0], grel_all[..., 1]) <= setup.sim.gt_radius_m).any(axis=0))
    gh = np.zeros((na, gcols.size, 7))
    gh[..., :2] = grel_all[:, gcols]
    gh[..., 2] = 0.5 * traffic.ghost_size[None, gcols, 2]
    gh[..., 3:6] = traffic.ghost_size[None, gcols]
    gh[..., 6] = gyaw_all[:, gcols]
    phantoms = setup.phantoms
    pboxes, p_valid = phantoms.boxes(ia, pose)
    raw_boxes, raw_cls, raw_scores, raw_ep = detect(
        st.det_state, ia, fr.gt[:, acols], setup.cls_all[acols], fr.near[:, acols], gh,
        traffic.ghost_cls[gcols], acols, gcols, pboxes, phantoms.cls[ia], phantoms.logit[ia], p_valid)
    keep = postprocess(raw_boxes, raw_scores, raw_cls, setup.post_cfg, groups=raw_ep)
    d_boxes, d_cls, d_scores, d_ep = raw_boxes[keep], raw_cls[keep], raw_scores[keep], raw_ep[keep]
    flat, t_slot = st.tracker.update_batch_flat(d_boxes, d_cls, ia[d_ep], ia, np.stack(pose, axis=1))
    conf = flat.confirmed
    s_slot = t_slot[conf]
    return _Perception(d_boxes=d_boxes, d_cls=d_cls, d_scores=d_scores, d_vel=st.tracker.last_detection_velocity_mps,
                       bounds=np.searchsorted(d_ep, np.arange(na + 1)), shown=flat.select(conf), s_slot=s_slot,
                       t_bounds=np.searchsorted(s_slot, np.arange(na + 1)))


def _stand_distance(setup: _Setup, st: _State, fr: _Frame) -> np.ndarray:
    """``(na,)`` how far ahead of its front each ego must stand (red light, stop sign; inf: nowhere): the
    privileged map state, handed to the planner as PlanT's light hazard."""
    ia, speed, lights = fr.ia, fr.speed, fr.lights
    front = fr.s + EGO_CENTRE_X_M + 0.5 * EGO_LENGTH_M
    to_line = setup.line[None, :] - front[:, None]
    ahead = to_line > LINE_PASSED_M
    is_done = st.stop_done[ia]
    is_done |= setup.is_stop[None, :] & (speed[:, None] < STOP_SPEED_MPS) & (to_line < STOP_DONE_M) & ahead
    st.stop_done[ia] = is_done
    # A yellow light is stopped for if that is possible at the comfortable deceleration when it is first
    # seen; the decision then holds until the light is green again (else braking itself would flip it).
    can_stop = speed[:, None] ** 2 <= 2.0 * LIGHT_STOP_DECEL_MPS2 * np.maximum(to_line, 0.0)
    latch = st.light_stop[ia]
    fresh = (lights[None, :] == YELLOW) & ~st.light_seen[ia]
    latch = np.where(lights[None, :] == GREEN, False, latch | (fresh & can_stop))
    st.light_stop[ia] = latch
    st.light_seen[ia] = np.where(lights[None, :] == GREEN, False, st.light_seen[ia] | (lights[None, :] == YELLOW)
                                 & ahead & (to_line < float(ROUTE_POINTS)))
    hazard = ahead & (
        (setup.is_light[None, :] & ((lights[None, :] == RED) | latch))
        | (setup.is_stop[None, :] & ~is_done & setup.agent.obey_stop_signs))
    return np.where(hazard, to_line - STOP_BEFORE_LINE_M, np.inf).min(axis=1, initial=np.inf)


def _plan(setup: _Setup, st: _State, fr: _Frame, perc: _Perception, stand: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints ``(na, K, 2)`` from perception (they drive) and from ground truth (logged only), in one call."""
    ia, na, visible = fr.ia, fr.na, setup.visible
    ahead_np = setup.projector.ahead(fr.s, fr.pose)
    ahead_np[..., 2] = np.where(np.arange(ROUTE_POINTS)[None, :] * ROUTE_SPACING_M >= stand[:, None], 0.0,
                                ahead_np[..., 2])
    route_ahead = torch.from_numpy(ahead_np.astype(np.float32))
    shown = perc.shown
    vis = visible[shown.classes]
    rows, slot = st.delay.step(_planner_rows(shown.boxes[vis], shown.velocities[vis], shown.classes[vis]),
                               perc.s_slot[vis], ia, np.stack(fr.pose, axis=1))
    objs_np, mask_np = _pack_planner_inputs(
        rows, slot,
        fr.gt, fr.rvel, setup.cls_all, fr.near & visible[setup.cls_all][None, :])
    objs, mask = torch.from_numpy(objs_np), torch.from_numpy(mask_np)
    with torch.no_grad():
        wps_t = setup.planner(torch.cat([route_ahead, route_ahead]), objs, mask,
                              torch.from_numpy(np.concatenate([fr.speed, fr.speed]).astype(np.float32)))
    wps = wps_t.double().numpy()
    wp_perc, wp_gt = wps[:na], wps[na:]
    oracle = setup.oracle[ia]
    if oracle.any():
        # Ground truth as perception: the plan that drives is the ground-truth plan itself.
        wp_perc = np.where(oracle[:, None, None], wp_gt, wp_perc)
    return wp_perc, wp_gt


def _log(setup: _Setup, st: _State, fr: _Frame, perc: _Perception, wp_perc: np.ndarray, wp_gt: np.ndarray,
         controls: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """Write the frame of every running episode."""
    k, pose, speed, cls_all = fr.k, fr.pose, fr.speed, setup.cls_all
    steer, throttle, brake = controls
    for j in range(fr.na):
        e = fr.ia[j]
        w = st.writers[e]
        w.write_ego(k, x_m=pose[0][j], y_m=pose[1][j], yaw_rad=pose[2][j], speed_mps=speed[j],
                    steer=steer[j], throttle=throttle[j], brake=brake[j])
        sel = fr.near[j]
        w.write_ground_truth(k, ids=np.flatnonzero(sel), classes=cls_all[sel], boxes=fr.gt[j, sel],
                             velocities=fr.rvel[j, sel])
        lo, hi = perc.bounds[j], perc.bounds[j + 1]
        w.write_detections(k, classes=perc.d_cls[lo:hi], boxes=perc.d_boxes[lo:hi], scores=perc.d_scores[lo:hi],
                           velocities=perc.d_vel[lo:hi])
        tr = perc.shown.select(slice(perc.t_bounds[j], perc.t_bounds[j + 1]))
        w.write_tracks(k, track_ids=tr.track_ids, classes=tr.classes, boxes=tr.boxes,
                       velocities=tr.velocities, ages=tr.ages, hits=tr.hits)
        w.write_waypoints(k, wp_perc[j], dt_s=WAYPOINT_DT_S, given="perception")
        w.write_waypoints(k, wp_gt[j], dt_s=WAYPOINT_DT_S, given="ground_truth")
        if setup.lidar:
            w.write_lidar(k, synth_cloud(fr.gt[j, sel], st.lidar_rngs[e]))
        if setup.foxglove:
            w.write_foxglove(k, fox.scene_update(w.timestamp_ns(k), fr.gt[j, sel], perc.d_boxes[lo:hi],
                                                 EGO_CENTRE_X_M, EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M))
        for ev in fr.new_events[j]:
            w.write_event(k, ev.type, x_m=ev.x_m, y_m=ev.y_m, actor_id=ev.actor_id, penalty=ev.penalty,
                          description=ev.description)


def _terminate(setup: _Setup, st: _State, fr: _Frame, on_episode_done: Callable[[EpisodeOutcome], None] | None
               ) -> None:
    """``RouteCompletionTest``, ``InRouteTest``, ``ActorSpeedAboveThresholdTest`` and the route timeout: end
    and score the episodes they stop."""
    route, ia, pose, k, t, dt = setup.route, fr.ia, fr.pose, fr.k, fr.t, setup.dt
    st.still_s[ia] = np.where(fr.speed < BLOCKED_SPEED_MPS, st.still_s[ia] + dt, 0.0)
    to_end = np.hypot(pose[0] + EGO_CENTRE_X_M * np.cos(pose[2]) - route.xy[-1, 0],
                      pose[1] + EGO_CENTRE_X_M * np.sin(pose[2]) - route.xy[-1, 1])
    completed = (st.best_s[ia] > COMPLETION_SHARE * route.length_m) & (to_end < COMPLETION_DISTANCE_M)
    ends = (completed | fr.deviated | (st.still_s[ia] > setup.blocked_s) | (t + dt > setup.timeout_s)
            | (k == setup.max_frames - 1))
    for j in np.flatnonzero(ends).tolist():
        e = ia[j]
        if completed[j]:
            status, kind, desc = "Completed", "route_completed", "Destination was successfully reached"
        elif fr.deviated[j]:
            status, kind = "Failed - Agent deviated from the route", "route_deviation"
            desc = f"Agent deviated from the route at (x={pose[0][j]:.3f}, y={pose[1][j]:.3f}, z=0.0)"
        elif st.still_s[e] > setup.blocked_s:
            status, kind = "Failed - Agent got blocked", "blocked"
            desc = f"Agent got blocked at (x={pose[0][j]:.3f}, y={pose[1][j]:.3f}, z=0.0)"
        else:
            status, kind, desc = "Failed - Agent timed out", "timeout", "Agent timed out"
        x0, y0 = float(pose[0][j]), float(pose[1][j])
        score, writer = st.scores[e], st.writers[e]
        lane_ev = score.outside_lanes(k, float(st.out_test.wrong_m[e]), float(st.out_test.total_m[e]), x0, y0)
        if lane_ev is not None:
            writer.write_event(k, lane_ev.type, x_m=x0, y_m=y0, penalty=lane_ev.penalty,
                               description=lane_ev.description)
        ev = score.termination(k, kind, x0, y0, desc)
        outcome = _finish(writer, setup.specs[e], route, score, ev, status, st.best_s[e], k, t)
        st.outcomes[e] = outcome
        st.running[e] = False
        st.tracker.drop(e)
        if on_episode_done is not None:
            on_episode_done(outcome)


def _move(setup: _Setup, st: _State, fr: _Frame, controls: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """Apply the controls of the episodes still running; a car in front holds a pinned ego in place."""
    b, ia, ego, running = setup.b, fr.ia, st.ego, st.running
    steer_all, thr_all, brk_all = np.zeros(b), np.zeros(b), np.zeros(b)
    steer_all[ia], thr_all[ia], brk_all[ia] = controls
    pin_all = np.zeros(b, dtype=bool)
    pin_all[ia] = fr.pinned
    # A car in front stops the ego where it is (it cannot push through); it may still steer away.
    active = running & ~(pin_all & (thr_all > 0) & (np.abs(steer_all) < PINNED_STEER))
    ego.step(steer_all, thr_all, brk_all, setup.dt, active=active)
    ego.speed = np.where(pin_all & running, 0.0, ego.speed)
    st.followers.step(setup.route, ia[running[ia]], fr.k, st.s_ego, ego.speed, _EGO_REAR_BACK_M)


class _PhantomTable:
    """Every episode's persistent false positives in the world frame, padded to the batch's largest count
    (padding slots have an empty range window, so they are never visible).

    Attributes:
        counts: ``B`` each episode's own number of phantoms.
        xy, yaw, size, cls, r_near, r_far, logit: ``(B, P, ...)`` padded arrays.
    """

    def __init__(self, counts: list[int], xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, cls: np.ndarray,
                 r_near: np.ndarray, r_far: np.ndarray, logit: np.ndarray) -> None:
        self.counts, self.xy, self.yaw, self.size, self.cls = counts, xy, yaw, size, cls
        self.r_near, self.r_far, self.logit = r_near, r_far, logit

    @classmethod
    def build(cls, route: Route, phantoms: Sequence[Phantoms]) -> _PhantomTable:
        """Place each episode's phantoms (route frame: arc length, lateral offset, relative yaw) on ``route``."""
        b = len(phantoms)
        counts = [len(ph) for ph in phantoms]
        n = max(counts, default=0)
        t = cls(counts, np.zeros((b, n, 2)), np.zeros((b, n)), np.ones((b, n, 3)), np.zeros((b, n), np.int64),
                np.zeros((b, n)), np.full((b, n), -1.0), np.zeros((b, n)))
        for e, ph in enumerate(phantoms):
            q = counts[e]
            if q:
                x, y, h = route.at(ph.s_m, ph.offset_m)
                t.xy[e, :q, 0], t.xy[e, :q, 1] = x, y
                t.yaw[e, :q] = h + ph.yaw_rel
                t.size[e, :q] = ph.size
                t.cls[e, :q] = ph.cls
                t.r_near[e, :q], t.r_far[e, :q] = ph.r_near, ph.r_far
                t.logit[e, :q] = ph.score_logit
        return t

    def in_window(self, idx: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """``(len(idx), P)`` whether each phantom of the episodes ``idx`` is visible at sensor range ``range_m``."""
        return (range_m >= self.r_near[idx]) & (range_m <= self.r_far[idx])

    def boxes(self, idx: np.ndarray, pose: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray,
                                                                                              np.ndarray]:
        """Boxes ``(len(idx), P, 7)`` of the episodes ``idx`` in their ego frames, and which are visible."""
        ego_pose = _ego_poses(pose)
        rel, yaw = world_to_ego_points(self.xy[idx], ego_pose), world_to_ego_yaws(self.yaw[idx], ego_pose)
        out = np.zeros((*rel.shape[:2], 7))
        out[..., :2] = rel
        out[..., 2] = 0.5 * self.size[idx][..., 2]
        out[..., 3:6] = self.size[idx]
        out[..., 6] = yaw
        return out, self.in_window(idx, np.hypot(rel[..., 0], rel[..., 1]))


class _FollowerState:
    """The followers of ``B`` episodes, one at a time per episode, on the route behind the ego (parameters from
    the route's :class:`~loopgap.sim.traffic.Followers` schedule; motion integrated here, as it depends on the ego).

    Args:
        fol: The route's schedule.
        batch: Number of episodes.
        dt: Frame period.
    """

    def __init__(self, fol: Followers, batch: int, dt: float) -> None:
        self.fol, self.dt = fol, dt
        self.on = np.zeros(batch, dtype=bool)
        self.k = np.zeros(batch, dtype=np.int64)  # which follower of the schedule is (or comes) next
        self.timer = np.full(batch, fol.delay_s[0] if fol.count else np.inf)
        self.s = np.zeros(batch)
        self.v = np.zeros(batch)
        self.hit = np.zeros(batch, dtype=bool)  # touched the ego this frame
        hist = int(np.ceil(float(fol.reaction_s.max(initial=0.0)) / dt)) + 2
        self.hist_s = np.zeros((batch, hist))
        self.hist_v = np.zeros((batch, hist))
        self.delay = np.round(fol.reaction_s / dt).astype(np.int64)

    def record(self, idx: np.ndarray, frame: int, s_ego: np.ndarray, speed: np.ndarray) -> None:
        """Remember where the egos ``idx`` were at ``frame`` (followers react to it one reaction time later)."""
        self.hist_s[idx, frame % self.hist_s.shape[1]] = s_ego
        self.hist_v[idx, frame % self.hist_v.shape[1]] = speed

    def world(self, route: Route, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World positions ``(len(idx), K, 2)``, yaws, velocities and presence of every follower slot."""
        na, n = idx.size, self.fol.count
        xy, yaw, vel = np.zeros((na, n, 2)), np.zeros((na, n)), np.zeros((na, n, 2))
        present = np.zeros((na, n), dtype=bool)
        on = np.flatnonzero(self.on[idx])
        if on.size:
            x, y, h = route.at(self.s[idx[on]])
            col = self.k[idx[on]]
            xy[on, col, 0], xy[on, col, 1], yaw[on, col] = x, y, h
            vel[on, col, 0] = self.v[idx[on]] * np.cos(h)
            vel[on, col, 1] = self.v[idx[on]] * np.sin(h)
            present[on, col] = True
        return xy, yaw, vel, present

    def step(self, route: Route, idx: np.ndarray, frame: int, s_ego: np.ndarray, ego_speed: np.ndarray,
             ego_rear_back: float) -> None:
        """Advance the followers of the episodes ``idx`` one frame: spawn, IDM on the ego as it was one reaction
        time ago, contact, turning off."""
        fol, dt = self.fol, self.dt
        n_fol = fol.count
        if n_fol == 0:
            return
        # Spawn the next follower once its delay has passed and there is room behind the ego.
        off = idx[~self.on[idx] & (self.k[idx] < n_fol)]
        if off.size:
            self.timer[off] -= dt
            kk = np.minimum(self.k[off], n_fol - 1)
            at = s_ego[off] - ego_rear_back - fol.spawn_gap_m[kk] - 0.5 * fol.size[kk, 0]
            go = (self.timer[off] <= 0.0) & (at > 0.0)
            sp = off[go]
            self.on[sp] = True
            self.s[sp] = at[go]
            self.v[sp] = ego_speed[sp]
        on = idx[self.on[idx]]
        if on.size == 0:
            return
        kk = self.k[on]
        half = 0.5 * fol.size[kk, 0]
        lag = (frame - self.delay[kk]) % self.hist_s.shape[1]
        seen_s = np.where(frame >= self.delay[kk], self.hist_s[on, lag], 0.0)
        seen_v = np.where(frame >= self.delay[kk], self.hist_v[on, lag], 0.0)
        gap = np.maximum(seen_s - ego_rear_back - (self.s[on] + half), 0.1)
        limit = np.interp(np.clip(self.s[on], 0.0, route.length_m), route.s, route.target_speed)
        a_max, b_comf = 1.5, 3.0
        v = self.v[on]
        s_star = 2.0 + v * fol.headway_s[kk] + v * (v - seen_v) / (2.0 * np.sqrt(a_max * b_comf))
        acc = a_max * (1.0 - (v / np.maximum(limit, 0.1)) ** 4 - (np.maximum(s_star, 0.0) / gap) ** 2)
        acc = np.clip(acc, -fol.max_decel_mps2[kk], a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s_new = self.s[on] + 0.5 * (v + v_new) * dt
        # After a contact the follower is held behind the ego (it cannot drive through it); a slight overlap
        # stays, so that a follower pushing against a standing ego is one continuous contact.
        limit_s = s_ego[on] - ego_rear_back - half + 0.3
        hit = self.hit[on] | (s_new > limit_s)
        v_new = np.where(hit, np.minimum(v_new, ego_speed[on]), v_new)
        s_new = np.where(hit, np.minimum(s_new, limit_s), s_new)
        self.hit[on] = False
        # Turn off at a junction it passes (where its driver wants to), or when left far behind.
        js = route.junction_s
        passed = (self.s[on][:, None] < js[None, :] + 5.0) & (s_new[:, None] >= js[None, :] + 5.0)
        behind = s_ego[on] - ego_rear_back - (s_new + half)
        leaves = (passed & fol.leaves[kk]).any(axis=1) | (behind > FOLLOWER_GIVE_UP_M)
        self.s[on], self.v[on] = s_new, v_new
        gone = on[leaves]
        self.on[gone] = False
        self.k[gone] += 1
        self.timer[gone] = fol.delay_s[np.minimum(self.k[gone], n_fol - 1)]


def _finish(writer: EpisodeWriter, spec: EpisodeSpec, route: Route, score: EpisodeScore, ev: Event, status: str,
            best_s: float, frame: int, t: float) -> EpisodeOutcome:
    writer.write_event(frame, ev.type, x_m=ev.x_m, y_m=ev.y_m, description=ev.description)
    rc = 100.0 if status == "Completed" else float(np.clip(100.0 * best_s / route.length_m, 0.0, 100.0))
    ds = score.driving_score(rc)
    c = score.counts
    writer.write_outcome(frame, status=status, driving_score=ds, route_completion=rc,
                         infraction_penalty=score.penalty, route_length_m=route.length_m, duration_s=t,
                         **{key: int(v) for key, v in c.items()})
    writer.close()
    return EpisodeOutcome(spec.model, route.route_id, route.town.name, spec.repetition, str(spec.path), status, ds, rc,
                          score.penalty, c["collisions_vehicle"], c["collisions_pedestrian"], c["collisions_static"],
                          frame + 1, t)

