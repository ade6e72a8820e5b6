"""Geometry, the one home of boxes, frames and angles: column orders, angle wrapping, ego <-> world
transforms, BEV corners, rotated BEV IoU and 3D IoU; pure NumPy float64 and vectorised.

Box conventions (ARCHITECTURE.md): ego (LiDAR) frame, x forward, y left, z up; ``l`` along the heading, ``w``
across it; ``yaw`` counter-clockwise from +x in radians; ``z`` is the box *centre*.

* BEV box: ``(x, y, l, w, yaw)``, shape ``(N, 5)`` (:data:`BEV_COLUMNS`).
* 3D box: ``(x, y, z, l, w, h, yaw)``, shape ``(N, 7)`` (:data:`BOX_COLUMNS`); ``boxes[..., BEV_OF_BOX]`` is its
  BEV box.

Frames: a pose ``(x_m, y_m, yaw_rad)`` places the ego in the world (2D, the z axes coincide). A world point
``p`` is ``R(yaw) @ q + (x, y)`` for its ego-frame coordinates ``q``; headings differ by the pose's yaw and are
wrapped to (-pi, pi]; velocities (free vectors) only rotate. Every transform here broadcasts a ``(..., 3)``
pose against the leading axes of its input, so one call moves ``(B, A, 2)`` points of ``B`` episodes with
``(B, 1, 3)`` poses, or ``(N, 7)`` boxes each with its own ``(N, 3)`` pose. The arithmetic of each transform is
the simulator's and tracker's, operation for operation: their logs are byte-identical through these functions.

The BEV intersection of two rectangles is a convex polygon; its area is obtained without building it, by
Green's theorem: twice the area is the sum, over the boundary pieces, of ``cross(p, q)``; the boundary of
A ∩ B consists of the pieces of A's edges inside B and of B's edges inside A, each found by Cyrus–Beck
clipping of the edge against the other rectangle's four half-planes (Cyrus & Beck, 1978). Fixed shapes
(4 edges x 4 half-planes per pair) make it vectorise over all pairs with no per-pair loop.

Collinear edges are decided once per (edge of A, line of B) pair, with a tolerance of ``1e-12`` times the box
scale: an edge of A that lies on a line of B is not clipped by it, and the edge of B on that line is then
dropped if it runs the same way (so the shared piece is counted once) or kept if it runs the opposite way
(touching boxes: the two pieces cancel). Where an edge of A crosses a line of B, the edge of B on that line
is clipped at the very same point (taken from A's side), so the boundary closes exactly even for nearly
parallel lines, whose two separately computed crossings would drift apart along the line. Coincident boxes
therefore give exactly the rectangle (IoU 1), touching ones 0 and nested ones the inner box. The classic
KITTI kernel (``rotate_iou.py``) instead collects edge intersections plus contained corners and sorts them by
angle; on coincident boxes the duplicated points break it, which is why it is not used here.

Accuracy: round-off level (~1e-15) in general position; on 20,000 adversarial near-coincident, flipped,
quarter-turned, touching and nested pairs (perturbed by 1e-14..1e-6) the IoU is within 3e-11 of exact rational
arithmetic on the same corners.

3D IoU = BEV intersection area x overlap of the z-extents / union volume (the KITTI ``d3_box_overlap``
definition, in the ego frame instead of the camera frame). Zero-area or zero-volume boxes have IoU 0, never
NaN.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = [
    "BEV_COLUMNS",
    "BEV_OF_BOX",
    "BEV_YAW",
    "BOX_COLUMNS",
    "BOX_SIZE",
    "BOX_YAW",
    "bev_area_intersection_pairs",
    "bev_corners",
    "bev_iou_matrix",
    "bev_iou_pairs",
    "ego_to_world_boxes",
    "ego_to_world_points",
    "ego_to_world_velocities",
    "ego_to_world_yaws",
    "iou3d_matrix",
    "iou3d_pairs",
    "world_to_ego_boxes",
    "world_to_ego_points",
    "world_to_ego_velocities",
    "world_to_ego_yaws",
    "wrap_angle",
]

#: Column order of a 3D box array ``(..., 7)``: centre, length (along the heading), width, height, heading.
#: The log's box fields (``logs.BOX_FIELDS``: ``x_m`` ... ``yaw_rad``) follow the same order.
BOX_COLUMNS: Final = ("x", "y", "z", "l", "w", "h", "yaw")
#: Column order of a BEV box array ``(..., 5)``.
BEV_COLUMNS: Final = ("x", "y", "l", "w", "yaw")
#: The columns of a 3D box that make its BEV box: ``boxes[..., BEV_OF_BOX]`` is ``(..., 5)``.
BEV_OF_BOX: Final = tuple(BOX_COLUMNS.index(c) for c in BEV_COLUMNS)
#: The heading column of a 3D box and of a BEV box.
BOX_YAW: Final = BOX_COLUMNS.index("yaw")
BEV_YAW: Final = BEV_COLUMNS.index("yaw")
#: The size columns ``l, w, h`` of a 3D box.
BOX_SIZE: Final = slice(BOX_COLUMNS.index("l"), BOX_COLUMNS.index("h") + 1)

#: Relative tolerance of the inside test (times the pair's largest box dimension, at least 1 m).
_INSIDE_TOL = 1e-12
#: Pairs per vectorised block (keeps the (P, 4, 4) temporaries in cache).
_CHUNK = 4096
# Box-frame corner offsets in counter-clockwise order: front-left, rear-left, rear-right, front-right.
_CORNER_SX = np.array([0.5, -0.5, -0.5, 0.5])
_CORNER_SY = np.array([0.5, 0.5, -0.5, -0.5])


def wrap_angle(a: npt.ArrayLike, *, exact_in_range: bool = False) -> NDArrayFloat:
    """Angles wrapped to (-pi, pi] (``np.pi``, the float): ``mod(a + pi, 2 pi) - pi``, with -pi sent to pi.

    The result always lies in the closed-open range: the modulo lies in [0, 2 pi] (2 pi when ``a + pi`` is
    a tiny negative number), so ``w`` lies in [-pi, pi] and the one value -pi is replaced by pi. NaN and
    infinities give NaN (infinities with NumPy's invalid-value warning).

    Two variants, because the simulator's logs depend on the last bit: the modulo moves an angle that is
    already in range by up to an ulp. The default (the tracker's and the simulator's frame transforms)
    always goes through it; ``exact_in_range=True`` (the simulated detector's boxes) returns angles already
    in (-pi, pi] bit for bit, and is idempotent.

    Args:
        a: Angles in radians, any shape.
        exact_in_range: Leave angles already in (-pi, pi] untouched.

    Returns:
        float64 angles of ``a``'s shape, in (-pi, pi].
    """
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    w = np.where(w == -np.pi, np.pi, w)
    if exact_in_range:
        w = np.where((a > -np.pi) & (a <= np.pi), a, w)
    return w


def _pose(pose: npt.ArrayLike) -> NDArrayFloat:
    """``pose`` as a float64 ``(..., 3)`` array or raise ``ValueError``."""
    p = np.asarray(pose, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"pose: expected shape (..., 3) (x_m, y_m, yaw_rad), got {p.shape}")
    return p


def _vectors(v: npt.ArrayLike, name: str) -> NDArrayFloat:
    """``v`` as a float64 ``(..., 2)`` array or raise ``ValueError``."""
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2), got {a.shape}")
    return a


def world_to_ego_points(xy: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """World points into the ego frame of ``pose``.

    Args:
        xy: ``(..., 2)`` world points ``x, y`` in m.
        pose: ``(..., 3)`` ego poses ``x_m, y_m, yaw_rad`` in the world, whose leading axes broadcast
            against ``xy.shape[:-1]``.

    Returns:
        ``(..., 2)`` points in the ego frame (the broadcast leading shape).

    Raises:
        ValueError: ``xy`` is not ``(..., 2)`` or ``pose`` not ``(..., 3)``.
    """
    xy, p = _vectors(xy, "xy"), _pose(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    dx, dy = xy[..., 0] - p[..., 0], xy[..., 1] - p[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def ego_to_world_points(xy: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """Ego-frame points into the world: the inverse of :func:`world_to_ego_points` (same shapes)."""
    xy, p = _vectors(xy, "xy"), _pose(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([p[..., 0] + c * xy[..., 0] - s * xy[..., 1], p[..., 1] + s * xy[..., 0] + c * xy[..., 1]],
                    axis=-1)


def world_to_ego_yaws(yaw: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """World headings into the ego frame of ``pose``.

    Args:
        yaw: ``(...)`` world headings in rad.
        pose: ``(..., 3)`` ego poses whose leading axes broadcast against ``yaw``'s shape.

    Returns:
        ``(...)`` headings relative to the ego, wrapped to (-pi, pi] by :func:`wrap_angle`.

    Raises:
        ValueError: ``pose`` is not ``(..., 3)``.
    """
    return wrap_angle(np.asarray(yaw, dtype=np.float64) - _pose(pose)[..., 2])


def ego_to_world_yaws(yaw: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """Ego-frame headings into the world: the inverse of :func:`world_to_ego_yaws` (same shapes)."""
    return wrap_angle(np.asarray(yaw, dtype=np.float64) + _pose(pose)[..., 2])


def world_to_ego_velocities(v: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """World velocities (or any free vectors) into the ego axes of ``pose``: a rotation only.

    Args:
        v: ``(..., 2)`` vectors in world axes (``vx, vy`` in m/s); NaN rows stay NaN.
        pose: ``(..., 3)`` ego poses (only the yaw is used) whose leading axes broadcast against
            ``v.shape[:-1]``.

    Returns:
        ``(..., 2)`` the same vectors in ego axes (over ground: the ego's own motion is not subtracted).

    Raises:
        ValueError: ``v`` is not ``(..., 2)`` or ``pose`` not ``(..., 3)``.
    """
    v, p = _vectors(v, "v"), _pose(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def ego_to_world_velocities(v: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """Ego-axes vectors into world axes: the inverse of :func:`world_to_ego_velocities` (same shapes)."""
    v, p = _vectors(v, "v"), _pose(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _boxes_like(boxes: npt.ArrayLike) -> NDArrayFloat:
    """A float64 copy of ``(..., 7)`` boxes or ``ValueError``."""
    b = np.array(boxes, dtype=np.float64, copy=True)
    if b.ndim == 0 or b.shape[-1] != len(BOX_COLUMNS):
        raise ValueError(f"boxes: expected shape (..., {len(BOX_COLUMNS)}), got {b.shape}")
    return b


def world_to_ego_boxes(boxes: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """World 3D boxes into the ego frame of ``pose``: centres as points, headings as yaws, the rest kept.

    Args:
        boxes: ``(..., 7)`` boxes :data:`BOX_COLUMNS` in the world.
        pose: ``(..., 3)`` ego poses whose leading axes broadcast against ``boxes.shape[:-1]`` (and do not
            add axes to it).

    Returns:
        ``(..., 7)`` a new array of the boxes in the ego frame.

    Raises:
        ValueError: ``boxes`` is not ``(..., 7)`` or ``pose`` not ``(..., 3)``.
    """
    out = _boxes_like(boxes)
    out[..., :2] = world_to_ego_points(out[..., :2], pose)
    out[..., BOX_YAW] = world_to_ego_yaws(out[..., BOX_YAW], pose)
    return out


def ego_to_world_boxes(boxes: npt.ArrayLike, pose: npt.ArrayLike) -> NDArrayFloat:
    """Ego-frame 3D boxes into the world: the inverse of :func:`world_to_ego_boxes` (same shapes)."""
    out = _boxes_like(boxes)
    out[..., :2] = ego_to_world_points(out[..., :2], pose)
    out[..., BOX_YAW] = ego_to_world_yaws(out[..., BOX_YAW], pose)
    return out


def _check_boxes(boxes: object, ncols: int, name: str) -> NDArrayFloat:
    """Return ``boxes`` as a float64 ``(N, ncols)`` array or raise ``ValueError``."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != ncols:
        raise ValueError(f"{name}: expected shape (N, {ncols}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: boxes must be finite")
    dims = arr[:, 2:4] if ncols == len(BEV_COLUMNS) else arr[:, BOX_SIZE]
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


def _corners_in_frame(src: NDArrayFloat, dst: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Corners of each ``src`` box in its ``dst`` box's frame (origin at its centre, x along its heading).

    Args:
        src: ``(P, 5)`` boxes.
        dst: ``(P, 5)`` boxes, paired with ``src``.

    Returns:
        ``(P, 4)`` x and ``(P, 4)`` y of the corners, in :func:`bev_corners` order.
    """
    c = np.cos(src[:, 4] - dst[:, 4])[:, None]
    s = np.sin(src[:, 4] - dst[:, 4])[:, None]
    cd = np.cos(dst[:, 4])
    sd = np.sin(dst[:, 4])
    dx = src[:, 0] - dst[:, 0]
    dy = src[:, 1] - dst[:, 1]
    ox = (cd * dx + sd * dy)[:, None]
    oy = (-sd * dx + cd * dy)[:, None]
    hx = src[:, 2:3] * _CORNER_SX
    hy = src[:, 3:4] * _CORNER_SY
    return ox + c * hx - s * hy, oy + s * hx + c * hy


def _line_distances(
    x: NDArrayFloat, y: NDArrayFloat, dst: NDArrayFloat, tol: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
    """Signed distances of the edge endpoints of a polygon to the 4 edge lines of ``dst``.

    Args:
        x: ``(P, 4)`` corner x in ``dst``'s box frame.
        y: ``(P, 4)`` corner y in ``dst``'s box frame.
        dst: ``(P, 5)`` the clipping boxes.
        tol: ``(P,)`` on-line tolerance in metres.

    Returns:
        ``s0, s1``: ``(P, edge, line)`` distances (inside positive) of the start and end of each edge
        (corner ``j`` -> ``j+1``) to each line of ``dst`` (its edge ``k``), and ``on``: ``(P, edge, line)``
        whether the whole edge lies on that line within ``tol``.
    """
    hl = 0.5 * dst[:, 2:3]
    hw = 0.5 * dst[:, 3:4]
    # Lines of dst's edges FL->RL (y = hw), RL->RR (x = -hl), RR->FR (y = -hw), FR->FL (x = hl).
    s0 = np.stack([hw - y, x + hl, y + hw, hl - x], axis=2)
    s1 = np.roll(s0, -1, axis=1)
    t = tol[:, None, None]
    on = (np.abs(s0) <= t) & (np.abs(s1) <= t)
    return s0, s1, on


def _clip_interval(
    s0: NDArrayFloat, s1: NDArrayFloat, free: NDArrayBool, t_cross: NDArrayFloat | None = None
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Cyrus–Beck: the parameter interval of each edge inside all half-planes not marked ``free``.

    Args:
        s0: ``(P, E, H)`` signed distance of each edge start to each half-plane line.
        s1: ``(P, E, H)`` same for each edge end.
        free: ``(P, E, H)`` half-planes that do not constrain that edge.
        t_cross: ``(P, E, H)`` crossing parameters to use instead of ``-s0 / (s1 - s0)`` where finite.

    Returns:
        ``(P, E)`` start and end parameters; the edge piece is empty where end <= start.
    """
    ds = s1 - s0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -s0 / ds
    if t_cross is not None:
        t = np.where(np.isfinite(t_cross), t_cross, t)
    lo = np.where((ds > 0) & ~free, t, -np.inf)
    hi = np.where((ds < 0) & ~free, t, np.inf)
    hi = np.where((ds == 0) & (s0 < 0) & ~free, -np.inf, hi)
    return np.maximum(lo.max(axis=2), 0.0), np.minimum(hi.min(axis=2), 1.0)


def _intersection_area_chunk(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """BEV intersection area of aligned pairs of non-degenerate ``(P, 5)`` boxes (no checks)."""
    scale = np.maximum(1.0, np.maximum(a[:, 2:4].max(axis=1), b[:, 2:4].max(axis=1)))
    tol = _INSIDE_TOL * scale
    ax, ay = _corners_in_frame(a, b)
    bx, by = _corners_in_frame(b, a)
    sa0, sa1, on = _line_distances(ax, ay, b, tol)  # on[p, j, k]: edge j of a lies on line k of b
    sb0, sb1, _ = _line_distances(bx, by, a, tol)
    dax = np.roll(ax, -1, axis=1) - ax
    day = np.roll(ay, -1, axis=1) - ay
    # Direction of a's edge j (in b's frame) against the direction of b's edge k: -x, -y, +x, +y.
    same = on & (np.stack([-dax, -day, dax, day], axis=2) > 0)
    # Edges of a: a collinear line of b never clips them (closed boundary).
    tlo, thi = _clip_interval(sa0, sa1, on)
    # Relative to b's centre the piece [t0, t1] of edge P0 + tD contributes cross(P(t0), P(t1)) =
    # (t1 - t0) cross(P0, D) to twice the area (Green's theorem).
    area2 = (np.maximum(thi - tlo, 0.0) * (ax * day - ay * dax)).sum(axis=1)
    # Edges of b: the same on-line decision, transposed, so a shared boundary piece is counted exactly
    # once (same direction: a's copy only) or twice with opposite signs (touching boxes: cancels).
    on_t = np.swapaxes(on, 1, 2)
    # Where edge j of a crosses line k of b, edge k of b crosses line j of a at the same point. Taking that
    # point from a's side for both pieces closes the boundary exactly, even for nearly parallel lines whose
    # two independently computed crossings would disagree along the line.
    hl, hw = 0.5 * b[:, 2:3, None], 0.5 * b[:, 3:4, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = -sa0 / (sa1 - sa0)
        xx = ax[:, :, None] + ta * dax[:, :, None]  # (P, j, k) crossing point in b's frame
        xy = ay[:, :, None] + ta * day[:, :, None]
        # Parameter of that point along edge k of b (FL->RL, RL->RR, RR->FR, FR->FL in b's frame).
        tb = np.stack(
            [(hl[..., 0] - xx[:, :, 0]) / (2 * hl[..., 0]), (hw[..., 0] - xy[:, :, 1]) / (2 * hw[..., 0]),
             (xx[:, :, 2] + hl[..., 0]) / (2 * hl[..., 0]), (xy[:, :, 3] + hw[..., 0]) / (2 * hw[..., 0])],
            axis=1,
        )  # fmt: skip  # (P, k, j)
    tlo, thi = _clip_interval(sb0, sb1, on_t, tb)
    thi = np.where(np.swapaxes(same, 1, 2).any(axis=2), -np.inf, thi)
    # In b's own frame every edge of b has cross(P0, D) = 2 * (l/2) * (w/2); the sum of cross products
    # around a closed boundary does not depend on the origin, so b's pieces may use b's frame.
    area2 += 0.5 * b[:, 2] * b[:, 3] * np.maximum(thi - tlo, 0.0).sum(axis=1)
    area: NDArrayFloat = np.clip(0.5 * area2, 0.0, np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]))
    return area


def _intersection_area(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Chunked :func:`_intersection_area_chunk` (chunks that fit in cache are ~1.5x faster)."""
    out = np.empty(a.shape[0])
    for i in range(0, a.shape[0], _CHUNK):
        out[i : i + _CHUNK] = _intersection_area_chunk(a[i : i + _CHUNK], b[i : i + _CHUNK])
    return out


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
    return _iou3d_from_bev(a, b, _pair_intersection(a[:, BEV_OF_BOX], b[:, BEV_OF_BOX]))


def _bev_iou3d_pairs_unchecked(a: NDArrayFloat, b: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Rotated BEV IoU and 3D IoU of aligned ``(N, 7)`` box pairs from one BEV intersection per pair (unchecked).

    The 3D IoU is the very value of :func:`iou3d_pairs` (same operations); the BEV IoU is that of
    :func:`bev_iou_pairs` on the boxes' footprints. KITTI's BEV and 3D evaluations need both on the same pairs,
    and the intersection is the costly part.
    """
    inter_bev = _pair_intersection(a[:, BEV_OF_BOX], b[:, BEV_OF_BOX])
    bev = _iou_from(inter_bev, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])
    return bev, _iou3d_from_bev(a, b, inter_bev)


def _iou3d_from_bev(a: NDArrayFloat, b: NDArrayFloat, inter_bev: NDArrayFloat) -> NDArrayFloat:
    """3D IoU of aligned ``(N, 7)`` pairs given their BEV intersection areas."""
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
