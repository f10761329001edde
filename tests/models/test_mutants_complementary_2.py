"""More details of :mod:`monocd.models.complementary` found by mutation testing (docs/testing.md), after
``test_mutants_complementary.py``: ``clamp_depth``'s NaN / inf ends (also on open-ended ranges), the fixed and
given planes of ``ground_planes`` (dtype, ``[B, 2]`` line layout, error message), ``grouped_depths``' default
form and error message, the gradient ``complementary_depths_for`` keeps by default, and ``merge_depths``'
error message.

The depths are the paper's formulas written out below on a KITTI ``P2`` (float64): Eq. 14 at the segment's
midpoint row ``v_m = (v_b + v_t) / 2``, ``z = (fy (y_glo - H/2) + ty - v_m tz) / (v_m - cy)``; the horizon of a
plane ``(a, b, c, d)`` is ``k = a fy / (fx F)``, ``b_h = c fy / F + cy - k cx`` with ``F = -b``.
"""

from __future__ import annotations

import math

import pytest
import torch

from monocd.geometry import Calibration
from monocd.models.complementary import (
    HostObjects,
    clamp_depth,
    complementary_depths_for,
    ground_height,
    ground_planes,
    grouped_depths,
    merge_depths,
)
from tests.models.helpers import KITTI_P2, eq14_by_hand

P2 = KITTI_P2.to(torch.float64)
FX, CX = float(P2[0, 0]), float(P2[0, 2])
FY, CY, TY, TZ = float(P2[1, 1]), float(P2[1, 2]), float(P2[1, 3]), float(P2[2, 3])


# ------------------------------------------------------------------------------------------------------------
# clamp_depth
# ------------------------------------------------------------------------------------------------------------
def test_clamp_depth_sends_nan_and_inf_to_the_range_ends() -> None:
    """kills x_clamp_depth__mutmut_7 and 11 (NaN -> 0 -> ``lo`` instead of ``hi``): on (0.1, 100),
    ``[nan, inf, -inf, 5, 0.01, 200] -> [hi, hi, lo, 5, lo, hi]``."""
    z = torch.tensor([math.nan, math.inf, -math.inf, 5.0, 0.01, 200.0], dtype=torch.float64)
    assert clamp_depth(z, (0.1, 100.0)).tolist() == [100.0, 100.0, 0.1, 5.0, 0.1, 100.0]


def test_clamp_depth_keeps_infinity_on_an_open_ended_range() -> None:
    """kills x_clamp_depth__mutmut_8, 9, 12, 13: with an infinite end, +inf (and NaN) go to ``hi = inf`` and
    -inf to ``lo = -inf``, not to the dtype's largest finite value (1.8e308 in float64) that ``nan_to_num``
    gives without ``posinf`` / ``neginf``; finite depths pass unchanged."""
    z = torch.tensor([math.nan, math.inf, -math.inf, 5.0], dtype=torch.float64)
    assert clamp_depth(z, (0.1, math.inf)).tolist() == [math.inf, math.inf, 0.1, 5.0]
    assert clamp_depth(z, (-math.inf, 100.0)).tolist() == [100.0, 100.0, -math.inf, 5.0]


# ------------------------------------------------------------------------------------------------------------
# ground_planes: fixed and given planes
# ------------------------------------------------------------------------------------------------------------
def planes_of(y_source: str, plane: torch.Tensor | None, B: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    return ground_planes({}, Calibration(P2[None]), pad=torch.zeros(B, 2), image_size=torch.tensor([[1242, 375]] * B),
                         down_ratio=4, camera_height=1.65, y_source=y_source, plane=plane)


def test_fixed_plane_is_in_the_calibration_dtype() -> None:
    """kills x_ground_planes__mutmut_61 (``flat_plane`` in the default float32), also 85 and 87 (the line as
    ``[2, B]``): the fixed plane is exactly the float64 ``(0, -1, 0, 1.65)`` for every image, and its horizon
    is ``k = 0``, ``b_h = cy``."""
    line, plane = planes_of("fixed", None)
    assert plane.dtype == torch.float64 and line.dtype == torch.float64
    assert plane.tolist() == [[0.0, -1.0, 0.0, 1.65]] * 2
    torch.testing.assert_close(line, torch.tensor([[0.0, CY]] * 2, dtype=torch.float64), rtol=0, atol=1e-12)


def test_given_planes_give_one_line_row_per_image() -> None:
    """kills x_ground_planes__mutmut_85 and 87 (the line stacked as ``[2, B]``): two different planes give the
    rows ``(k_i, b_h_i)`` with ``k = a fy / (fx F)``, ``b_h = c fy / F + cy - k cx``, ``F = -b``; the given
    float32 planes come back in P's float64."""
    given = torch.tensor([[0.02, -0.99, 0.03, 1.6], [-0.01, -0.98, -0.05, 1.7]])
    line, plane = planes_of("plane", given)
    assert plane.dtype == torch.float64
    torch.testing.assert_close(plane, given.double(), rtol=0, atol=0)
    expected = []
    for a, b, c, _ in given.double().tolist():
        F = -b
        k = a * FY / (FX * F)
        expected.append([k, c * FY / F + CY - k * CX])
    assert line.shape == (2, 2)
    torch.testing.assert_close(line, torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=1e-9)


def test_plane_source_without_a_plane_says_what_it_needs() -> None:
    """kills x_ground_planes__mutmut_68, 69, 70, 71 (the error message)."""
    with pytest.raises(ValueError, match=r"^y_source='plane' needs a ground plane \[B, 4\]$"):
        planes_of("plane", None)


# ------------------------------------------------------------------------------------------------------------
# grouped_depths, complementary_depths_for, merge_depths
# ------------------------------------------------------------------------------------------------------------
SEGS = [(260.0, 200.0), (250.0, 195.0), (262.0, 204.0)]


def test_grouped_depths_default_to_eq14() -> None:
    """kills x_grouped_depths__mutmut_1 and 2 (a default ``form`` that is not a form): without ``form`` the
    groups ``(0,), (1, 2)`` are Eq. 14 of segment 0 and the mean of Eq. 14 of segments 1 and 2."""
    seg_v = torch.tensor([SEGS], dtype=torch.float64)  # [1, 3, 2]
    z = grouped_depths(seg_v, torch.tensor([1.5], dtype=torch.float64), ((0,), (1, 2)),
                       torch.tensor([1.7], dtype=torch.float64), Calibration(P2))
    expected = [eq14_by_hand(*SEGS[0], 1.5, 1.7),
                (eq14_by_hand(*SEGS[1], 1.5, 1.7) + eq14_by_hand(*SEGS[2], 1.5, 1.7)) / 2]
    assert z[0].tolist() == pytest.approx(expected, rel=1e-12)


def test_grouped_depths_unknown_form_names_the_choices() -> None:
    """kills x_grouped_depths__mutmut_4 (the error message)."""
    with pytest.raises(ValueError, match=r"^comp_form must be one of \('eq14', 'z_glo', 'eq15'\), got 'x'$"):
        grouped_depths(torch.zeros(1, 1, 2), torch.ones(1), ((0,),), torch.ones(1), Calibration(P2), form="x")


def test_complementary_depths_keep_their_gradient_by_default() -> None:
    """kills x_complementary_depths_for__mutmut_3 (``detach_inputs`` on by default): Eq. 14's derivatives,
    ``dz/dH = -fy / 2 / (v_m - cy)`` and ``dz/dv_b = dz/dv_t = -(fy (y - H/2) + ty - cy tz) / (v_m - cy)^2 / 2``,
    reach ``height`` and ``seg_v`` (the depth is inside the default range, so the clamp passes them)."""
    v_b, v_t, H, y = 250.0, 200.0, 1.5, 1.65
    seg = torch.tensor([[[v_b, v_t]]], dtype=torch.float64, requires_grad=True)
    h = torch.tensor([H], dtype=torch.float64, requires_grad=True)
    obj = HostObjects(depths=torch.ones(1, 1, dtype=torch.float64), log_sigmas=torch.zeros(1, 1, dtype=torch.float64),
                      height=h, seg_v=seg, groups=((0,),), ground_uv=torch.zeros(1, 2, dtype=torch.float64))
    z = complementary_depths_for(obj, torch.tensor([y], dtype=torch.float64), Calibration(P2))
    assert float(z.detach()[0, 0]) == pytest.approx(eq14_by_hand(v_b, v_t, H, y), rel=1e-12)
    z.sum().backward()
    v_m = (v_b + v_t) / 2
    dz_dv = -(FY * (y - H / 2) + TY - CY * TZ) / (v_m - CY) ** 2 / 2
    assert float(h.grad[0]) == pytest.approx(-FY / 2 / (v_m - CY), rel=1e-10)
    assert seg.grad[0, 0].tolist() == pytest.approx([dz_dv, dz_dv], rel=1e-10)


def test_merge_without_comp_sigmas_says_what_it_needs() -> None:
    """kills x_merge_depths__mutmut_4, 5, 6 (the error message)."""
    with pytest.raises(ValueError, match=r"^merge_depths: comp_depths need comp_log_sigmas$"):
        merge_depths(torch.ones(1, 2), torch.zeros(1, 2), torch.ones(1, 1))


def test_ground_heights_keep_infinity_on_an_open_ended_range():
    """kills ground_height__mutmut_14 / 15 / 18 / 19 (posinf / neginf None or dropped: +-inf becomes
    +-float max). On the 45-degree plane -y + z + d = 0 the ray through row v = cy + fy has direction (., 1, 1) (dy = (v - cy) / fy = 1
    exactly), parallel to the plane (n . dir = -1 + 1 = 0), so Eq. 12's t = -(n . o + d) / 0 is -inf for
    d = 1.65 and +inf for d = -1.65, and so is y. These go to the range's far ends:
    (-2.14, 4.09) on the default range, +-inf themselves on (-inf, inf)."""
    P = KITTI_P2[None].to(torch.float64)
    calib = Calibration(P[:, None])
    cy, fy = float(P[0, 1, 2]), float(P[0, 1, 1])
    uv = torch.tensor([[[600.0, cy + fy]]], dtype=torch.float64)
    planes = torch.tensor([[0.0, -1.0, 1.0, 1.65], [0.0, -1.0, 1.0, -1.65]], dtype=torch.float64)
    open_range = (-math.inf, math.inf)
    for plane, end, default_end in ((planes[:1], -math.inf, -2.14), (planes[1:], math.inf, 4.09)):
        assert ground_height(plane, calib, uv, y_range=open_range).item() == end
        assert ground_height(plane, calib, uv).item() == default_end
