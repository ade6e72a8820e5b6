"""Tests of loopgap.geometry against shapely polygons and hand-derived cases."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from shapely.geometry import Polygon

from loopgap.geometry import (
    BEV_COLUMNS,
    BEV_OF_BOX,
    BEV_YAW,
    BOX_COLUMNS,
    BOX_SIZE,
    BOX_YAW,
    bev_area_intersection_pairs,
    bev_corners,
    bev_iou_matrix,
    bev_iou_pairs,
    ego_to_world_boxes,
    ego_to_world_points,
    ego_to_world_velocities,
    ego_to_world_yaws,
    iou3d_matrix,
    iou3d_pairs,
    world_to_ego_boxes,
    world_to_ego_points,
    world_to_ego_velocities,
    world_to_ego_yaws,
    wrap_angle,
)

#: GEOS's overlay at floating precision returned an empty intersection (a MULTIPOINT) for two nested thin boxes
#: whose long edges are collinear (hypothesis found it; see test_nested_boxes_with_collinear_edges). Its
#: snap-rounding overlay on a 1e-12 m grid gets them right, within ~1e-12 of the exact area.
GRID_M = 1e-12


def _inter_area(pa: Polygon, pb: Polygon) -> float:
    return float(shapely.intersection(pa, pb, grid_size=GRID_M).area)


def _shapely_bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Slow oracle: IoU of each aligned pair via shapely polygons."""
    ca, cb = bev_corners(a), bev_corners(b)
    out = []
    for pa, pb in zip(ca, cb, strict=True):
        poly_a, poly_b = Polygon(pa), Polygon(pb)
        inter = _inter_area(poly_a, poly_b)
        union = poly_a.area + poly_b.area - inter
        out.append(inter / union if union > 0 else 0.0)
    return np.array(out)


def _shapely_iou3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Slow oracle for 3D IoU: shapely BEV intersection times z-overlap."""
    ca, cb = bev_corners(a[:, BEV_OF_BOX]), bev_corners(b[:, BEV_OF_BOX])
    out = []
    for i in range(len(a)):
        inter_bev = _inter_area(Polygon(ca[i]), Polygon(cb[i]))
        top = min(a[i, 2] + a[i, 5] / 2, b[i, 2] + b[i, 5] / 2)
        bottom = max(a[i, 2] - a[i, 5] / 2, b[i, 2] - b[i, 5] / 2)
        z_ov = max(0.0, top - bottom)
        inter = inter_bev * z_ov
        union = a[i, 3] * a[i, 4] * a[i, 5] + b[i, 3] * b[i, 4] * b[i, 5] - inter
        out.append(inter / union if union > 0 else 0.0)
    return np.array(out)


_coord = st.floats(-4.0, 4.0, allow_nan=False)
_size = st.floats(0.05, 6.0, allow_nan=False)
_yaw = st.floats(-7.0, 7.0, allow_nan=False)
_bev_box = st.tuples(_coord, _coord, _size, _size, _yaw)
_bev_boxes = st.lists(_bev_box, min_size=1, max_size=12).map(lambda rows: np.array(rows, dtype=np.float64))


def test_bev_corners_hand_derived() -> None:
    # Box at (1, 2), l = 4 along heading 90 deg, w = 2: the front is at y = 2 + 2 = 4, the left side at
    # x = 1 - 1 = 0 (left of a +y heading is -x). Front-left = (0, 4), rear-left = (0, 0), ...
    corners = bev_corners(np.array([[1.0, 2.0, 4.0, 2.0, np.pi / 2]]))
    expected = np.array([[[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]]])
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_iou_hand_derived_axis_aligned() -> None:
    # a = [0,2]x[0,2], b = [1,3]x[1,2]: intersection [1,2]x[1,2] = 1, union 4 + 2 - 1 = 5 -> 0.2.
    a = np.array([[1.0, 1.0, 2.0, 2.0, 0.0]])
    b = np.array([[2.0, 1.5, 2.0, 1.0, 0.0]])
    assert bev_iou_pairs(a, b)[0] == pytest.approx(0.2, abs=1e-12)


def test_iou_hand_derived_rotated_square() -> None:
    # Unit square vs the same square rotated 45 deg about its centre: the intersection is a regular octagon
    # of area 2(sqrt2 - 1) = 0.828427...; union = 2 - 0.828427 -> IoU = 0.828427 / 1.171573 = 0.707107.
    a = np.array([[0.0, 0.0, 1.0, 1.0, 0.0]])
    b = np.array([[0.0, 0.0, 1.0, 1.0, np.pi / 4]])
    octagon = 2 * (np.sqrt(2) - 1)
    assert bev_area_intersection_pairs(a, b)[0] == pytest.approx(octagon, abs=1e-12)
    assert bev_iou_pairs(a, b)[0] == pytest.approx(octagon / (2 - octagon), abs=1e-12)


@pytest.mark.parametrize(
    "yaw_offset",
    [0.0, np.pi, -np.pi, 2 * np.pi, np.pi / 2],
    ids=["same", "flipped", "flipped-neg", "full-turn", "square-quarter-turn"],
)
def test_coincident_boxes_iou_one(yaw_offset: float) -> None:
    # Square boxes: a quarter turn maps the box onto itself, so every case is the coincident box.
    boxes = np.array([[1.3, -2.1, 2.5, 2.5, 0.7], [100.0, 50.0, 2.0, 2.0, -3.0], [0.0, 0.0, 1e-3, 1e-3, 0.0]])
    other = boxes + np.array([0, 0, 0, 0, yaw_offset])
    np.testing.assert_allclose(bev_iou_pairs(boxes, other), 1.0, atol=1e-12)


def test_coincident_rectangles_iou_one() -> None:
    boxes = np.array([[1.3, -2.1, 4.2, 1.8, 0.7], [-20.0, 35.0, 0.6, 0.8, 2.9]])
    np.testing.assert_allclose(bev_iou_pairs(boxes, boxes), 1.0, atol=1e-12)
    np.testing.assert_allclose(bev_iou_pairs(boxes, boxes + [0, 0, 0, 0, np.pi]), 1.0, atol=1e-12)
    b3 = np.c_[boxes[:, :2], np.zeros(2), boxes[:, 2:4], np.ones(2), boxes[:, 4]]
    np.testing.assert_allclose(iou3d_pairs(b3, b3), 1.0, atol=1e-12)


def test_touching_boxes_iou_zero() -> None:
    c, s = np.cos(0.3), np.sin(0.3)
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.3]])
    # Edge to edge, edge to half edge, and rotated edge to edge (shifted by l along the heading).
    b = np.array([[2.0, 0.0, 2.0, 2.0, 0.0], [2.0, 1.0, 2.0, 2.0, 0.0], [2 * c, 2 * s, 2.0, 2.0, 0.3]])
    np.testing.assert_allclose(bev_iou_pairs(a, b), 0.0, atol=1e-12)
    # Corner to corner.
    corner = bev_iou_pairs(np.array([[0.0, 0, 2, 2, 0]]), np.array([[2.0, 2, 2, 2, 0]]))
    assert corner[0] == pytest.approx(0.0)


def test_nested_boxes() -> None:
    # Inner 1x2 box inside a 2x2 box, sharing two edges: IoU = 2 / 4 = 0.5 both ways; strictly inside and
    # rotated: a 1x1 square rotated 45 deg at the centre of a 4x4 square -> 1 / 16.
    outer = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 4.0, 4.0, 0.0]])
    inner = np.array([[0.5, 0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 1.0, 1.0, np.pi / 4]])
    np.testing.assert_allclose(bev_iou_pairs(outer, inner), [0.5, 1 / 16], atol=1e-12)
    np.testing.assert_allclose(bev_iou_pairs(inner, outer), [0.5, 1 / 16], atol=1e-12)


def test_degenerate_boxes_iou_zero_no_nan() -> None:
    a = np.array([[0.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0]])
    b = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.0]])
    iou = bev_iou_pairs(a, b)
    assert np.isfinite(iou).all()
    np.testing.assert_array_equal(iou, 0.0)
    flat = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 0.0, 0.0]])
    assert iou3d_pairs(flat, flat)[0] == 0.0


def test_z_overlap_hand_derived() -> None:
    # Same 4x2 footprint, h = 1.5, centres 0.75 apart: overlap 0.75 -> inter 8 * 0.75 = 6,
    # union 12 + 12 - 6 = 18 -> 1/3; disjoint in z -> 0.
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    b = np.array([[0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.3], [0.0, 0.0, 1.5, 4.0, 2.0, 1.5, 0.3]])
    np.testing.assert_allclose(iou3d_matrix(a, b), [[1 / 3, 0.0]], atol=1e-12)


def test_malformed_input_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        bev_iou_matrix(np.zeros((3, 4)), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        bev_iou_pairs(np.full((1, 5), np.nan), np.zeros((1, 5)))
    with pytest.raises(ValueError, match=">= 0"):
        iou3d_pairs(np.array([[0, 0, 0, -1.0, 1, 1, 0]]), np.zeros((1, 7)))
    with pytest.raises(ValueError, match="same length"):
        bev_iou_pairs(np.zeros((2, 5)), np.zeros((1, 5)))


def test_empty_inputs() -> None:
    assert bev_iou_matrix(np.zeros((0, 5)), np.zeros((3, 5))).shape == (0, 3)
    assert iou3d_matrix(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    assert bev_iou_pairs(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0,)


def test_random_boxes_match_shapely_seeded() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    a = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(0.1, 5, (n, 2)), rng.uniform(-4, 4, n)]
    b = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(0.1, 5, (n, 2)), rng.uniform(-4, 4, n)]
    np.testing.assert_allclose(bev_iou_pairs(a, b), _shapely_bev_iou(a, b), atol=1e-9, rtol=0)


def test_nested_boxes_with_collinear_edges() -> None:
    # Found by hypothesis, where shapely's plain overlay said 0: two boxes with the same centre, heading and
    # width, one shorter. The shorter lies inside the longer, so IoU = (la * w) / (lb * w) = la / lb.
    yaw, w = 1.5337452816492068, 0.142578125
    a = np.array([[1.5174968635146638e-16, 0.0, 1.9293000863679486, w, yaw]])
    b = np.array([[1.5174968635146638e-16, 0.0, 3.287109375, w, yaw]])
    want = 1.9293000863679486 / 3.287109375
    np.testing.assert_allclose(bev_iou_pairs(a, b), [want], rtol=0, atol=1e-12)
    np.testing.assert_allclose(bev_iou_matrix(b, a), [[want]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(_shapely_bev_iou(a, b), [want], rtol=0, atol=1e-9)


@pytest.mark.hypothesis
@settings(max_examples=60, deadline=None)
@given(a=_bev_boxes, b=_bev_boxes)
def test_bev_iou_matrix_matches_shapely(a: np.ndarray, b: np.ndarray) -> None:
    iou = bev_iou_matrix(a, b)
    ii, jj = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    ref = _shapely_bev_iou(a[ii.ravel()], b[jj.ravel()]).reshape(iou.shape)
    np.testing.assert_allclose(iou, ref, atol=1e-9, rtol=0)
    assert ((iou >= 0) & (iou <= 1)).all()
    # Symmetry.
    np.testing.assert_allclose(bev_iou_matrix(b, a), iou.T, atol=1e-12)


@pytest.mark.hypothesis
@settings(max_examples=60, deadline=None)
@given(
    box=_bev_box,
    eps=st.sampled_from([0.0, 1e-13, -1e-13, 1e-11, 1e-7]),
    quarter=st.integers(-4, 4),
)
def test_near_coincident_boxes_match_shapely(box: tuple[float, ...], eps: float, quarter: int) -> None:
    # Tiny perturbations of a coincident pair stress the collinear-edge decision.
    a = np.array([box])
    b = a + np.array([[eps, -eps, 0.0, eps, eps + quarter * np.pi]])
    np.testing.assert_allclose(bev_iou_pairs(a, b), _shapely_bev_iou(a, b), atol=1e-7, rtol=0)


@pytest.mark.hypothesis
@settings(max_examples=40, deadline=None)
@given(
    a=arrays(np.float64, (6, 7), elements=st.floats(0.05, 4.0)),
    b=arrays(np.float64, (6, 7), elements=st.floats(0.05, 4.0)),
)
def test_iou3d_matches_shapely(a: np.ndarray, b: np.ndarray) -> None:
    iou = iou3d_pairs(a, b)
    np.testing.assert_allclose(iou, _shapely_iou3d(a, b), atol=1e-9, rtol=0)
    assert ((iou >= 0) & (iou <= 1)).all()
    np.testing.assert_allclose(iou3d_pairs(b, a), iou, atol=1e-12)


def _exact_iou(ca: np.ndarray, cb: np.ndarray) -> float:
    """IoU of two convex quadrilaterals in exact rational arithmetic (Sutherland-Hodgman on Fractions)."""
    from fractions import Fraction

    def clip(subject: list[tuple[Fraction, Fraction]], clipper: list[tuple[Fraction, Fraction]]) -> list:
        out = subject
        for k in range(len(clipper)):
            (ax, ay), (bx, by) = clipper[k], clipper[(k + 1) % len(clipper)]
            inp, out = out, []
            for j in range(len(inp)):
                (px, py), (qx, qy) = inp[j - 1], inp[j]
                sp = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
                sq = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
                if sq >= 0:
                    if sp < 0:
                        t = sp / (sp - sq)
                        out.append((px + t * (qx - px), py + t * (qy - py)))
                    out.append((qx, qy))
                elif sp >= 0:
                    t = sp / (sp - sq)
                    out.append((px + t * (qx - px), py + t * (qy - py)))
        return out

    def area(poly: list[tuple[Fraction, Fraction]]) -> Fraction:
        return abs(sum(poly[j - 1][0] * poly[j][1] - poly[j][0] * poly[j - 1][1] for j in range(len(poly)))) / 2

    pa = [(Fraction(float(x)), Fraction(float(y))) for x, y in ca]
    pb = [(Fraction(float(x)), Fraction(float(y))) for x, y in cb]
    inter = area(clip(pa, pb)) if pa else Fraction(0)
    return float(inter / (area(pa) + area(pb) - inter))


def test_adversarial_pairs_match_exact_arithmetic() -> None:
    # Near-coincident, flipped, quarter-turned (squares), touching end to end and half-nested pairs, perturbed
    # by 1e-14 .. 1e-6: nearly parallel edges are where clipping is ill-conditioned.
    rng = np.random.default_rng(3)
    n = 300
    a = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(0.05, 6, (n, 2)), rng.uniform(-7, 7, n)]
    kind = np.arange(n) % 5
    a[kind == 2, 3] = a[kind == 2, 2]
    b = a + rng.choice([0, 1e-14, 1e-12, 1e-10, 1e-8, 1e-6], (n, 5)) * rng.choice([-1, 1], (n, 5))
    b[kind == 1, 4] += np.pi
    b[kind == 2, 4] += np.pi / 2
    for k, frac in ((3, 1.0), (4, 0.5)):
        sel = kind == k
        b[sel, 0] += np.cos(a[sel, 4]) * a[sel, 2] * frac
        b[sel, 1] += np.sin(a[sel, 4]) * a[sel, 2] * frac
    b[kind == 4, 3] *= 0.5
    iou = bev_iou_pairs(a, b)
    ca, cb = bev_corners(a), bev_corners(b)
    exact = np.array([_exact_iou(ca[i], cb[i]) for i in range(n)])
    np.testing.assert_allclose(iou, exact, atol=1e-9, rtol=0)


# --- column orders ---------------------------------------------------------------------------------------


def test_column_orders() -> None:
    assert BOX_COLUMNS == ("x", "y", "z", "l", "w", "h", "yaw")
    assert BEV_COLUMNS == ("x", "y", "l", "w", "yaw")
    assert BEV_OF_BOX == (0, 1, 3, 4, 6)
    assert (BOX_YAW, BEV_YAW) == (6, 4)
    boxes = np.arange(14.0).reshape(2, 7)
    np.testing.assert_array_equal(boxes[:, BEV_OF_BOX], boxes[:, [0, 1, 3, 4, 6]])
    np.testing.assert_array_equal(boxes[:, BOX_SIZE], boxes[:, 3:6])


# --- angle wrapping --------------------------------------------------------------------------------------


def _old_mod_wrap(a: np.ndarray) -> np.ndarray:
    """The tracker's and the simulator's formula before geometry owned it (their logs depend on its bits)."""
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w <= -np.pi, np.pi, w)


def _old_detector_wrap(a: np.ndarray) -> np.ndarray:
    """The simulated detector's formula before geometry owned it: in-range angles left bit-exact."""
    return np.where((a > -np.pi) & (a <= np.pi), a, _old_mod_wrap(a))


def test_wrap_angle_edges() -> None:
    # -pi is the one value of the modulo's [-pi, pi] outside the range; pi and odd multiples of pi map to pi.
    got = wrap_angle(np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, -2 * np.pi]))
    np.testing.assert_array_equal(got[:4], np.pi)
    np.testing.assert_allclose(got[4:], 0.0, atol=1e-15)
    # A tiny negative a + pi makes the modulo return 2 pi exactly: the result is pi, not beyond it.
    assert wrap_angle(-np.pi - 1e-17) == np.pi
    with np.errstate(invalid="ignore"):  # numpy warns on inf % x, as it should
        assert np.isnan(wrap_angle(np.array([np.nan, np.inf, -np.inf]))).all()
    assert wrap_angle(0.5).shape == ()


def test_wrap_angle_exact_in_range_keeps_bits() -> None:
    # The modulo moves 0.1 by an ulp ((0.1 + pi) - pi != 0.1 in floats); the exact variant does not.
    assert wrap_angle(0.1) != 0.1
    assert wrap_angle(0.1, exact_in_range=True) == 0.1
    assert wrap_angle(-np.pi, exact_in_range=True) == np.pi
    assert wrap_angle(np.pi, exact_in_range=True) == np.pi


def test_wrap_angle_bit_for_bit_with_the_replaced_formulas() -> None:
    # The simulator's byte-identical logs rest on this: both variants are the old code, bit for bit.
    rng = np.random.default_rng(12)
    a = np.concatenate([rng.uniform(-20.0, 20.0, 20_000), rng.uniform(-np.pi, np.pi, 20_000),
                        np.pi * rng.integers(-6, 7, 200), [-np.pi, np.pi, np.nextafter(-np.pi, 0.0)]])
    np.testing.assert_array_equal(wrap_angle(a), _old_mod_wrap(a))
    np.testing.assert_array_equal(wrap_angle(a, exact_in_range=True), _old_detector_wrap(a))


@pytest.mark.hypothesis
@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1e6, 1e6, allow_nan=False), exact=st.booleans())
def test_wrap_angle_range_and_value(a: float, exact: bool) -> None:
    w = float(wrap_angle(a, exact_in_range=exact))
    assert -np.pi < w <= np.pi
    # Same angle: the difference is a multiple of 2 pi (up to the round-off of a + pi at that magnitude).
    k = (a - w) / (2 * np.pi)
    assert abs(k - round(k)) <= 1e-9 * max(1.0, abs(a))
    if exact and -np.pi < a <= np.pi:
        assert w == a


# --- frames ----------------------------------------------------------------------------------------------


def test_frames_hand_derived() -> None:
    # Ego at (1, 2) heading +y (yaw pi/2): its x axis is world +y, its y axis (left) world -x. The world
    # point (1, 5) lies 3 m ahead: ego (3, 0); (0, 2) lies 1 m to the left: ego (0, 1).
    pose = np.array([1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(world_to_ego_points([[1.0, 5.0], [0.0, 2.0]], pose), [[3.0, 0.0], [0.0, 1.0]],
                               atol=1e-12)
    np.testing.assert_allclose(ego_to_world_points([[3.0, 0.0], [0.0, 1.0]], pose), [[1.0, 5.0], [0.0, 2.0]],
                               atol=1e-12)
    # A heading of pi (world -x) is pi/2 to the ego's left; a world velocity along +y is straight ahead,
    # and does not depend on where the ego is (a free vector only rotates).
    assert world_to_ego_yaws(np.pi, pose) == pytest.approx(np.pi / 2)
    assert ego_to_world_yaws(np.pi / 2, pose) == pytest.approx(np.pi)
    np.testing.assert_allclose(world_to_ego_velocities([0.0, 4.0], pose), [4.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ego_to_world_velocities([4.0, 0.0], pose), [0.0, 4.0], atol=1e-12)
    box = np.array([1.0, 5.0, 0.8, 4.5, 1.9, 1.6, np.pi])
    ego_box = world_to_ego_boxes(box[None], pose[None])
    np.testing.assert_allclose(ego_box, [[3.0, 0.0, 0.8, 4.5, 1.9, 1.6, np.pi / 2]], atol=1e-12)
    np.testing.assert_allclose(ego_to_world_boxes(ego_box, pose[None]), box[None], atol=1e-12)


def test_frames_round_trip_and_wrapped_yaw() -> None:
    rng = np.random.default_rng(3)
    boxes = np.c_[rng.uniform(-80, 80, (500, 3)), rng.uniform(0.3, 5, (500, 3)), rng.uniform(-np.pi, np.pi, 500)]
    poses = np.c_[rng.uniform(-500, 500, (500, 2)), rng.uniform(-3 * np.pi, 3 * np.pi, 500)]
    world = ego_to_world_boxes(boxes, poses)
    back = world_to_ego_boxes(world, poses)
    np.testing.assert_allclose(back[:, :BOX_YAW], boxes[:, :BOX_YAW], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, BOX_YAW] - boxes[:, BOX_YAW]), 0.0, atol=1e-12)
    assert ((world[:, BOX_YAW] > -np.pi) & (world[:, BOX_YAW] <= np.pi)).all()
    np.testing.assert_array_equal(world[:, 2:6], boxes[:, 2:6])
    v = rng.normal(size=(500, 2))
    np.testing.assert_allclose(world_to_ego_velocities(ego_to_world_velocities(v, poses), poses), v, atol=1e-12)
    # A rotation keeps lengths; distances to the ego are the same in both frames.
    np.testing.assert_allclose(np.hypot(*world_to_ego_points(world[:, :2], poses).T), np.hypot(*boxes[:, :2].T))


def test_frames_batched_shapes_bit_for_bit() -> None:
    # (B, A, 2) points of B episodes against (B, 1, 3) poses, or (A, 2) shared world points against them,
    # give what each episode computed alone, and what the simulator's old _to_ego computed, bit for bit.
    rng = np.random.default_rng(5)
    b, a = 4, 6
    xy, yaw, vel = rng.uniform(-50, 50, (b, a, 2)), rng.uniform(-4, 4, (b, a)), rng.normal(size=(b, a, 2))
    ex, ey, eyaw = rng.uniform(-50, 50, b), rng.uniform(-50, 50, b), rng.uniform(-np.pi, np.pi, b)
    pose = np.stack([ex, ey, eyaw], axis=-1)[:, None]
    got_xy, got_yaw = world_to_ego_points(xy, pose), world_to_ego_yaws(yaw, pose)
    got_vel = world_to_ego_velocities(vel, pose)
    assert got_xy.shape == (b, a, 2) and got_yaw.shape == (b, a) and got_vel.shape == (b, a, 2)
    c, s = np.cos(eyaw)[:, None], np.sin(eyaw)[:, None]
    dx, dy = xy[..., 0] - ex[:, None], xy[..., 1] - ey[:, None]
    np.testing.assert_array_equal(got_xy, np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1))
    np.testing.assert_array_equal(got_yaw, _old_mod_wrap(yaw - eyaw[:, None]))
    np.testing.assert_array_equal(
        got_vel, np.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], axis=-1))
    for i in range(b):
        np.testing.assert_array_equal(got_xy[i], world_to_ego_points(xy[i], pose[i, 0]))
    shared = world_to_ego_points(xy[0], pose)
    assert shared.shape == (b, a, 2)
    np.testing.assert_array_equal(shared, world_to_ego_points(np.broadcast_to(xy[0], (b, a, 2)), pose))
    np.testing.assert_array_equal(world_to_ego_points(np.zeros((0, 2)), pose[0, 0]), np.zeros((0, 2)))
    assert world_to_ego_points(np.zeros((0, 2)), pose).shape == (b, 0, 2)


def test_frames_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="pose"):
        world_to_ego_points(np.zeros((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="xy"):
        world_to_ego_points(np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="v"):
        world_to_ego_velocities(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="boxes"):
        world_to_ego_boxes(np.zeros((2, 5)), np.zeros(3))
