"""Hand-computed checks of the remaining decode helpers (found by mutation testing, docs/testing.md):
``branch_depths`` with complementary depths, ``compensated_depths`` (reached otherwise only from
``monocd.engine.analysis``), ``keypoint_segments``, the 1e-3 px floor of ``_min_segment_height``, the edges of
``keypoint_group_visible``, ``heat_peaks`` at given indices, and the KITTI objects / lines of one image.

The depths are the paper's formulas written out below on a KITTI ``P2`` (float64):
keypoint depth (Eq. 13) ``z = fy H / (v_b - v_t) - tz``; complementary depth (Eq. 14, ``eq14``) at the
segment's midpoint row ``v_m = (v_b + v_t) / 2``: ``z = (fy (y_glo - H/2) + ty - v_m tz) / (v_m - cy)``; the
``z_glo`` form at the bottom row ``v_b`` and height ``y_glo``, the ``eq15`` form at the top row ``v_t`` and
height ``y_glo - H``. MonoFlex's groups: centre segment (8, 9); corners (0, 4), (2, 6); corners (1, 5), (3, 7).
"""

from __future__ import annotations

import math

import pytest
import torch

from monocd.data.kitti import KittiObject
from monocd.geometry import Calibration
from monocd.models.decode import (
    branch_depths,
    compensated_depths,
    heat_peaks,
    keypoint_group_visible,
    keypoint_segments,
    result_lines,
    to_kitti_objects,
)
from tests.models.helpers import KITTI_P2, eq14_by_hand

P2 = KITTI_P2.to(torch.float64)
FY, CY, TY, TZ = (float(P2[1, 1]), float(P2[1, 2]), float(P2[1, 3]), float(P2[2, 3]))
#: (bottom, top) keypoint rows of each group's segments
GROUPS = (((8, 9),), ((0, 4), (2, 6)), ((1, 5), (3, 7)))

# two objects: 10 keypoint rows (bottoms 0-3 and 8, tops 4-7 and 9), 3D height H, ground height y_glo
KP_V = [[238.0, 240.0, 242.0, 236.0, 185.0, 186.0, 187.0, 188.0, 239.0, 186.5],
        [207.0, 206.0, 208.0, 207.5, 178.0, 179.0, 178.5, 179.5, 207.5, 178.75]]
HEIGHT = [1.5, 1.6]
Y_GLO = [1.65, 1.5]


def keypoint_depth(vb: float, vt: float, h: float, yg: float) -> float:
    return FY * h / (vb - vt) - TZ


eq14 = eq14_by_hand


def z_glo(vb: float, vt: float, h: float, yg: float) -> float:
    return (FY * yg + TY - vb * TZ) / (vb - CY)


def eq15(vb: float, vt: float, h: float, yg: float) -> float:
    return (FY * (yg - h) + TY - vt * TZ) / (vt - CY)


def grouped(fn, kp_v: list[float], h: float, yg: float) -> list[float]:
    """The mean of ``fn`` over each group's segments."""
    return [sum(fn(kp_v[b], kp_v[t], h, yg) for b, t in pairs) / len(pairs) for pairs in GROUPS]


def clamp(z: float, lo: float, hi: float) -> float:
    return min(max(z, lo), hi)


def tensors():
    return (torch.tensor(KP_V, dtype=torch.float64), torch.tensor(HEIGHT, dtype=torch.float64),
            torch.tensor(Y_GLO, dtype=torch.float64), Calibration(P2))


def test_keypoint_segments_order_and_shape():
    """kills x_keypoint_segments__mutmut_11: segments ``[N, 5, 2]`` = (v_b, v_t) of (8, 9), (0, 4), (2, 6),
    (1, 5), (3, 7) for ``kp_v [N, 10]`` (stacking on dim +2 would give ``[N, 2, 5]``)."""
    kp_v = torch.arange(20.0).reshape(2, 10)  # row n holds 10 n + i at keypoint i
    expected = torch.tensor([[[8.0, 9.0], [0.0, 4.0], [2.0, 6.0], [1.0, 5.0], [3.0, 7.0]]])
    expected = torch.cat((expected, expected + 10))
    seg = keypoint_segments(kp_v)
    assert seg.shape == (2, 5, 2)
    assert torch.equal(seg, expected)


@pytest.mark.parametrize("form, fn", [("eq14", eq14), ("z_glo", z_glo), ("eq15", eq15)])
def test_compensated_depths_forms_by_hand(form, fn):
    """kills x_compensated_depths__mutmut_3 .. 13, 15 (every argument reaching ``grouped_depths``) and 14
    (the form passed on): the 3 grouped complementary depths of each form, unclamped."""
    kp_v, h, yg, calib = tensors()
    out = compensated_depths(kp_v, h, yg, calib, form)
    expected = torch.tensor([grouped(fn, KP_V[n], HEIGHT[n], Y_GLO[n]) for n in range(2)], dtype=torch.float64)
    assert out.shape == (2, 3)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=0)


def test_compensated_depths_default_form_is_eq14_unclamped():
    """kills x_compensated_depths__mutmut_1, 2: without ``form`` the depths are Eq. 14's; a ground height of
    -1 m (above the camera) gives negative depths, returned unclamped."""
    kp_v, h, _, calib = tensors()
    yg = torch.tensor([1.65, -1.0], dtype=torch.float64)
    expected = torch.tensor([grouped(eq14, KP_V[0], 1.5, 1.65), grouped(eq14, KP_V[1], 1.6, -1.0)],
                            dtype=torch.float64)
    assert (expected[1] < 0).all()
    torch.testing.assert_close(compensated_depths(kp_v, h, yg, calib), expected, rtol=1e-12, atol=0)


def test_branch_depths_with_complementary_depths_by_hand():
    """kills x_branch_depths__mutmut_1, 2 (default comp_form eq14), 16 .. 29 (the complementary part and
    its arguments): ``[N, 6]`` = 3 keypoint depths (Eq. 13), then 3 Eq. 14 depths, each clamped to
    ``depth_range`` (here (0.1, 35): object 1's keypoint and Eq. 14 depths, 38.7 .. 41.1 m, go to 35)."""
    kp_v, h, yg, calib = tensors()
    lo, hi = 0.1, 35.0
    out = branch_depths(kp_v, h, calib, y_ground=yg, depth_range=(lo, hi))
    expected = [[clamp(z, lo, hi) for z in grouped(keypoint_depth, KP_V[n], HEIGHT[n], Y_GLO[n])
                 + grouped(eq14, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    assert min(grouped(keypoint_depth, KP_V[1], 1.6, 1.5)) > hi  # the clamp applies
    assert out.shape == (2, 6)
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=0)
    # without a ground height: the 3 keypoint depths alone
    torch.testing.assert_close(branch_depths(kp_v, h, calib, y_ground=None, depth_range=(lo, hi)),
                               out[:, :3], rtol=0, atol=0)



def test_branch_depths_concatenates_on_the_last_dim_of_a_batch():
    """kills x_branch_depths__mutmut_35 (cat on dim +1, the same as -1 only for 2-D inputs): the decoder's
    ``[B, M, 10]`` rows give ``[B, M, 6]``, the hand-computed rows of the test above for B = 1."""
    kp_v, h, yg, calib = tensors()
    lo, hi = 0.1, 35.0
    out = branch_depths(kp_v[None], h[None], calib, y_ground=yg[None], depth_range=(lo, hi))
    expected = [[clamp(z, lo, hi) for z in grouped(keypoint_depth, KP_V[n], HEIGHT[n], Y_GLO[n])
                 + grouped(eq14, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    assert out.shape == (1, 2, 6)
    torch.testing.assert_close(out, torch.tensor([expected], dtype=torch.float64), rtol=1e-12, atol=0)

@pytest.mark.parametrize("form, fn", [("z_glo", z_glo), ("eq15", eq15)])
def test_branch_depths_passes_comp_form(form, fn):
    """kills x_branch_depths__mutmut_25, 30: ``comp_form`` reaches the complementary depths."""
    kp_v, h, yg, calib = tensors()
    out = branch_depths(kp_v, h, calib, y_ground=yg, comp_form=form)
    expected = [[clamp(z, 0.1, 100.0) for z in grouped(fn, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    torch.testing.assert_close(out[:, 3:], torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=0)


def test_min_segment_height_raises_only_segments_below_one_thousandth_px():
    """kills x__min_segment_height__mutmut_1: a 0.5 px segment keeps its height (z = fy H / 0.5 - tz), a
    0 px and a -2 px one are raised to 1e-3 px (z = fy H / 1e-3 - tz); depth range (0.1, 1e7)."""
    v = [100.0] * 10
    v[8], v[9] = 100.5, 100.0  # centre: 0.5 px
    v[0], v[4] = 100.0, 100.0  # corners 0/2: 0 px and 5 px
    v[2], v[6] = 105.0, 100.0
    v[1], v[5] = 98.0, 100.0  # corners 1/3: -2 px and 10 px
    v[3], v[7] = 110.0, 100.0
    H = 1.5
    z_small = FY * H / 1e-3 - TZ
    expected = [FY * H / 0.5 - TZ,
                (z_small + (FY * H / 5.0 - TZ)) / 2,
                (z_small + (FY * H / 10.0 - TZ)) / 2]
    out = branch_depths(torch.tensor([v], dtype=torch.float64), torch.tensor([H], dtype=torch.float64),
                        Calibration(P2), y_ground=None, depth_range=(0.1, 1e7))
    torch.testing.assert_close(out, torch.tensor([expected], dtype=torch.float64), rtol=1e-9, atol=0)


def _visible(points: list[tuple[float, float]], image_size: torch.Tensor, kp_dtype=torch.float32) -> torch.Tensor:
    """Visibility ``[N, 3]`` of rows whose centre bottom keypoint 8 is each point, its top 9 far off the image
    and every other keypoint at (3, 3), inside."""
    kp = torch.full((len(points), 10, 2), 3.0, dtype=kp_dtype)
    kp[:, 9] = -50.0
    kp[:, 8] = torch.tensor(points, dtype=kp_dtype)
    return keypoint_group_visible(kp, image_size)


def test_keypoint_group_visible_edges_are_inclusive():
    """kills x_keypoint_group_visible__mutmut_16 .. 25, 28: W = 8, H = 6, a segment is visible when one end
    lies in [0, 7] x [0, 5] (edges included); the centre segment (8, 9) has only keypoint 8 to go by."""
    points = [(0.0, 3.0), (0.5, 3.0), (7.0, 3.0), (3.0, 0.0), (3.0, 5.0),  # inside (on or near an edge)
              (-0.5, 3.0), (7.5, 3.0), (8.0, 3.0), (3.0, -0.5), (3.0, 5.5), (3.0, 6.0)]  # outside
    centre = [True] * 5 + [False] * 6
    out = _visible(points, torch.tensor([8, 6]))
    assert out.dtype == torch.bool and out.shape == (11, 3)
    assert out[:, 0].tolist() == centre
    assert out[:, 1:].all()


def test_keypoint_group_visible_needs_every_segment_of_a_group():
    """kills x_keypoint_group_visible__mutmut_28 (also): a corner group is visible only when both its
    segments have an end on the image: segment (2, 6) of group 1 entirely off the image hides group 1,
    segment (1, 5) half on it keeps group 2."""
    kp = torch.full((1, 10, 2), 3.0)
    kp[0, 2] = torch.tensor([-1.0, 3.0])
    kp[0, 6] = torch.tensor([3.0, 9.0])
    kp[0, 5] = torch.tensor([20.0, 3.0])
    assert keypoint_group_visible(kp, torch.tensor([[8, 6]])).tolist() == [[True, False, True]]


def test_keypoint_group_visible_bounds_in_the_keypoints_dtype():
    """kills x_keypoint_group_visible__mutmut_2, 6: W - 1 and H - 1 are computed in the keypoints' dtype.
    With a bfloat16 image size (512, 384), W - 1 = 511 and H - 1 = 383 are exact in float32 (but round to 512
    and 384 in bfloat16), so u = 511.5 and v = 383.5 are off the image, u = 511 and v = 383 on it."""
    size = torch.tensor([512.0, 384.0], dtype=torch.bfloat16)
    out = _visible([(511.5, 3.0), (3.0, 383.5), (511.0, 383.0)], size)
    assert out[:, 0].tolist() == [False, False, True]


def _heat_logits() -> torch.Tensor:
    """[1, 2, 2, 3] logits (C = 2, Ho = 2, Wo = 3): class c, pixel p holds 0.1 (6 c + p) - 0.5."""
    return (torch.arange(12.0) * 0.1 - 0.5).reshape(1, 2, 2, 3)


def _sigmoid_at(c: int, p: int) -> float:
    return 1 / (1 + math.exp(-(0.1 * (6 * c + p) - 0.5)))


@pytest.mark.parametrize("index_dtype", [torch.float32, torch.int32])
def test_heat_peaks_at_given_indices_clamps_pixels_and_classes(index_dtype):
    """kills x_heat_peaks__mutmut_13, 14, 16, 18, 20 .. 22, 24, 27, 31, 33, 35 .. 40: the flat pixels are
    clamped to [0, Ho Wo - 1] = [0, 5] and the classes to [0, C - 1] = [0, 1], both as int64 (float or int32
    inputs), and the heat read at class c, pixel p (sigmoid of 0.1 (6 c + p) - 0.5)."""
    indices = torch.tensor([[-1, 0, 1, 4, 5, 6, 100]], dtype=index_dtype)
    index_cls = torch.tensor([[1, -1, 0, 1, 2, 1, 0]], dtype=index_dtype)
    pix_exp = [0, 0, 1, 4, 5, 5, 5]
    cls_exp = [1, 0, 0, 1, 1, 1, 0]
    heat, cls, pix, peak = heat_peaks(_heat_logits(), 50, indices, index_cls)
    assert pix.dtype == torch.long and cls.dtype == torch.long
    assert pix.tolist() == [pix_exp] and cls.tolist() == [cls_exp]
    expected = torch.tensor([[_sigmoid_at(c, p) for c, p in zip(cls_exp, pix_exp)]])
    torch.testing.assert_close(heat, expected)
    # peak = (p mod Wo, p div Wo) output px
    assert peak.tolist() == [[[p % 3, p // 3] for p in pix_exp]]


def test_heat_peaks_at_given_indices_default_class_zero():
    """kills x_heat_peaks__mutmut_13, 14, 16, 18, 20 .. 22, 24, 37, 39 (without classes): class 0
    everywhere, pixels clamped to [0, 5]."""
    indices = torch.tensor([[5.0, -3.0, 0.0, 4.0, 7.0]])
    heat, cls, pix, _ = heat_peaks(_heat_logits(), 50, indices)
    assert pix.dtype == torch.long and pix.tolist() == [[5, 0, 0, 4, 5]]
    assert cls.tolist() == [[0] * 5]
    torch.testing.assert_close(heat, torch.tensor([[_sigmoid_at(0, p) for p in (5, 0, 0, 4, 5)]]))


def _decoded() -> dict[str, torch.Tensor]:
    """B = 2 images, K = 3 slots; image 0's valid slots 0 (score 0.25, Car) and 2 (score 0.75, Pedestrian),
    image 1's slots 0, 1 valid. Values exact in float32."""
    return {
        "valid": torch.tensor([[True, False, True], [True, True, False]]),
        "cls": torch.tensor([[0, 1, 1], [0, 0, 1]]),
        "score": torch.tensor([[0.25, 0.875, 0.75], [0.5, 0.625, 0.125]]),
        "alpha": torch.tensor([[0.5, 0.0, -1.25], [0.0, 0.0, 0.0]]),
        "box2d": torch.tensor([[[10.0, 20.0, 30.5, 40.0], [0.0, 0.0, 1.0, 1.0], [1.0, 2.0, 3.0, 4.0]],
                               [[5.0, 5.0, 6.0, 6.0], [7.0, 7.0, 8.0, 8.0], [0.0, 0.0, 1.0, 1.0]]]),
        "dims": torch.tensor([[[1.5, 1.625, 3.875], [1.0, 1.0, 1.0], [1.75, 0.625, 0.875]],
                              [[1.5, 1.5, 4.0], [1.5, 1.5, 4.0], [1.0, 1.0, 1.0]]]),
        "location": torch.tensor([[[1.0, 1.5, 20.0], [0.0, 0.0, 5.0], [-2.5, 1.75, 12.5]],
                                  [[0.0, 1.5, 10.0], [2.0, 1.5, 30.0], [0.0, 0.0, 5.0]]]),
        "ry": torch.tensor([[0.25, 0.0, -1.5], [0.0, 0.5, 0.0]]),
    }


def test_to_kitti_objects_in_decreasing_score_with_zero_truncation_and_occlusion():
    """kills x_to_kitti_objects__mutmut_22, 24, 27 (the order), 58, 59 (truncated 0.0, occluded 0): image 0's
    valid slots 2 (score 0.75) then 0 (0.25)."""
    objs = to_kitti_objects(_decoded(), 0, ("Car", "Pedestrian"))
    assert objs == [
        KittiObject(type="Pedestrian", truncated=0.0, occluded=0, alpha=-1.25, box2d=(1.0, 2.0, 3.0, 4.0),
                    dims=(1.75, 0.625, 0.875), location=(-2.5, 1.75, 12.5), ry=-1.5, score=0.75),
        KittiObject(type="Car", truncated=0.0, occluded=0, alpha=0.5, box2d=(10.0, 20.0, 30.5, 40.0),
                    dims=(1.5, 1.625, 3.875), location=(1.0, 1.5, 20.0), ry=0.25, score=0.25),
    ]


def test_result_lines_of_one_image():
    """kills x_result_lines__mutmut_4: the lines of image 0 only (its 2 valid objects, not image 1's), with
    the score as the 16th field."""
    lines = result_lines(_decoded(), 0, ("Car", "Pedestrian"))
    assert lines == [
        "Pedestrian 0.00 0 -1.25 1.00 2.00 3.00 4.00 1.75 0.62 0.88 -2.50 1.75 12.50 -1.50 0.7500",
        "Car 0.00 0 0.50 10.00 20.00 30.50 40.00 1.50 1.62 3.88 1.00 1.50 20.00 0.25 0.2500",
    ]
    assert result_lines(_decoded(), 1, ("Car",))[0].endswith(" 0.6250")
