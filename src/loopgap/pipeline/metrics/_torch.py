"""Torch mirror of the rotated-box IoU kernels of :mod:`loopgap.geometry`, for large batches or a GPU.

Same algorithm (Green's theorem over Cyrus–Beck-clipped edges, one collinearity decision per edge/line pair),
same signatures with tensors, float64 by default, CPU by default. A test requires ``allclose`` with NumPy.
"""

from __future__ import annotations

import math

import torch

__all__ = ["bev_iou_matrix_torch", "bev_iou_pairs_torch", "iou3d_matrix_torch", "iou3d_pairs_torch"]

_INSIDE_TOL = 1e-12


def _corners_in_frame(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Corners ``(P, 4)`` x and y of each ``src`` box in its ``dst`` box's frame (FL, RL, RR, FR)."""
    sx = src.new_tensor([0.5, -0.5, -0.5, 0.5])
    sy = src.new_tensor([0.5, 0.5, -0.5, -0.5])
    c = torch.cos(src[:, 4] - dst[:, 4])[:, None]
    s = torch.sin(src[:, 4] - dst[:, 4])[:, None]
    cd, sd = torch.cos(dst[:, 4]), torch.sin(dst[:, 4])
    dx, dy = src[:, 0] - dst[:, 0], src[:, 1] - dst[:, 1]
    ox = (cd * dx + sd * dy)[:, None]
    oy = (-sd * dx + cd * dy)[:, None]
    hx, hy = src[:, 2:3] * sx, src[:, 3:4] * sy
    return ox + c * hx - s * hy, oy + s * hx + c * hy


def _line_distances(
    x: torch.Tensor, y: torch.Tensor, dst: torch.Tensor, tol: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Signed distances ``(P, edge, line)`` of edge starts/ends to ``dst``'s lines, and the on-line mask."""
    hl, hw = 0.5 * dst[:, 2:3], 0.5 * dst[:, 3:4]
    s0 = torch.stack([hw - y, x + hl, y + hw, hl - x], dim=2)
    s1 = torch.roll(s0, -1, dims=1)
    t = tol[:, None, None]
    return s0, s1, (s0.abs() <= t) & (s1.abs() <= t)


def _clip_interval(
    s0: torch.Tensor, s1: torch.Tensor, free: torch.Tensor, t_cross: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cyrus–Beck parameter interval ``(P, E)`` of each edge inside the non-free half-planes."""
    ds = s1 - s0
    safe = torch.where(ds == 0, torch.ones_like(ds), ds)
    t = -s0 / safe
    if t_cross is not None:
        t = torch.where(torch.isfinite(t_cross), t_cross, t)
    inf = torch.full_like(t, math.inf)
    lo = torch.where((ds > 0) & ~free, t, -inf)
    hi = torch.where((ds < 0) & ~free, t, inf)
    hi = torch.where((ds == 0) & (s0 < 0) & ~free, -inf, hi)
    return lo.amax(dim=2).clamp(min=0.0), hi.amin(dim=2).clamp(max=1.0)


def _intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection areas ``(P,)`` of aligned non-degenerate box pairs ``(P, 5)``."""
    scale = torch.clamp(torch.maximum(a[:, 2:4].amax(dim=1), b[:, 2:4].amax(dim=1)), min=1.0)
    tol = _INSIDE_TOL * scale
    ax, ay = _corners_in_frame(a, b)
    bx, by = _corners_in_frame(b, a)
    sa0, sa1, on = _line_distances(ax, ay, b, tol)
    sb0, sb1, _ = _line_distances(bx, by, a, tol)
    dax = torch.roll(ax, -1, dims=1) - ax
    day = torch.roll(ay, -1, dims=1) - ay
    same = on & (torch.stack([-dax, -day, dax, day], dim=2) > 0)
    tlo, thi = _clip_interval(sa0, sa1, on)
    area2 = ((thi - tlo).clamp(min=0.0) * (ax * day - ay * dax)).sum(dim=1)
    # The crossing of a's edge j with b's line k, reused as the crossing of b's edge k with a's line j.
    dsa = sa1 - sa0
    ta = torch.where(dsa == 0, torch.full_like(dsa, math.nan), -sa0 / torch.where(dsa == 0, 1.0, dsa))
    xx = ax[:, :, None] + ta * dax[:, :, None]
    xy = ay[:, :, None] + ta * day[:, :, None]
    hl, hw = 0.5 * b[:, 2:3], 0.5 * b[:, 3:4]
    tb = torch.stack(
        [(hl - xx[:, :, 0]) / (2 * hl), (hw - xy[:, :, 1]) / (2 * hw),
         (xx[:, :, 2] + hl) / (2 * hl), (xy[:, :, 3] + hw) / (2 * hw)],
        dim=1,
    )  # fmt: skip
    tlo, thi = _clip_interval(sb0, sb1, on.transpose(1, 2), tb)
    thi = torch.where(same.transpose(1, 2).any(dim=2), torch.full_like(thi, -math.inf), thi)
    area2 = area2 + 0.5 * b[:, 2] * b[:, 3] * (thi - tlo).clamp(min=0.0).sum(dim=1)
    return torch.minimum((0.5 * area2).clamp(min=0.0), torch.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]))


def _pair_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection areas, 0 for degenerate boxes and pairs whose circumcircles do not meet."""
    out = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
    ra = 0.5 * torch.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * torch.hypot(b[:, 2], b[:, 3])
    near = torch.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= (ra + rb) * (1 + 1e-9) + 1e-9
    ok = near & (a[:, 2] * a[:, 3] > 0) & (b[:, 2] * b[:, 3] > 0)
    if bool(ok.any()):
        out[ok] = _intersection_area(a[ok], b[ok])
    return out


def _iou(inter: torch.Tensor, area_a: torch.Tensor, area_b: torch.Tensor) -> torch.Tensor:
    union = area_a + area_b - inter
    safe = torch.where(union > 0, union, torch.ones_like(union))
    return torch.where(union > 0, inter / safe, torch.zeros_like(inter)).clamp(0.0, 1.0)


def _check(t: torch.Tensor, ncols: int, name: str) -> torch.Tensor:
    if t.ndim != 2 or t.shape[1] != ncols:
        raise ValueError(f"{name}: expected shape (N, {ncols}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: boxes must be finite")
    return t


def bev_iou_pairs_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotated BEV IoU of aligned pairs: ``(N, 5)`` x ``(N, 5)`` -> ``(N,)`` (as :func:`geometry.bev_iou_pairs`)."""
    a, b = _check(a, 5, "a"), _check(b, 5, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have the same length, got {a.shape[0]} and {b.shape[0]}")
    return _iou(_pair_intersection(a, b), a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])


def iou3d_pairs_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3D IoU of aligned pairs: ``(N, 7)`` x ``(N, 7)`` -> ``(N,)`` (as :func:`geometry.iou3d_pairs`)."""
    a, b = _check(a, 7, "a"), _check(b, 7, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have the same length, got {a.shape[0]} and {b.shape[0]}")
    cols = [0, 1, 3, 4, 6]
    inter_bev = _pair_intersection(a[:, cols], b[:, cols])
    top = torch.minimum(a[:, 2] + 0.5 * a[:, 5], b[:, 2] + 0.5 * b[:, 5])
    bottom = torch.maximum(a[:, 2] - 0.5 * a[:, 5], b[:, 2] - 0.5 * b[:, 5])
    inter = inter_bev * (top - bottom).clamp(min=0.0)
    return _iou(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def bev_iou_matrix_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotated BEV IoU of all pairs: ``(N, 5)`` x ``(M, 5)`` -> ``(N, M)``."""
    a, b = _check(a, 5, "a"), _check(b, 5, "b")
    n, m = a.shape[0], b.shape[0]
    return bev_iou_pairs_torch(a.repeat_interleave(m, dim=0), b.repeat(n, 1)).reshape(n, m)


def iou3d_matrix_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3D IoU of all pairs: ``(N, 7)`` x ``(M, 7)`` -> ``(N, M)``."""
    a, b = _check(a, 7, "a"), _check(b, 7, "b")
    n, m = a.shape[0], b.shape[0]
    return iou3d_pairs_torch(a.repeat_interleave(m, dim=0), b.repeat(n, 1)).reshape(n, m)
