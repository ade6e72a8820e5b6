"""Rotated-box geometry: BEV corners, rotated BEV IoU and 3D IoU, pure NumPy float64 and vectorised.

Box conventions (ARCHITECTURE.md): ego (LiDAR) frame, x forward, y left, z up; ``l`` along the heading, ``w``
across it; ``yaw`` counter-clockwise from +x in radians; ``z`` is the box *centre*.

* BEV box: ``(x, y, l, w, yaw)``, shape ``(N, 5)``.
* 3D box: ``(x, y, z, l, w, h, yaw)``, shape ``(N, 7)``.

The BEV intersection of two rectangles is the convex polygon obtained by Sutherland–Hodgman clipping of one
rectangle by the four half-planes of the other (Sutherland & Hodgman, CACM 1974), run for all pairs at once
on fixed-size vertex buffers (a convex 4-gon clipped by 4 half-planes has at most 8 vertices). A vertex on a
clip line counts as inside (tolerance ``1e-9`` times the box scale), so coincident and touching boxes need no
special case: coincident boxes give the whole rectangle (IoU 1) and touching ones a zero-area polygon
(IoU 0). The classic KITTI kernel (``rotate_iou.py``) instead collects edge intersections plus contained
corners and sorts them by angle; duplicated points on coincident boxes break that sort, which is why it is
not used here.

3D IoU = BEV intersection area x overlap of the z-extents / union volume (the KITTI ``d3_box_overlap``
definition, in the ego frame instead of the camera frame). Zero-area or zero-volume boxes have IoU 0, never NaN.
"""

from __future__ import annotations

import numpy as np

from loopgap._typing import NDArrayFloat, NDArrayInt

__all__ = [
    "bev_area_intersection_pairs",
    "bev_corners",
    "bev_iou_matrix",
    "bev_iou_pairs",
    "iou3d_matrix",
    "iou3d_pairs",
]

#: Relative tolerance of the inside test (times the pair's largest box dimension, at least 1 m).
_INSIDE_TOL = 1e-9
#: Vertex capacity of a clipped polygon: 4 + one per clip half-plane.
_MAX_VERTS = 8
# Box-frame corner offsets in counter-clockwise order: front-left, rear-left, rear-right, front-right.
_CORNER_SX = np.array([0.5, -0.5, -0.5, 0.5])
_CORNER_SY = np.array([0.5, 0.5, -0.5, -0.5])


def _check_boxes(boxes: object, ncols: int, name: str) -> NDArrayFloat:
    """Return ``boxes`` as a float64 ``(N, ncols)`` array or raise ``ValueError``."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != ncols:
        raise ValueError(f"{name}: expected shape (N, {ncols}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: boxes must be finite")
    dims = arr[:, 2:4] if ncols == 5 else arr[:, 3:6]
    if (dims < 0).any():
        raise ValueError(f"{name}: box dimensions must be >= 0")
    return arr


def bev_corners(boxes: NDArrayFloat) -> NDArrayFloat:
    """Corners of BEV boxes, counter-clockwise.

    Args:
        boxes: ``(N, 5)`` boxes ``x, y, l, w, yaw``.

    Returns:
        ``(N, 4, 2)`` corners ``(x, y)``: front-left, rear-left, rear-right, front-right.

    Raises:
        ValueError: Wrong shape, non-finite values or negative dimensions.
    """
    b = _check_boxes(boxes, 5, "boxes")
    return _corners(b)


def _corners(b: NDArrayFloat) -> NDArrayFloat:
    """Unchecked :func:`bev_corners`."""
    c = np.cos(b[:, 4])[:, None]
    s = np.sin(b[:, 4])[:, None]
    dx = _CORNER_SX[None, :] * b[:, 2:3]
    dy = _CORNER_SY[None, :] * b[:, 3:4]
    cx = b[:, 0:1] + c * dx - s * dy
    cy = b[:, 1:2] + s * dx + c * dy
    return np.stack([cx, cy], axis=-1)


def _clip_halfplane(
    verts: NDArrayFloat, count: NDArrayInt, origin: NDArrayFloat, direction: NDArrayFloat, tol: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayInt]:
    """One Sutherland–Hodgman step: keep the part of each polygon left of its directed line.

    Args:
        verts: ``(P, V, 2)`` polygon vertices; only the first ``count[p]`` of row ``p`` are used.
        count: ``(P,)`` number of vertices per polygon.
        origin: ``(P, 2)`` a point on each clip line.
        direction: ``(P, 2)`` unit direction of each clip line; inside is to its left.
        tol: ``(P,)`` inside tolerance in metres.

    Returns:
        ``(P, 8, 2)`` clipped vertices and ``(P,)`` their counts.
    """
    n_poly, n_slots, _ = verts.shape
    idx = np.arange(n_slots)[None, :]
    valid = idx < count[:, None]
    nxt = np.where(valid, (idx + 1) % np.maximum(count, 1)[:, None], 0)
    start = verts
    end = np.take_along_axis(verts, nxt[:, :, None], axis=1)
    rel_s = start - origin[:, None, :]
    rel_e = end - origin[:, None, :]
    dxx = direction[:, None, 0]
    dyy = direction[:, None, 1]
    sd_s = dxx * rel_s[..., 1] - dyy * rel_s[..., 0]
    sd_e = dxx * rel_e[..., 1] - dyy * rel_e[..., 0]
    in_s = sd_s >= -tol[:, None]
    in_e = sd_e >= -tol[:, None]
    crossing = valid & (in_s != in_e)
    denom = np.where(crossing, sd_s - sd_e, 1.0)
    t = np.clip(np.where(crossing, sd_s / denom, 0.0), 0.0, 1.0)
    inter = start + t[..., None] * (end - start)
    # For each input edge emit [intersection, end vertex]: the classic S-H output order.
    pts = np.stack([inter, end], axis=2).reshape(n_poly, 2 * n_slots, 2)
    keep = np.stack([crossing, valid & in_e], axis=2).reshape(n_poly, 2 * n_slots)
    pos = np.cumsum(keep, axis=1) - 1
    out = np.zeros((n_poly, _MAX_VERTS + 1, 2))
    rows = np.broadcast_to(np.arange(n_poly)[:, None], keep.shape)
    # Overflow (only possible through round-off on slivers) lands in a discarded spare slot.
    dest = np.minimum(pos, _MAX_VERTS)
    out[rows[keep], dest[keep]] = pts[keep]
    new_count = np.minimum(keep.sum(axis=1), _MAX_VERTS)
    return out[:, :_MAX_VERTS], new_count


def _polygon_area(verts: NDArrayFloat, count: NDArrayInt) -> NDArrayFloat:
    """Shoelace area of ``(P, V, 2)`` polygons with ``count`` valid vertices each; ``(P,)``."""
    n_slots = verts.shape[1]
    idx = np.arange(n_slots)[None, :]
    valid = idx < count[:, None]
    nxt = np.where(valid, (idx + 1) % np.maximum(count, 1)[:, None], 0)
    end = np.take_along_axis(verts, nxt[:, :, None], axis=1)
    cross = verts[..., 0] * end[..., 1] - verts[..., 1] * end[..., 0]
    area = 0.5 * np.abs(np.where(valid, cross, 0.0).sum(axis=1))
    return np.where(count >= 3, area, 0.0)


def _intersection_area(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """BEV intersection area of aligned pairs of valid ``(P, 5)`` boxes (no checks, no degenerate boxes)."""
    n = a.shape[0]
    if n == 0:
        return np.zeros(0)
    # Work relative to b's centre: smaller magnitudes, smaller round-off.
    shift = b[:, None, 0:2]
    verts = np.zeros((n, _MAX_VERTS, 2))
    verts[:, :4] = _corners(a) - shift
    clip = _corners(b) - shift
    count = np.full(n, 4, dtype=np.int64)
    scale = np.maximum(1.0, np.maximum(a[:, 2:4].max(axis=1), b[:, 2:4].max(axis=1)))
    tol = _INSIDE_TOL * scale
    # Edge k of b runs from corner k to corner k+1: FL->RL and RR->FR have length l, the other two w.
    edge_len = np.stack([b[:, 2], b[:, 3], b[:, 2], b[:, 3]], axis=1)
    for k in range(4):
        origin = clip[:, k]
        direction = (clip[:, (k + 1) % 4] - origin) / edge_len[:, k : k + 1]
        verts, count = _clip_halfplane(verts, count, origin, direction, tol)
    return _polygon_area(verts, count)


def bev_area_intersection_pairs(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """BEV intersection area of aligned box pairs.

    Args:
        a: ``(N, 5)`` boxes ``x, y, l, w, yaw``.
        b: ``(N, 5)`` boxes, paired row by row with ``a``.

    Returns:
        ``(N,)`` intersection areas in m²; 0 where either box has zero area.

    Raises:
        ValueError: Mismatched or malformed inputs.
    """
    a = _check_boxes(a, 5, "a")
    b = _check_boxes(b, 5, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have the same length, got {a.shape[0]} and {b.shape[0]}")
    return _pair_intersection(a, b)


def _pair_intersection(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Unchecked :func:`bev_area_intersection_pairs`, skipping pairs that cannot overlap."""
    out = np.zeros(a.shape[0])
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    # Circumscribed circles that do not meet imply zero overlap; this prunes most pairs of a scene.
    near = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= (ra + rb) * (1 + 1e-9) + 1e-9
    ok = near & (a[:, 2] * a[:, 3] > 0) & (b[:, 2] * b[:, 3] > 0)
    if ok.any():
        out[ok] = _intersection_area(a[ok], b[ok])
    return out


def _iou_from(inter: NDArrayFloat, area_a: NDArrayFloat, area_b: NDArrayFloat) -> NDArrayFloat:
    """IoU from intersection and areas (or volumes); 0 where the union is 0, clipped to [0, 1]."""
    union = area_a + area_b - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return np.clip(iou, 0.0, 1.0)


def bev_iou_pairs(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Rotated BEV IoU of aligned box pairs.

    Args:
        a: ``(N, 5)`` boxes ``x, y, l, w, yaw``.
        b: ``(N, 5)`` boxes, paired row by row with ``a``.

    Returns:
        ``(N,)`` IoU in [0, 1].

    Raises:
        ValueError: Mismatched or malformed inputs.
    """
    inter = bev_area_intersection_pairs(a, b)
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return _iou_from(inter, a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])


def _iou3d_pairs_unchecked(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Unchecked :func:`iou3d_pairs`."""
    inter_bev = _pair_intersection(a[:, [0, 1, 3, 4, 6]], b[:, [0, 1, 3, 4, 6]])
    top = np.minimum(a[:, 2] + 0.5 * a[:, 5], b[:, 2] + 0.5 * b[:, 5])
    bottom = np.maximum(a[:, 2] - 0.5 * a[:, 5], b[:, 2] - 0.5 * b[:, 5])
    inter = inter_bev * np.maximum(top - bottom, 0.0)
    return _iou_from(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def iou3d_pairs(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """3D IoU of aligned pairs of yaw-rotated boxes.

    Args:
        a: ``(N, 7)`` boxes ``x, y, z, l, w, h, yaw`` (z = box centre).
        b: ``(N, 7)`` boxes, paired row by row with ``a``.

    Returns:
        ``(N,)`` IoU in [0, 1]; 0 where either box has zero volume.

    Raises:
        ValueError: Mismatched or malformed inputs.
    """
    a = _check_boxes(a, 7, "a")
    b = _check_boxes(b, 7, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have the same length, got {a.shape[0]} and {b.shape[0]}")
    return _iou3d_pairs_unchecked(a, b)


def _all_pairs(n: int, m: int) -> tuple[NDArrayInt, NDArrayInt]:
    """Row and column indices of every cell of an ``(n, m)`` matrix, row-major."""
    ii, jj = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    return ii.ravel(), jj.ravel()


def bev_iou_matrix(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Rotated BEV IoU of every box of ``a`` with every box of ``b``.

    Args:
        a: ``(N, 5)`` boxes ``x, y, l, w, yaw``.
        b: ``(M, 5)`` boxes.

    Returns:
        ``(N, M)`` IoU in [0, 1].

    Raises:
        ValueError: Malformed inputs.
    """
    a = _check_boxes(a, 5, "a")
    b = _check_boxes(b, 5, "b")
    ii, jj = _all_pairs(a.shape[0], b.shape[0])
    inter = _pair_intersection(a[ii], b[jj])
    iou = _iou_from(inter, a[ii, 2] * a[ii, 3], b[jj, 2] * b[jj, 3])
    return iou.reshape(a.shape[0], b.shape[0])


def iou3d_matrix(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """3D IoU of every box of ``a`` with every box of ``b``.

    Args:
        a: ``(N, 7)`` boxes ``x, y, z, l, w, h, yaw`` (z = box centre).
        b: ``(M, 7)`` boxes.

    Returns:
        ``(N, M)`` IoU in [0, 1].

    Raises:
        ValueError: Malformed inputs.
    """
    a = _check_boxes(a, 7, "a")
    b = _check_boxes(b, 7, "b")
    ii, jj = _all_pairs(a.shape[0], b.shape[0])
    return _iou3d_pairs_unchecked(a[ii], b[jj]).reshape(a.shape[0], b.shape[0])
