"""The planner: a rule-based, PlanT-compatible planner in torch, batched over scenes, and the planner interface.

Tensor interface (every planner, built-in or a user's TorchScript module, implements it)::

    forward(route, objects, object_mask, ego_speed) -> waypoints

    route        (B, R, 3) float32  the route ahead in the ego frame: x_m, y_m, target_speed_mps; point 0 is
                                    the ego's projection on the route, points ROUTE_SPACING_M apart
    objects      (B, N, 8) float32  x_m, y_m, yaw_rad, length_m, width_m, vx_mps, vy_mps, class code
                                    (0 car, 1 pedestrian), ego frame (x forward, y left), velocity over ground
    object_mask  (B, N)    bool     which object rows are real (the rest is padding)
    ego_speed    (B,)      float32  m/s
    waypoints    (B, K, 2) float32  K = 4 waypoints, 0.5 s apart (PlanT: the first at +0.5 s), ego frame

The ego frame's origin is the rear-axle centre (the logged ego position); ``ego_front_m`` says where the
front bumper is.

The route's target speeds also carry the privileged map state that PlanT receives as its ``light_hazard``
flag: the simulator sets them to 0 from the point where the ego must stand for a red light or a stop sign,
so every planner sees lights and stop signs the same way, never through the detector.

The built-in :class:`RulePlanner` follows the route at its target speed (slowing ahead of lower limits),
keeps an IDM gap (Treiber et al. 2000) to the nearest object in its corridor, and yields to objects
whose constant-velocity prediction enters the corridor within ``yield_horizon_s``: they count as a stopped
obstacle where they would enter. It also moves laterally: when the nearest object in its lane is a stopped
vehicle within ``nudge_lookahead_m``, and the band beside it on the left (the oncoming lane) is free of every
other object over the time the pass takes, it plans a path offset just far enough to clear it (ramping in over
``nudge_ramp_m``), passes at ``nudge_speed_mps`` and returns to its lane; once alongside, it completes the
pass. Its path always blends from the ego's current lateral offset back to the planned one over
``return_m``. The corridor follows the planned path. The speed profile is rolled out with the IDM in fixed
sub-steps and the waypoints are the path points at the rolled-out distances. Every scene is computed
independently (only element-wise operations and reductions over a scene's own rows), so a batch gives
exactly the per-scene results.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

__all__ = [
    "NUM_WAYPOINTS",
    "OBJECT_FIELDS",
    "ROUTE_SPACING_M",
    "WAYPOINT_DT_S",
    "Planner",
    "PlannerConfig",
    "RulePlanner",
    "TorchScriptPlanner",
    "load_torchscript_planner",
]

#: Waypoints per plan and their spacing in time (PlanT).
NUM_WAYPOINTS = 4
WAYPOINT_DT_S = 0.5
#: Spacing of the route points handed to a planner, and how many (64 m ahead).
ROUTE_SPACING_M = 1.0
ROUTE_POINTS = 65
#: Gap reported when nothing governs the ego (IDM's interaction term is then negligible).
NO_GAP_M = 1.0e4
#: Column order of the ``objects`` tensor.
OBJECT_FIELDS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "vx_mps", "vy_mps", "class")


@runtime_checkable
class Planner(Protocol):
    """Anything that maps the tensor interface (module docstring) to waypoints."""

    def __call__(self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor) -> Tensor:
        """Plan ``(B, 4, 2)`` waypoints for ``B`` scenes."""
        ...


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of :class:`RulePlanner`.

    Attributes:
        ego_front_m: Rear axle to front bumper.
        ego_half_width_m: Half the ego's width.
        corridor_margin_m: Lateral clearance added to both half widths to define the corridor.
        idm_accel_mps2: IDM maximum acceleration.
        idm_decel_mps2: IDM comfortable deceleration (also used to slow ahead of lower target speeds).
        idm_min_gap_m: IDM jam distance s0 (bumper to bumper).
        idm_headway_s: IDM time headway T.
        max_decel_mps2: Hard limit of the rolled-out deceleration.
        yield_horizon_s: Objects predicted to enter the corridor within this time are yielded to.
        yield_min_speed_mps: Objects slower than this are not extrapolated (noise on parked cars).
        rollout_substeps: IDM integration steps per waypoint interval.
        nudge_lookahead_m: Stopped objects in the lane closer than this (bumper to bumper) may be passed.
        nudge_margin_m: Lateral clearance kept from a passed object.
        nudge_max_offset_m: Largest lateral offset of a pass (about one lane).
        nudge_ramp_m: Distance over which the path moves out before the object.
        nudge_back_m: Distance over which it moves back after the object.
        nudge_speed_mps: Speed cap while passing.
        nudge_clear_s: Objects whose prediction over this time (at least the pass itself) enters the pass band
            forbid the pass.
        stopped_mps: Objects slower than this count as stopped.
        return_m: The path blends from the ego's current lateral offset to the planned one over this distance.
    """

    ego_front_m: float = 3.85
    ego_half_width_m: float = 1.05
    corridor_margin_m: float = 0.4
    idm_accel_mps2: float = 2.0
    idm_decel_mps2: float = 3.0
    idm_min_gap_m: float = 2.5
    idm_headway_s: float = 1.2
    max_decel_mps2: float = 8.0
    yield_horizon_s: float = 3.0
    yield_min_speed_mps: float = 1.0
    rollout_substeps: int = 2
    nudge_lookahead_m: float = 25.0
    nudge_margin_m: float = 0.6
    nudge_max_offset_m: float = 3.8
    nudge_ramp_m: float = 12.0
    nudge_back_m: float = 10.0
    nudge_speed_mps: float = 5.0
    nudge_clear_s: float = 4.0
    stopped_mps: float = 1.5
    return_m: float = 5.0


class RulePlanner(torch.nn.Module):
    """Route following + IDM + yielding, batched over scenes; scriptable with ``torch.jit.script``.

    Args:
        cfg: Settings.
    """

    def __init__(self, cfg: PlannerConfig = PlannerConfig()) -> None:  # noqa: B008 - frozen default
        super().__init__()
        self.ego_front_m = float(cfg.ego_front_m)
        self.ego_half_width_m = float(cfg.ego_half_width_m)
        self.corridor_margin_m = float(cfg.corridor_margin_m)
        self.a_max = float(cfg.idm_accel_mps2)
        self.b_comf = float(cfg.idm_decel_mps2)
        self.s0 = float(cfg.idm_min_gap_m)
        self.headway = float(cfg.idm_headway_s)
        self.b_max = float(cfg.max_decel_mps2)
        self.yield_horizon_s = float(cfg.yield_horizon_s)
        self.yield_min_speed = float(cfg.yield_min_speed_mps)
        self.substeps = int(cfg.rollout_substeps)
        self.nudge_lookahead = float(cfg.nudge_lookahead_m)
        self.nudge_margin = float(cfg.nudge_margin_m)
        self.nudge_max = float(cfg.nudge_max_offset_m)
        self.nudge_ramp = float(cfg.nudge_ramp_m)
        self.nudge_back = float(cfg.nudge_back_m)
        self.nudge_speed = float(cfg.nudge_speed_mps)
        self.nudge_clear_s = float(cfg.nudge_clear_s)
        self.stopped = float(cfg.stopped_mps)
        self.return_m = float(cfg.return_m)
        self.num_waypoints = NUM_WAYPOINTS
        self.waypoint_dt = WAYPOINT_DT_S
        self.no_gap_m = NO_GAP_M

    def forward(self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor) -> Tensor:
        """Plan waypoints; see the module docstring for the tensor interface."""
        s, tan, pts = self.route_frame(route)
        geo = self.object_frame(objects, s, tan, pts)
        e0 = self.ego_offset(tan, pts)
        start, hold, end, off, passed = self.nudge(route, objects, object_mask, ego_speed, s, tan, geo, e0)
        ids = torch.arange(objects.shape[1], device=objects.device).unsqueeze(0)
        gap, lead_v = self.leader(objects, object_mask & (ids != passed.unsqueeze(1)), ego_speed, s, geo, start,
                                  hold, end, off, e0)
        v0 = self.desired_speed(route, s)
        v0 = torch.where(passed >= 0, v0.clamp_max(self.nudge_speed), v0)
        dist = self.rollout(ego_speed, v0, gap, lead_v)
        return self.along_route(dist, s, tan, pts, start, hold, end, off, e0)

    def route_frame(self, route: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Arc length ``(B, R)``, unit tangents ``(B, R, 2)`` and the points ``(B, R, 2)`` of the route."""
        pts = route[:, :, 0:2]
        seg = pts[:, 1:] - pts[:, :-1]
        seg_len = torch.linalg.vector_norm(seg, dim=-1)
        s = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(seg_len, dim=1)], dim=1)
        tan = seg / seg_len.clamp_min(1e-6).unsqueeze(-1)
        tan = torch.cat([tan, tan[:, -1:]], dim=1)
        return s, tan, pts

    def ego_offset(self, tan: Tensor, pts: Tensor) -> Tensor:
        """``(B,)`` the ego's lateral offset from the route (left positive): the ego frame's origin relative to
        route point 0."""
        return tan[:, 0, 1] * pts[:, 0, 0] - tan[:, 0, 0] * pts[:, 0, 1]

    def object_frame(self, objects: Tensor, s: Tensor, tan: Tensor, pts: Tensor) -> list[Tensor]:
        """Each object in the route frame: ``[along, lat, half_along, half_across, v_along, v_lat]``, each
        ``(B, N)``."""
        xy = objects[:, :, 0:2]
        d2 = ((xy.unsqueeze(2) - pts.unsqueeze(1)) ** 2).sum(-1)  # (B, N, R)
        idx = torch.argmin(d2, dim=2)  # (B, N)
        base = torch.gather(pts, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        t = torch.gather(tan, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        rel = xy - base
        along = torch.gather(s, 1, idx) + (rel * t).sum(-1)
        lat = t[:, :, 0] * rel[:, :, 1] - t[:, :, 1] * rel[:, :, 0]
        heading = torch.atan2(t[:, :, 1], t[:, :, 0])
        rel_yaw = objects[:, :, 2] - heading
        c = torch.abs(torch.cos(rel_yaw))
        sn = torch.abs(torch.sin(rel_yaw))
        half_along = 0.5 * (objects[:, :, 3] * c + objects[:, :, 4] * sn)
        half_across = 0.5 * (objects[:, :, 3] * sn + objects[:, :, 4] * c)
        vel = objects[:, :, 5:7]
        v_along = (vel * t).sum(-1)
        v_lat = t[:, :, 0] * vel[:, :, 1] - t[:, :, 1] * vel[:, :, 0]
        return [along, lat, half_along, half_across, v_along, v_lat]

    def offset_at(self, along: Tensor, start: Tensor, hold: Tensor, end: Tensor, off: Tensor, e0: Tensor) -> Tensor:
        """Lateral offset of the planned path at arc lengths ``along`` (``(B, M)``): a trapezoid of height
        ``off`` (ramping up from ``start`` to ``hold``, down from ``end`` over ``nudge_back``), blended from the
        ego's current offset ``e0`` over ``return_m``. The pass parameters are ``(B,)``."""
        a = along
        up = ((a - start.unsqueeze(1)) / (hold - start).clamp_min(1e-3).unsqueeze(1)).clamp(0.0, 1.0)
        down = (1.0 - (a - end.unsqueeze(1)) / self.nudge_back).clamp(0.0, 1.0)
        target = off.unsqueeze(1) * torch.minimum(up, down)
        t0 = off * torch.minimum(((0.0 - start) / (hold - start).clamp_min(1e-3)).clamp(0.0, 1.0),
                                 (1.0 - (0.0 - end) / self.nudge_back).clamp(0.0, 1.0))
        blend = (1.0 - a.clamp_min(0.0) / self.return_m).clamp(0.0, 1.0)
        return target + (e0 - t0).unsqueeze(1) * blend

    def nudge(
        self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor, s: Tensor, tan: Tensor,
        geo: list[Tensor], e0: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The pass around a stopped object in the lane: ``start, hold, end, offset`` ``(B,)`` of the path's
        trapezoid (offset 0: no pass) and ``(B,)`` the index of the object passed (-1: none)."""
        along, lat, half_along, half_across, v_along, v_lat = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
        inf = torch.full_like(along, float("inf"))
        half_corr = self.ego_half_width_m + self.corridor_margin_m + half_across
        speed = torch.sqrt(v_along * v_along + v_lat * v_lat)
        # The nearest object in the lane that is not yet behind the ego's rear axle.
        in_lane = object_mask & (torch.abs(lat) < half_corr) & (along + half_along > -1.0) & (along <= s[:, -1:])
        gap = torch.where(in_lane, along - half_along - self.ego_front_m, inf)
        best = torch.argmin(gap, dim=1, keepdim=True)
        b_gap = torch.gather(gap, 1, best).squeeze(1)
        b_along = torch.gather(along, 1, best).squeeze(1)
        b_lat = torch.gather(lat, 1, best).squeeze(1)
        b_half_along = torch.gather(half_along, 1, best).squeeze(1)
        b_half_across = torch.gather(half_across, 1, best).squeeze(1)
        b_speed = torch.gather(speed, 1, best).squeeze(1)
        b_car = torch.gather(objects[:, :, 7], 1, best).squeeze(1) == 0.0
        off = b_lat + b_half_across + self.ego_half_width_m + self.nudge_margin
        rear = b_along - b_half_along
        front = b_along + b_half_along
        start = rear - self.nudge_ramp
        hold = rear - 1.0
        end = front + 2.0
        # Only vehicles are passed: a person in the lane is waited for.
        cand = torch.isfinite(b_gap) & b_car & (b_gap < self.nudge_lookahead) & (b_speed < self.stopped) \
            & (off > 0.0) & (off <= self.nudge_max)
        # No pass across a stop (a zero target speed) or through a turn.
        reach = end + self.nudge_back + 5.0
        window = s <= reach.unsqueeze(1)
        stop_ahead = ((route[:, :, 2] < 0.5) & window).any(dim=1)
        heading = torch.atan2(tan[:, :, 1], tan[:, :, 0])
        turn = (torch.abs(torch.remainder(heading - heading[:, :1] + torch.pi, 2 * torch.pi) - torch.pi)
                > 0.2) & window
        cand = cand & ~stop_ahead & ~turn.any(dim=1)
        # The pass band must be free of every other object over the time the pass takes.
        t_pass = (reach / ego_speed.clamp_min(2.0)).clamp_min(self.nudge_clear_s).unsqueeze(1)
        a0 = along - half_along
        a1 = along + half_along
        lo = torch.minimum(a0, a0 + v_along * t_pass)
        hi = torch.maximum(a1, a1 + v_along * t_pass)
        lat_lo = torch.minimum(lat, lat + v_lat * t_pass) - half_across
        lat_hi = torch.maximum(lat, lat + v_lat * t_pass) + half_across
        band_lo = (off - self.ego_half_width_m - self.corridor_margin_m).unsqueeze(1)
        band_hi = (off + self.ego_half_width_m + self.corridor_margin_m).unsqueeze(1)
        others = object_mask & (torch.arange(along.shape[1], device=along.device).unsqueeze(0) != best)
        conflict = others & (hi > 0.0) & (lo < reach.unsqueeze(1)) & (lat_hi > band_lo) & (lat_lo < band_hi)
        clear = ~conflict.any(dim=1)
        # Once out beside the object, the pass is completed whatever comes.
        committed = (e0 > 0.5 * off) & (rear < self.ego_front_m + 2.0)
        nudging = cand & (clear | committed)
        zero = torch.zeros_like(off)
        # The passed object (index ``best``) is left to the path; -1 when there is no pass.
        passed = torch.where(nudging, best.squeeze(1), torch.full_like(best.squeeze(1), -1))
        return (torch.where(nudging, start, zero), torch.where(nudging, hold, zero + 1.0),
                torch.where(nudging, end, zero), torch.where(nudging, off, zero), passed)

    def leader(
        self, objects: Tensor, object_mask: Tensor, ego_speed: Tensor, s: Tensor, geo: list[Tensor], start: Tensor,
        hold: Tensor, end: Tensor, off: Tensor, e0: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Gap ``(B,)`` (bumper to obstacle, m; ``NO_GAP_M`` if none) and speed ``(B,)`` of the governing
        obstacle in the corridor around the planned path."""
        along, lat, half_along, half_across, v_along, v_lat = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
        vel = objects[:, :, 5:7]
        lat = lat - self.offset_at(along, start, hold, end, off, e0)
        half_corr = self.ego_half_width_m + self.corridor_margin_m + half_across
        gap_now = along - half_along - self.ego_front_m
        # Beyond the last route point the projection is meaningless; behind the front bumper is not ahead.
        ahead = object_mask & (along + half_along > self.ego_front_m) & (along <= s[:, -1:])
        inf = torch.full_like(gap_now, float("inf"))
        in_corr = ahead & (torch.abs(lat) < half_corr)
        lead_gap = torch.where(in_corr, gap_now, inf)
        # Yield: constant-velocity entry into the corridor within the horizon, linearised in the route frame.
        moving = torch.linalg.vector_norm(vel, dim=-1) >= self.yield_min_speed
        safe_vlat = torch.where(torch.abs(v_lat) > 1e-6, v_lat, torch.full_like(v_lat, 1e-6))
        t1 = (-half_corr - lat) / safe_vlat
        t2 = (half_corr - lat) / safe_vlat
        t_in = torch.minimum(t1, t2).clamp_min(0.0)
        t_out = torch.maximum(t1, t2)
        along_in = along + v_along * t_in
        gap_in = (along_in - half_along - self.ego_front_m).clamp_min(0.0)
        # No need to yield to an object that will have left the corridor before the ego gets there.
        arrive_s = gap_in / ego_speed.clamp_min(1.0).unsqueeze(1)
        enters = (ahead & moving & ~in_corr & (torch.abs(v_lat) > 1e-6) & (t_out > 0)
                  & (t_in <= self.yield_horizon_s) & (along_in + half_along > self.ego_front_m)
                  & (arrive_s <= t_out + 1.0))
        yield_gap = torch.where(enters, gap_in, inf)
        # Objects in the corridor move with their along-route speed; yielded-to objects count as stopped.
        gaps = torch.cat([lead_gap, yield_gap], dim=1)
        speeds = torch.cat([v_along.clamp_min(0.0), torch.zeros_like(v_along)], dim=1)
        best = torch.argmin(gaps, dim=1, keepdim=True)
        gap = torch.gather(gaps, 1, best).squeeze(1)
        lead_v = torch.gather(speeds, 1, best).squeeze(1)
        free = torch.isinf(gap)
        lead_v = torch.where(free, torch.zeros_like(lead_v), lead_v)
        # A far virtual leader at the free speed makes the IDM interaction term vanish (< 1e-4 of a_max).
        return torch.where(free, torch.full_like(gap, self.no_gap_m), gap), lead_v

    def desired_speed(self, route: Tensor, s: Tensor) -> Tensor:
        """``(B,)`` the highest speed from which every target speed ahead is reachable at comfortable braking."""
        v = route[:, :, 2]
        return torch.sqrt(v * v + 2.0 * self.b_comf * s).amin(dim=1)

    def idm(self, v: Tensor, v0: Tensor, gap: Tensor, lead_v: Tensor) -> Tensor:
        """IDM acceleration ``(B,)``."""
        free = 1.0 - (v / v0.clamp_min(0.1)) ** 4
        s_star = self.s0 + v * self.headway + v * (v - lead_v) / (2.0 * (self.a_max * self.b_comf) ** 0.5)
        inter = (s_star.clamp_min(0.0) / gap.clamp_min(0.1)) ** 2
        return (self.a_max * (free - inter)).clamp(-self.b_max, self.a_max)

    def rollout(self, ego_speed: Tensor, v0: Tensor, gap: Tensor, lead_v: Tensor) -> Tensor:
        """Distances ``(B, K)`` travelled at each waypoint time under the IDM."""
        h = self.waypoint_dt / self.substeps
        v = ego_speed.clamp_min(0.0)
        g = gap
        d = torch.zeros_like(v)
        out: list[Tensor] = []
        for _k in range(self.num_waypoints):
            for _i in range(self.substeps):
                a = self.idm(v, v0, g, lead_v)
                v_next = (v + a * h).clamp_min(0.0)
                step = 0.5 * (v + v_next) * h
                d = d + step
                g = g - step + lead_v * h
                v = v_next
            out.append(d)
        return torch.stack(out, dim=1)

    def along_route(self, dist: Tensor, s: Tensor, tan: Tensor, pts: Tensor, start: Tensor, hold: Tensor,
                    end: Tensor, off: Tensor, e0: Tensor) -> Tensor:
        """Points ``(B, K, 2)`` of the planned path at arc lengths ``dist`` ``(B, K)`` along the route (from
        :meth:`route_frame`), offset laterally by :meth:`offset_at`."""
        r = s.shape[1]
        idx = torch.searchsorted(s.contiguous(), dist.contiguous(), right=True) - 1
        idx = idx.clamp(0, r - 1)
        s_at = torch.gather(s, 1, idx)
        base = torch.gather(pts, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        t = torch.gather(tan, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        lateral = self.offset_at(dist, start, hold, end, off, e0)
        normal = torch.stack([-t[:, :, 1], t[:, :, 0]], dim=-1)
        return base + t * (dist - s_at).unsqueeze(-1) + normal * lateral.unsqueeze(-1)


class TorchScriptPlanner:
    """A user's TorchScript planner behind the :class:`Planner` interface.

    Args:
        module: A scripted or traced module whose ``forward`` implements the tensor interface.
    """

    def __init__(self, module: torch.jit.ScriptModule) -> None:
        self.module = module
        self.module.eval()

    def __call__(self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor) -> Tensor:
        """Run the module and check the shape of what it returns."""
        with torch.no_grad():
            out = self.module(route, objects, object_mask, ego_speed)
        if not isinstance(out, Tensor) or out.dim() != 3 or out.shape[0] != route.shape[0] or out.shape[2] != 2:
            raise ValueError(f"a planner must return (B, K, 2) waypoints, got {getattr(out, 'shape', type(out))}")
        return out


def load_torchscript_planner(path: str) -> TorchScriptPlanner:
    """Load a TorchScript planner (``torch.jit.save`` output) onto the CPU.

    Args:
        path: The ``.pt`` file.

    Returns:
        The planner.
    """
    # torch 2.13 deprecates TorchScript in favour of torch.export, but TorchScript files are what PlanT-era
    # planners ship as; loading them still works, so the warning is not passed on to every simulate run.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=DeprecationWarning)
        module = torch.jit.load(path, map_location="cpu")
    return TorchScriptPlanner(module)
