"""Overlaps (monocd.eval.iou) against shapely (random and hypothesis-generated pairs) and the degenerate cases;
then each function's dtypes, shapes and extreme inputs by hand, in a section of its own."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from monocd.eval.iou import (
    _clip_half_plane,
    _ratio,
    bev_and_3d_iou_pairs,
    bev_corners_np,
    bev_intersection_pairs,
    bev_iou,
    bev_iou_pairs,
    box2d_overlap_pairs,
    convex_intersection_area,
    iou2d,
    iou3d,
    iou3d_pairs,
    polygon_area,
)
from monocd.geometry import bev_corners


def shapely_inter(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ca, cb = bev_corners_np(a), bev_corners_np(b)
    return np.array([Polygon(p).intersection(Polygon(q)).area for p, q in zip(ca, cb)])


def random_boxes(rng, n, spread=3.0, size=(0.05, 5.0)):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(*size, (n, 2)), rng.uniform(-4, 4, n)]


def test_corners_equal_geometry_bev_corners():
    rng = np.random.default_rng(0)
    b = random_boxes(rng, 200)
    ref = bev_corners(*[torch.tensor(b[:, k]) for k in range(5)]).numpy()
    np.testing.assert_allclose(bev_corners_np(b), ref, atol=1e-12)
    assert np.all(np.array([Polygon(p).exterior.is_ccw for p in bev_corners_np(b)]))


def test_intersection_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 4000), random_boxes(rng, 4000)
    ref = shapely_inter(a, b)
    assert (ref > 0).mean() > 0.3  # mostly overlapping pairs
    np.testing.assert_allclose(bev_intersection_pairs(a, b), ref, rtol=1e-9, atol=1e-12)


finite = dict(allow_nan=False, allow_infinity=False)
box_st = st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite), st.floats(0.01, 15, **finite),
                   st.floats(0.01, 15, **finite), st.floats(-7, 7, **finite))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(box_st, box_st), min_size=1, max_size=12))
def test_intersection_matches_shapely_hypothesis(pairs):
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    got = bev_intersection_pairs(a, b)
    ref = shapely_inter(a, b)
    scale = np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9 * scale.max())
    iou = bev_iou_pairs(a, b)
    assert np.all((iou >= 0) & (iou <= 1 + 1e-12))


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3),
       st.lists(st.tuples(box_st, st.floats(1e-3, 1e3), st.floats(1e-3, 1e3)), min_size=1, max_size=8))
def test_intersection_matches_shapely_any_scale(sx, sz, pairs):
    """Tiny to huge boxes: box b is box a's neighbour scaled by 10**sx / 10**sz around (x, z)."""
    a = np.array([p[0] for p in pairs])
    sa, sb = np.array([p[1] for p in pairs]), np.array([p[2] for p in pairs])
    a[:, 2] *= sa
    a[:, 3] *= sb
    b = a.copy()
    b[:, 0] += a[:, 2] * 10 ** (sx / 3) * 0.3
    b[:, 1] += a[:, 3] * 10 ** (sz / 3) * 0.3
    b[:, 2] *= 10 ** sx
    b[:, 4] += sz
    got = bev_intersection_pairs(a, b)
    shift = np.c_[a[:, :2], np.zeros((len(a), 3))]  # shapely on boxes moved next to the origin
    ref = shapely_inter(a - shift, b - shift)
    scale = np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-12 * scale.max())
    assert np.all(got <= scale * (1 + 1e-9))


@settings(max_examples=200, deadline=None)
@given(box_st)
def test_identical_boxes_have_iou_one(b):
    b = np.array([b])
    assert bev_iou_pairs(b, b)[0] == pytest.approx(1.0, abs=1e-12)
    b3 = np.c_[b[:, 0], [1.6], b[:, 1], [1.5], b[:, 2:]]
    assert iou3d_pairs(b3, b3)[0] == pytest.approx(1.0, abs=1e-12)


def test_degenerate_cases():
    unit = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])  # [-1, 1] x [-1, 1]
    def inter(b):
        return bev_intersection_pairs(unit, np.array([b]))[0]
    # shared edge, touching corner, disjoint: zero area
    assert inter([2.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    assert inter([2.0, 2.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    assert inter([5.0, 0.0, 2.0, 2.0, 0.0]) == 0.0
    # half overlap along a shared edge line; rotation by 90 deg of a square is the same square
    assert inter([1.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(2.0, rel=1e-12)
    assert inter([0.0, 0.0, 2.0, 2.0, math.pi / 2]) == pytest.approx(4.0, rel=1e-12)
    assert inter([0.0, 0.0, 2.0, 2.0, math.pi]) == pytest.approx(4.0, rel=1e-12)
    # nested, and a 45-degree diamond inside the square (corners on the edges)
    assert inter([0.2, 0.1, 0.5, 0.3, 0.7]) == pytest.approx(0.15, rel=1e-12)
    assert inter([0.0, 0.0, math.sqrt(2), math.sqrt(2), math.pi / 4]) == pytest.approx(2.0, rel=1e-12)
    # tiny and huge boxes, far from the origin
    tiny = np.array([[1e4, -1e4, 1e-6, 2e-6, 0.3]])
    assert bev_iou_pairs(tiny, tiny)[0] == pytest.approx(1.0, abs=1e-9)
    shifted = tiny + [[0.5e-6, 0, 0, 0, 0]]
    ref = shapely_inter(tiny - [[1e4, -1e4, 0, 0, 0]], shifted - [[1e4, -1e4, 0, 0, 0]])[0]
    assert bev_intersection_pairs(tiny, shifted)[0] == pytest.approx(ref, rel=1e-6)
    huge = np.array([[0.0, 0.0, 1e6, 2e6, 0.1]])
    assert bev_intersection_pairs(huge, huge)[0] == pytest.approx(2e12, rel=1e-12)
    # zero-size boxes: zero intersection, IoU 0 (no division by zero)
    flat = np.array([[0.0, 0.0, 0.0, 2.0, 0.0]])
    assert bev_intersection_pairs(unit, flat)[0] == 0.0
    assert bev_iou_pairs(flat, flat)[0] == 0.0


def test_convex_intersection_accepts_either_orientation():
    sq = np.array([[[0, 0], [2, 0], [2, 2], [0, 2]]], float)
    other = np.array([[[1, 1], [3, 1], [3, 3], [1, 3]]], float)
    for a in (sq, sq[:, ::-1]):
        for b in (other, other[:, ::-1]):
            assert convex_intersection_area(a, b)[0] == pytest.approx(1.0)


def test_pairwise_matrices_and_3d():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 5), random_boxes(rng, 7)
    m = bev_iou(a, b)
    assert m.shape == (5, 7)
    np.testing.assert_allclose(m[2, 3], bev_iou_pairs(a[2:3], b[3:4])[0])
    # 3D: boxes (x, y, z, h, w, l, ry); bottom at y, spanning [y - h, y]
    a3 = np.array([[0, 2.0, 0, 2.0, 2.0, 2.0, 0.0]])
    b3 = np.array([[0, 3.0, 0, 2.0, 2.0, 2.0, 0.0]])  # same footprint, half the height overlaps
    assert iou3d(a3, b3)[0, 0] == pytest.approx(4.0 / (8 + 8 - 4))
    c3 = np.array([[0, 4.0, 0, 2.0, 2.0, 2.0, 0.0]])  # touching faces
    assert iou3d(a3, c3)[0, 0] == 0.0
    rng = np.random.default_rng(3)
    def boxes3d():
        return np.c_[rng.uniform(-2, 2, 500), rng.uniform(1, 2, 500), rng.uniform(-2, 2, 500),
                     rng.uniform(0.5, 2, (500, 3)), rng.uniform(-3, 3, 500)]
    p, q = boxes3d(), boxes3d()
    bev_p, bev_q = p[:, [0, 2, 4, 5, 6]], q[:, [0, 2, 4, 5, 6]]
    dy = np.clip(np.minimum(p[:, 1], q[:, 1]) - np.maximum(p[:, 1] - p[:, 3], q[:, 1] - q[:, 3]), 0, None)
    inter = shapely_inter(bev_p, bev_q) * dy
    ref = inter / (np.prod(p[:, 3:6], 1) + np.prod(q[:, 3:6], 1) - inter)
    np.testing.assert_allclose(iou3d_pairs(p, q), ref, rtol=1e-9, atol=1e-12)
    bev, i3 = bev_and_3d_iou_pairs(p, q)
    np.testing.assert_allclose(bev, bev_iou_pairs(bev_p, bev_q), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(i3, iou3d_pairs(p, q), rtol=1e-12, atol=1e-15)


def test_2d_overlaps_against_shapely():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 100, (1000, 2))
    a = np.c_[xy, xy + rng.uniform(0.5, 40, (1000, 2))]
    xy = rng.uniform(0, 100, (1000, 2))
    b = np.c_[xy, xy + rng.uniform(0.5, 40, (1000, 2))]
    inter = np.array([box(*p).intersection(box(*q)).area for p, q in zip(a, b)])
    area_a = np.array([box(*p).area for p in a])
    area_b = np.array([box(*q).area for q in b])
    np.testing.assert_allclose(box2d_overlap_pairs(a, b), inter / (area_a + area_b - inter), atol=1e-12)
    np.testing.assert_allclose(box2d_overlap_pairs(a, b, "a"), inter / area_a, atol=1e-12)
    assert iou2d(a[:3], a[:3]) == pytest.approx(np.eye(3))
    with pytest.raises(ValueError):
        box2d_overlap_pairs(a, b, "b")


# ------------------------------------------------------------------------------------------------------------
# Each function's edge cases by hand. Several use float32 inputs: 4097 * 4097 = 16785409 needs 25 significant
# bits, one more than float32 has, so a product formed in float32 rounds it to 16785408; the module computes
# everything in float64.
# ------------------------------------------------------------------------------------------------------------
SQUARE = np.array([[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]])  # [0, 2] x [0, 2], counter-clockwise


# --- bev_corners_np ---------------------------------------------------------------------------------------


def test_bev_corners_of_a_single_box_and_of_a_batch():
    """The +-l/2 and +-w/2 offsets are stacked on the last axis, so a single box ``[5]`` gives ``[4, 2]`` and a
    ``[2, 1, 5]`` batch ``[2, 1, 4, 2]``."""
    # (x, z, w, l, ry) = (1, 2, 2, 4, 0): x +- l/2 = -1, 3; z +- w/2 = 1, 3 -> corners 3, 2, 1, 0 of the box
    one = bev_corners_np(np.array([1.0, 2.0, 2.0, 4.0, 0.0]))
    np.testing.assert_array_equal(one, [[-1, 3], [-1, 1], [3, 1], [3, 3]])
    # a 2 x 2 square at the origin: corners at +-1
    batch = bev_corners_np(np.array([[[1.0, 2.0, 2.0, 4.0, 0.0]], [[0.0, 0.0, 2.0, 2.0, 0.0]]]))
    assert batch.shape == (2, 1, 4, 2)
    np.testing.assert_array_equal(batch[0, 0], one)
    np.testing.assert_array_equal(batch[1, 0], [[-1, 1], [-1, -1], [1, -1], [1, 1]])


def test_bev_corners_of_float32_boxes_are_float64():
    """Float32 boxes are converted first; at x = 2**24 float32 has a spacing of 2, so x + l/2 = 2**24 + 1 would
    round to 2**24 in float32."""
    box = np.array([[2.0**24, 0.0, 2.0, 2.0, 0.0]], dtype=np.float32)
    c = bev_corners_np(box)
    assert c.dtype == np.float64
    # x +- l/2 = 2**24 -+ 1 (both exact in float64), z +- w/2 = +-1
    np.testing.assert_array_equal(c[0, :, 0], [2.0**24 - 1, 2.0**24 - 1, 2.0**24 + 1, 2.0**24 + 1])
    np.testing.assert_array_equal(c[0, :, 1], [1, -1, -1, 1])


# --- polygon_area -------------------------------------------------------------------------------------------


def test_polygon_area_of_float32_vertices_is_computed_in_float64():
    """The right triangle with legs 4097 has area 4097**2 / 2 = 8392704.5; with the cross product formed in
    float32 it would be 16785408 / 2 = 8392704."""
    tri = np.array([[[0.0, 0.0], [4097.0, 0.0], [0.0, 4097.0]]], dtype=np.float32)
    area = polygon_area(tri)
    assert area.dtype == np.float64
    assert area[0] == 8392704.5


def test_polygon_area_ignores_the_vertices_after_count():
    """Only the ``count`` leading vertices are read; NaN padding after them must not reach the sum
    (with ``idx <= count`` the padding vertex enters as NaN * 0 = NaN)."""
    nan = [np.nan, np.nan]
    poly = np.array([
        [[0, 0], [2, 0], [2, 2], [0, 2], nan],  # 2 x 2 square: 4
        [[0, 0], [2, 0], [0, 2], nan, nan],  # right triangle with legs 2: 2 * 2 / 2 = 2
    ])
    np.testing.assert_array_equal(polygon_area(poly, np.array([4, 3])), [4.0, 2.0])


# --- _clip_half_plane ---------------------------------------------------------------------------------------


def test_clip_line_through_two_vertices_keeps_each_once():
    """The square [0, 2]^2 clipped to x + y <= 2 (the line from (2, 0) towards (0, 2)) is the triangle (0, 0),
    (2, 0), (0, 2) with 3 vertices. The two corners on the line are kept as vertices; an edge touching the line
    at one end is not a crossing (a crossing there would emit the same corner a second time: 4 vertices)."""
    # signed distances 2 (2 - x - y): (0,0) 4, (2,0) 0, (2,2) -4, (0,2) 0
    out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[2.0, 0.0]]), np.array([[-2.0, 2.0]]))
    np.testing.assert_array_equal(count, [3])
    np.testing.assert_array_equal(out, [[[0, 0], [2, 0], [0, 2]]])


def test_clip_output_is_as_wide_as_the_largest_polygon():
    """The output has max(largest count, 1) vertex slots: one for a square clipped away entirely (y >= 3), and
    an empty batch (P = 0) works (``max(initial=0)``)."""
    # y >= 3 (left of the line through (0, 3) with direction (1, 0)): d = y - 3 < 0 for every corner
    out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[0.0, 3.0]]), np.array([[1.0, 0.0]]))
    np.testing.assert_array_equal(count, [0])
    assert out.shape == (1, 1, 2)
    np.testing.assert_array_equal(out, [[[0, 0]]])
    out, count = _clip_half_plane(np.zeros((0, 4, 2)), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)))
    assert out.shape == (0, 1, 2)
    assert count.shape == (0,)


def test_clip_with_an_infinite_direction_gives_nan_crossings_silently():
    """The crossing parameter t = d / (d - d_next) is inf / inf when the signed distances are infinite; the
    helper returns NaN crossing points without a RuntimeWarning."""
    # line y = 1 with direction (inf, 0): d = inf * (y - 1) = -inf, -inf, inf, inf for the 4 corners;
    # (2, 2) and (0, 2) are kept, edges 1 -> 2 and 3 -> 0 cross with t = nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[0.0, 1.0]]), np.array([[np.inf, 0.0]]))
    np.testing.assert_array_equal(count, [4])
    np.testing.assert_array_equal(out, [[[np.nan, np.nan], [2, 2], [0, 2], [np.nan, np.nan]]])


# --- convex_intersection_area -------------------------------------------------------------------------------


def test_convex_intersection_of_an_empty_batch_is_empty():
    """P = 0 pairs give a float64 array of shape (0,)."""
    out = convex_intersection_area(np.zeros((0, 4, 2)), np.zeros((0, 4, 2)))
    assert out.shape == (0,)
    assert out.dtype == np.float64


def test_convex_intersection_with_a_degenerate_b_is_zero_without_warnings():
    """B collapsed to the segment y = 1 (orientation 0) gives area 0, and the clip directions are multiplied by
    that orientation, never divided (no 0 / 0)."""
    seg = np.array([[[0.0, 1.0], [2.0, 1.0], [2.0, 1.0], [0.0, 1.0]]])  # zero-width rectangle
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = convex_intersection_area(SQUARE, seg)
    np.testing.assert_array_equal(out, [0.0])


def test_convex_intersection_offsets_a_float32_b_in_float64():
    """B's vertices are taken relative to its first vertex in float64. B = [0.5, 2**24] x [0.5, 2**24]
    (float32-exact); in float32, 2**24 - 0.5 would round to 2**24, moving B's right edge out by 0.5."""
    b = np.array([[[0.5, 0.5], [2.0**24, 0.5], [2.0**24, 2.0**24], [0.5, 2.0**24]]], dtype=np.float32)
    # A = [2**24 - 1, 2**24 + 1] x [1, 2] sticks out of B's right edge x = 2**24: A & B = [2**24 - 1, 2**24] x
    # [1, 2], area 1 x 1 = 1 (1.5 x 1 with the edge at 2**24 + 0.5)
    a = np.array([[[2.0**24 - 1, 1.0], [2.0**24 + 1, 1.0], [2.0**24 + 1, 2.0], [2.0**24 - 1, 2.0]]])
    np.testing.assert_array_equal(convex_intersection_area(a, b), [1.0])


def test_convex_intersection_rounds_a_longdouble_a_to_float64_first():
    """Inputs are float64 ("everything is float64"): a wider A is rounded on entry, not after its offset from B
    is taken. float64's spacing at 2**53 is 2, so 2**53 + 0.5 -> 2**53 and 2**53 + 1.5 -> 2**53 + 2: A =
    [2**53 + 0.5, 2**53 + 1.5] x [1, 2] becomes [2**53, 2**53 + 2] x [1, 2], inside B = [2**53, 2**53 + 8] x
    [0, 8]: area 2 x 1 = 2 (1 if offset first)."""
    big = np.longdouble(2**53)
    x0, x1 = big + np.longdouble(0.5), big + np.longdouble(1.5)
    a = np.array([[[x0, 1], [x1, 1], [x1, 2], [x0, 2]]], dtype=np.longdouble)
    b = np.array([[[2.0**53, 0.0], [2.0**53 + 8, 0.0], [2.0**53 + 8, 8.0], [2.0**53, 8.0]]])
    out = convex_intersection_area(a, b)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [2.0])


# --- bev_intersection_pairs ---------------------------------------------------------------------------------


def test_bev_intersection_offsets_a_float32_a_in_float64():
    """The centre of a is taken relative to b's in float64. a = (3, 0, w 4, l 4) spans x in [1, 5], z in
    [-2, 2]; b = (2**-24, 0, 2, 2) spans x in [2**-24 - 1, 2**-24 + 1], z in [-1, 1]: overlap 2**-24 x 2 =
    2**-23. In float32, 3 - 2**-24 rounds to 3 (spacing 2**-22), which would make the boxes only touch (area 0)."""
    a = np.array([[3.0, 0.0, 4.0, 4.0, 0.0]], dtype=np.float32)
    b = np.array([[2.0**-24, 0.0, 2.0, 2.0, 0.0]])
    assert bev_intersection_pairs(a, b)[0] == 2.0**-23  # exact: every coordinate is a dyadic fraction


def test_bev_intersection_keeps_thin_corner_overlaps():
    """The bounding-circle pre-test must not drop a real overlap. Two 3 x 3 squares overlapping by e x e at a
    corner have centres sqrt(2) (3 - e) apart, only sqrt(2) e inside the sum of their radii 3 sqrt(2) / 2 + 3
    sqrt(2) / 2.

    * e = 2**-32: the circles overlap by e / 3 = 7.8e-11 of their radius sum, inside the 1e-9 tolerance:
      area e**2;
    * e = 2**-25 (overlap e / 3 = 9.9e-9 of the sum) with b given in float32: b is converted to float64
      first, so the area is e**2 (b's radius 0.5 hypot(3, 3) formed in float32 is 4.5e-8 of it short,
      2.3e-8 of the sum: the pair would be skipped)."""
    for e, dtype in ((2.0**-32, np.float64), (2.0**-25, np.float32)):
        a = np.array([[-(3 - e), -(3 - e), 3.0, 3.0, 0.0]])
        b = np.array([[0.0, 0.0, 3.0, 3.0, 0.0]], dtype=dtype)
        # a spans [-4.5 + e, -1.5 + e] in x and z, b spans [-1.5, 1.5]: overlap e x e
        assert bev_intersection_pairs(a, b)[0] == e**2  # exact (dyadic coordinates); 0 if skipped


def test_bev_intersection_skips_far_pairs_without_arithmetic():
    """Pairs whose bounding circles (radius half the diagonal, 1e-9 tolerance) are apart are not clipped. Two
    1e200 squares 2e200 apart (radius sum sqrt(2) 1e200 = 1.41e200) have intersection 0, computed silently;
    clipping them would overflow (1e200**2)."""
    a = np.array([[0.0, 0.0, 1e200, 1e200, 0.0]])
    b = np.array([[2e200, 0.0, 1e200, 1e200, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = bev_intersection_pairs(a, b)
    np.testing.assert_array_equal(out, [0.0])


# --- _ratio -------------------------------------------------------------------------------------------------


def test_ratio_is_zero_for_a_non_positive_union_and_silent_on_inf():
    """A union <= 0 gives 0 (not inter / 1), and inf / inf is NaN without a RuntimeWarning."""
    inter = np.array([1.0, 2.0, 1.0, 0.0, np.inf])
    union = np.array([4.0, 0.0, 0.0, -1.0, np.inf])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = _ratio(inter, union)
    # 1 / 4; union 0 -> 0 (twice); union < 0 -> 0; inf / inf -> nan
    np.testing.assert_array_equal(out, [0.25, 0.0, 0.0, 0.0, np.nan])


# --- IoUs of float32 boxes (areas formed in float64) -----------------------------------------------------


def test_bev_iou_of_a_float32_box_with_itself_is_one():
    """A 4097 x 4097 box against itself has intersection = union = 16785409 and IoU 1 with either side in
    float32 (the float32 area 16785408 would give 1 + 6e-8)."""
    box = np.array([[0.0, 0.0, 4097.0, 4097.0, 0.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert bev_iou_pairs(a, b)[0] == 1.0


def test_iou3d_of_a_float32_box_with_itself_is_one():
    """A box of h 1, w 4097, l 4097 against itself has volume 16785409 on both sides of the ratio: BEV and 3D
    IoU 1 with either side in float32 (the float32 volume / area 16785408 would give 1 + 6e-8)."""
    box = np.array([[0.0, 1.0, 0.0, 1.0, 4097.0, 4097.0, 0.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert iou3d_pairs(a, b)[0] == 1.0
        bev, i3 = bev_and_3d_iou_pairs(a, b)
        assert (bev[0], i3[0]) == (1.0, 1.0)


def test_box2d_overlap_of_a_float32_box_with_itself_is_one():
    """The 4097 x 4097 image box against itself: IoU and intersection / area of a are 16785409 / 16785409 = 1
    with either side in float32."""
    box = np.array([[0.0, 0.0, 4097.0, 4097.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert box2d_overlap_pairs(a, b, "union")[0] == 1.0
        assert box2d_overlap_pairs(a, b, "a")[0] == 1.0


# --- iou3d_pairs --------------------------------------------------------------------------------------------


def test_iou3d_of_boxes_stacked_face_to_face_skips_the_bev_clip():
    """Only pairs with a positive vertical overlap are clipped. Two needles
    (h 1, w 1e-160, l 1e160, yaw 0.3, volume 1) stacked face to face (y spans [-1, 0] and [-2, -1]) have IoU 0 /
    (1 + 1 - 0) = 0, computed silently; their footprint corners (~1e160) would overflow when clipped."""
    a = np.array([[0.0, 0.0, 0.0, 1.0, 1e-160, 1e160, 0.3]])
    b = np.array([[0.0, -1.0, 0.0, 1.0, 1e-160, 1e160, 0.3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = iou3d_pairs(a, b)
    np.testing.assert_array_equal(out, [0.0])


# --- box2d_overlap_pairs ------------------------------------------------------------------------------------


def test_box2d_touching_boxes_of_infinite_extent_have_overlap_zero():
    """Boxes that only touch have overlap 0 even when the other side is infinite: intersection width 0 x height
    inf is not formed (it would be NaN, and NaN / area a)."""
    a = np.array([[0.0, 0.0, 1.0, np.inf], [0.0, 0.0, np.inf, 1.0]])
    b = np.array([[1.0, 0.0, 2.0, np.inf], [0.0, 1.0, np.inf, 2.0]])  # touch at x = 1, at y = 1
    with np.errstate(invalid="ignore"):  # the discarded product 0 * inf
        out = box2d_overlap_pairs(a, b, "a")
    np.testing.assert_array_equal(out, [0.0, 0.0])


def test_box2d_unknown_criterion_message():
    """The error names the allowed criteria and the bad one."""
    box = np.array([[0.0, 0.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match=r"^criterion must be 'union' or 'a', got 'b'$"):
        box2d_overlap_pairs(box, box, "b")
