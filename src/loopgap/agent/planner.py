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

The built-in :class:`RulePlanner` follows the route at its target speed (slowing ahead of lower limits),
keeps an IDM gap (Treiber et al. 2000) to the nearest object in the ego corridor, and yields to objects
whose constant-velocity prediction enters the corridor within ``yield_horizon_s``: they count as a stopped
obstacle where they would enter. The speed profile is rolled out with the IDM in fixed sub-steps and the
waypoints are the route points at the rolled-out distances. Every scene is computed independently (only
element-wise operations and reductions over a scene's own rows), so a batch gives exactly the per-scene
results.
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
        self.num_waypoints = NUM_WAYPOINTS
        self.waypoint_dt = WAYPOINT_DT_S
        self.no_gap_m = NO_GAP_M

    def forward(self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor) -> Tensor:
        """Plan waypoints; see the module docstring for the tensor interface."""
        s, tan, pts = self.route_frame(route)
        gap, lead_v = self.leader(route, objects, object_mask, ego_speed, s, tan, pts)
        v0 = self.desired_speed(route, s)
        dist = self.rollout(ego_speed, v0, gap, lead_v)
        return self.along_route(dist, s, tan, pts)

    def route_frame(self, route: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Arc length ``(B, R)``, unit tangents ``(B, R, 2)`` and the points ``(B, R, 2)`` of the route."""
        pts = route[:, :, 0:2]
        seg = pts[:, 1:] - pts[:, :-1]
        seg_len = torch.linalg.vector_norm(seg, dim=-1)
        s = torch.cat([torch.zeros_like(seg_len[:, :1]), torch.cumsum(seg_len, dim=1)], dim=1)
        tan = seg / seg_len.clamp_min(1e-6).unsqueeze(-1)
        tan = torch.cat([tan, tan[:, -1:]], dim=1)
        return s, tan, pts

    def leader(
        self, route: Tensor, objects: Tensor, object_mask: Tensor, ego_speed: Tensor, s: Tensor, tan: Tensor,
        pts: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Gap ``(B,)`` (bumper to obstacle, m; ``NO_GAP_M`` if none) and speed ``(B,)`` of the governing
        obstacle; ``s, tan, pts`` come from :meth:`route_frame`."""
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

    def along_route(self, dist: Tensor, s: Tensor, tan: Tensor, pts: Tensor) -> Tensor:
        """Points ``(B, K, 2)`` at arc lengths ``dist`` ``(B, K)`` along the route (from :meth:`route_frame`)."""
        r = s.shape[1]
        idx = torch.searchsorted(s.contiguous(), dist.contiguous(), right=True) - 1
        idx = idx.clamp(0, r - 1)
        s_at = torch.gather(s, 1, idx)
        base = torch.gather(pts, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        t = torch.gather(tan, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        return base + t * (dist - s_at).unsqueeze(-1)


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
