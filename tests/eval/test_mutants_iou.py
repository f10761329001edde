"""Hand-computed cases aimed at the surviving mutants of monocd/eval/iou.py.

Several cases use float32 inputs: ``4097 * 4097 = 16785409`` needs 25 significant bits, one more than float32
has, so a product formed in float32 rounds it to 16785408; the module computes everything in float64.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from monocd.eval.iou import (
    _clip_half_plane,
    _ratio,
    bev_and_3d_iou_pairs,
    bev_corners_np,
    bev_intersection_pairs,
    bev_iou_pairs,
    box2d_overlap_pairs,
    convex_intersection_area,
    iou3d_pairs,
    polygon_area,
)

SQUARE = np.array([[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]])  # [0, 2] x [0, 2], counter-clockwise


# --- bev_corners_np ---------------------------------------------------------------------------------------


def test_bev_corners_of_a_single_box_and_of_a_batch():
    """kills x_bev_corners_np__mutmut_20/31: the +-l/2 and +-w/2 offsets are stacked on the last axis, so a
    single box ``[5]`` gives ``[4, 2]`` and a ``[2, 1, 5]`` batch ``[2, 1, 4, 2]``."""
    # (x, z, w, l, ry) = (1, 2, 2, 4, 0): x +- l/2 = -1, 3; z +- w/2 = 1, 3 -> corners 3, 2, 1, 0 of the box
    one = bev_corners_np(np.array([1.0, 2.0, 2.0, 4.0, 0.0]))
    np.testing.assert_array_equal(one, [[-1, 3], [-1, 1], [3, 1], [3, 3]])
    # a 2 x 2 square at the origin: corners at +-1
    batch = bev_corners_np(np.array([[[1.0, 2.0, 2.0, 4.0, 0.0]], [[0.0, 0.0, 2.0, 2.0, 0.0]]]))
    assert batch.shape == (2, 1, 4, 2)
    np.testing.assert_array_equal(batch[0, 0], one)
    np.testing.assert_array_equal(batch[1, 0], [[-1, 1], [-1, -1], [1, -1], [1, 1]])


def test_bev_corners_of_float32_boxes_are_float64():
    """kills x_bev_corners_np__mutmut_3/5: float32 boxes are converted first; at x = 2**24 float32 has a
    spacing of 2, so x + l/2 = 2**24 + 1 would round to 2**24 in float32."""
    box = np.array([[2.0**24, 0.0, 2.0, 2.0, 0.0]], dtype=np.float32)
    c = bev_corners_np(box)
    assert c.dtype == np.float64
    # x +- l/2 = 2**24 -+ 1 (both exact in float64), z +- w/2 = +-1
    np.testing.assert_array_equal(c[0, :, 0], [2.0**24 - 1, 2.0**24 - 1, 2.0**24 + 1, 2.0**24 + 1])
    np.testing.assert_array_equal(c[0, :, 1], [1, -1, -1, 1])


# --- polygon_area -------------------------------------------------------------------------------------------


def test_polygon_area_of_float32_vertices_is_computed_in_float64():
    """kills x_polygon_area__mutmut_3/5: the right triangle with legs 4097 has area 4097**2 / 2 =
    8392704.5; with the cross product formed in float32 it would be 16785408 / 2 = 8392704."""
    tri = np.array([[[0.0, 0.0], [4097.0, 0.0], [0.0, 4097.0]]], dtype=np.float32)
    area = polygon_area(tri)
    assert area.dtype == np.float64
    assert area[0] == 8392704.5


def test_polygon_area_ignores_the_vertices_after_count():
    """kills x_polygon_area__mutmut_17: only the ``count`` leading vertices are read; NaN padding after them
    must not reach the sum (with ``idx <= count`` the padding vertex enters as NaN * 0 = NaN)."""
    nan = [np.nan, np.nan]
    poly = np.array([
        [[0, 0], [2, 0], [2, 2], [0, 2], nan],  # 2 x 2 square: 4
        [[0, 0], [2, 0], [0, 2], nan, nan],  # right triangle with legs 2: 2 * 2 / 2 = 2
    ])
    np.testing.assert_array_equal(polygon_area(poly, np.array([4, 3])), [4.0, 2.0])


# --- _clip_half_plane ---------------------------------------------------------------------------------------


def test_clip_line_through_two_vertices_keeps_each_once():
    """kills x__clip_half_plane__mutmut_54/56/59/61: the square [0, 2]^2 clipped to x + y <= 2 (the line
    from (2, 0) towards (0, 2)) is the triangle (0, 0), (2, 0), (0, 2) with 3 vertices. The two corners on
    the line are kept as vertices; an edge touching the line at one end is not a crossing (a crossing there
    would emit the same corner a second time: 4 vertices)."""
    # signed distances 2 (2 - x - y): (0,0) 4, (2,0) 0, (2,2) -4, (0,2) 0
    out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[2.0, 0.0]]), np.array([[-2.0, 2.0]]))
    np.testing.assert_array_equal(count, [3])
    np.testing.assert_array_equal(out, [[[0, 0], [2, 0], [0, 2]]])


def test_clip_output_is_as_wide_as_the_largest_polygon():
    """kills x__clip_half_plane__mutmut_128/130: the output has max(largest count, 1) vertex slots: one for
    a square clipped away entirely (y >= 3), and an empty batch (P = 0) works (``max(initial=0)``)."""
    # y >= 3 (left of the line through (0, 3) with direction (1, 0)): d = y - 3 < 0 for every corner
    out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[0.0, 3.0]]), np.array([[1.0, 0.0]]))
    np.testing.assert_array_equal(count, [0])
    assert out.shape == (1, 1, 2)
    np.testing.assert_array_equal(out, [[[0, 0]]])
    out, count = _clip_half_plane(np.zeros((0, 4, 2)), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)))
    assert out.shape == (0, 1, 2)
    assert count.shape == (0,)


def test_clip_with_an_infinite_direction_gives_nan_crossings_silently():
    """kills x__clip_half_plane__mutmut_64/66: the crossing parameter t = d / (d - d_next) is inf / inf when
    the signed distances are infinite; the helper returns NaN crossing points without a RuntimeWarning."""
    # line y = 1 with direction (inf, 0): d = inf * (y - 1) = -inf, -inf, inf, inf for the 4 corners;
    # (2, 2) and (0, 2) are kept, edges 1 -> 2 and 3 -> 0 cross with t = nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out, count = _clip_half_plane(SQUARE, np.array([4]), np.array([[0.0, 1.0]]), np.array([[np.inf, 0.0]]))
    np.testing.assert_array_equal(count, [4])
    np.testing.assert_array_equal(out, [[[np.nan, np.nan], [2, 2], [0, 2], [np.nan, np.nan]]])


# --- convex_intersection_area -------------------------------------------------------------------------------


def test_convex_intersection_of_an_empty_batch_is_empty():
    """kills x_convex_intersection_area__mutmut_15/16: P = 0 pairs give a float64 array of shape (0,)."""
    out = convex_intersection_area(np.zeros((0, 4, 2)), np.zeros((0, 4, 2)))
    assert out.shape == (0,)
    assert out.dtype == np.float64


def test_convex_intersection_with_a_degenerate_b_is_zero_without_warnings():
    """kills x_convex_intersection_area__mutmut_37: B collapsed to the segment y = 1 (orientation 0) gives
    area 0, and the clip directions are multiplied by that orientation, never divided (no 0 / 0)."""
    seg = np.array([[[0.0, 1.0], [2.0, 1.0], [2.0, 1.0], [0.0, 1.0]]])  # zero-width rectangle
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = convex_intersection_area(SQUARE, seg)
    np.testing.assert_array_equal(out, [0.0])


def test_convex_intersection_offsets_a_float32_b_in_float64():
    """kills x_convex_intersection_area__mutmut_8/10: B's vertices are taken relative to its first vertex
    in float64. B = [0.5, 2**24] x [0.5, 2**24] (float32-exact); in float32, 2**24 - 0.5 would round to 2**24,
    moving B's right edge out by 0.5."""
    b = np.array([[[0.5, 0.5], [2.0**24, 0.5], [2.0**24, 2.0**24], [0.5, 2.0**24]]], dtype=np.float32)
    # A = [2**24 - 1, 2**24 + 1] x [1, 2] sticks out of B's right edge x = 2**24: A & B = [2**24 - 1, 2**24] x
    # [1, 2], area 1 x 1 = 1 (1.5 x 1 with the edge at 2**24 + 0.5)
    a = np.array([[[2.0**24 - 1, 1.0], [2.0**24 + 1, 1.0], [2.0**24 + 1, 2.0], [2.0**24 - 1, 2.0]]])
    np.testing.assert_array_equal(convex_intersection_area(a, b), [1.0])


def test_convex_intersection_rounds_a_longdouble_a_to_float64_first():
    """kills x_convex_intersection_area__mutmut_3/5: inputs are float64 ("everything is float64"): a wider
    A is rounded on entry, not after its offset from B is taken. float64's spacing at 2**53 is 2, so
    2**53 + 0.5 -> 2**53 and 2**53 + 1.5 -> 2**53 + 2: A = [2**53 + 0.5, 2**53 + 1.5] x [1, 2] becomes
    [2**53, 2**53 + 2] x [1, 2], inside B = [2**53, 2**53 + 8] x [0, 8]: area 2 x 1 = 2 (1 if offset first)."""
    big = np.longdouble(2**53)
    x0, x1 = big + np.longdouble(0.5), big + np.longdouble(1.5)
    a = np.array([[[x0, 1], [x1, 1], [x1, 2], [x0, 2]]], dtype=np.longdouble)
    b = np.array([[[2.0**53, 0.0], [2.0**53 + 8, 0.0], [2.0**53 + 8, 8.0], [2.0**53, 8.0]]])
    out = convex_intersection_area(a, b)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [2.0])


# --- bev_intersection_pairs ---------------------------------------------------------------------------------


def test_bev_intersection_offsets_a_float32_a_in_float64():
    """kills x_bev_intersection_pairs__mutmut_7/9: a's centre is taken relative to b's in float64. a =
    (3, 0, w 4, l 4) spans x in [1, 5], z in [-2, 2]; b = (2**-24, 0, 2, 2) spans x in [2**-24 - 1, 2**-24 + 1],
    z in [-1, 1]: overlap 2**-24 x 2 = 2**-23. In float32, 3 - 2**-24 rounds to 3 (spacing 2**-22), which
    would make the boxes only touch (area 0)."""
    a = np.array([[3.0, 0.0, 4.0, 4.0, 0.0]], dtype=np.float32)
    b = np.array([[2.0**-24, 0.0, 2.0, 2.0, 0.0]])
    assert bev_intersection_pairs(a, b)[0] == 2.0**-23  # exact: every coordinate is a dyadic fraction


def test_bev_intersection_keeps_thin_corner_overlaps():
    """kills x_bev_intersection_pairs__mutmut_57/59 and 19/21: the bounding-circle pre-test must not drop a
    real overlap. Two 3 x 3 squares overlapping by e x e at a corner have centres sqrt(2) (3 - e) apart,
    only sqrt(2) e inside the sum of their radii 3 sqrt(2) / 2 + 3 sqrt(2) / 2.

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
    """kills x_bev_intersection_pairs__mutmut_29/38/60/61: pairs whose bounding circles (radius half the
    diagonal, 1e-9 tolerance) are apart are not clipped. Two 1e200 squares 2e200 apart (radius sum sqrt(2)
    1e200 = 1.41e200) have intersection 0, computed silently; clipping them would overflow (1e200**2)."""
    a = np.array([[0.0, 0.0, 1e200, 1e200, 0.0]])
    b = np.array([[2e200, 0.0, 1e200, 1e200, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = bev_intersection_pairs(a, b)
    np.testing.assert_array_equal(out, [0.0])


# --- _ratio -------------------------------------------------------------------------------------------------


def test_ratio_is_zero_for_a_non_positive_union_and_silent_on_inf():
    """kills x__ratio__mutmut_15 (union 0 must give 0, not inter / 1) and x__ratio__mutmut_2/4 (inf / inf is
    NaN without a RuntimeWarning)."""
    inter = np.array([1.0, 2.0, 1.0, 0.0, np.inf])
    union = np.array([4.0, 0.0, 0.0, -1.0, np.inf])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = _ratio(inter, union)
    # 1 / 4; union 0 -> 0 (twice); union < 0 -> 0; inf / inf -> nan
    np.testing.assert_array_equal(out, [0.25, 0.0, 0.0, 0.0, np.nan])


# --- IoUs of float32 boxes (areas formed in float64) -----------------------------------------------------


def test_bev_iou_of_a_float32_box_with_itself_is_one():
    """kills x_bev_iou_pairs__mutmut_7/9/19/21: a 4097 x 4097 box against itself has intersection = union
    = 16785409 and IoU 1 with either side in float32 (the float32 area 16785408 would give 1 + 6e-8)."""
    box = np.array([[0.0, 0.0, 4097.0, 4097.0, 0.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert bev_iou_pairs(a, b)[0] == 1.0


def test_iou3d_of_a_float32_box_with_itself_is_one():
    """kills x_iou3d_pairs__mutmut_7/9/19/21 and x_bev_and_3d_iou_pairs__mutmut_7/9/19/21: a box of h 1,
    w 4097, l 4097 against itself has volume 16785409 on both sides of the ratio: BEV and 3D IoU 1 with
    either side in float32 (the float32 volume / area 16785408 would give 1 + 6e-8)."""
    box = np.array([[0.0, 1.0, 0.0, 1.0, 4097.0, 4097.0, 0.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert iou3d_pairs(a, b)[0] == 1.0
        bev, i3 = bev_and_3d_iou_pairs(a, b)
        assert (bev[0], i3[0]) == (1.0, 1.0)


def test_box2d_overlap_of_a_float32_box_with_itself_is_one():
    """kills x_box2d_overlap_pairs__mutmut_9/11/21/23: the 4097 x 4097 image box against itself: IoU and
    intersection / area of a are 16785409 / 16785409 = 1 with either side in float32."""
    box = np.array([[0.0, 0.0, 4097.0, 4097.0]])
    for a, b in ((box.astype(np.float32), box), (box, box.astype(np.float32))):
        assert box2d_overlap_pairs(a, b, "union")[0] == 1.0
        assert box2d_overlap_pairs(a, b, "a")[0] == 1.0


# --- iou3d_pairs --------------------------------------------------------------------------------------------


def test_iou3d_of_boxes_stacked_face_to_face_skips_the_bev_clip():
    """kills x_iou3d_pairs__mutmut_51: only pairs with a positive vertical overlap are clipped. Two needles
    (h 1, w 1e-160, l 1e160, yaw 0.3, volume 1) stacked face to face (y spans [-1, 0] and [-2, -1]) have
    IoU 0 / (1 + 1 - 0) = 0, computed silently; their footprint corners (~1e160) would overflow when clipped."""
    a = np.array([[0.0, 0.0, 0.0, 1.0, 1e-160, 1e160, 0.3]])
    b = np.array([[0.0, -1.0, 0.0, 1.0, 1e-160, 1e160, 0.3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = iou3d_pairs(a, b)
    np.testing.assert_array_equal(out, [0.0])


# --- box2d_overlap_pairs ------------------------------------------------------------------------------------


def test_box2d_touching_boxes_of_infinite_extent_have_overlap_zero():
    """kills x_box2d_overlap_pairs__mutmut_63/65: boxes that only touch have overlap 0 even when the other
    side is infinite: intersection width 0 x height inf is not formed (it would be NaN, and NaN / area a)."""
    a = np.array([[0.0, 0.0, 1.0, np.inf], [0.0, 0.0, np.inf, 1.0]])
    b = np.array([[1.0, 0.0, 2.0, np.inf], [0.0, 1.0, np.inf, 2.0]])  # touch at x = 1, at y = 1
    with np.errstate(invalid="ignore"):  # the discarded product 0 * inf
        out = box2d_overlap_pairs(a, b, "a")
    np.testing.assert_array_equal(out, [0.0, 0.0])


def test_box2d_unknown_criterion_message():
    """kills x_box2d_overlap_pairs__mutmut_101: the error names the allowed criteria and the bad one."""
    box = np.array([[0.0, 0.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match=r"^criterion must be 'union' or 'a', got 'b'$"):
        box2d_overlap_pairs(box, box, "b")
