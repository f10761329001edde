"""The complementary branch as a component (monocd.models.complementary): each form and the merge against
the paper's formulas computed by hand, one-segment hosts, the loss terms."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.geometry import Calibration
from monocd.models.complementary import (
    ComplementaryBranch,
    HostObjects,
    compensated_depth_loss,
    complementary_depths_for,
    ground_height,
    merge_depths,
    out_to_img,
)
from tests.models.helpers import KITTI_P2

_P = KITTI_P2.double()
FY, CY, TY, TZ = float(_P[1, 1]), float(_P[1, 2]), float(_P[1, 3]), float(_P[2, 3])


def _objects(seg_v, groups, height=1.5):
    seg_v = torch.tensor(seg_v, dtype=torch.float64)[None]  # [1, S, 2]
    n = seg_v.shape[:-2]
    return HostObjects(depths=torch.ones(*n, 1, dtype=torch.float64), log_sigmas=torch.zeros(*n, 1, dtype=torch.float64),
                       height=torch.full(n, height, dtype=torch.float64), seg_v=seg_v, groups=groups,
                       ground_uv=torch.zeros(*n, 2, dtype=torch.float64))


def _z(y, v):  # paper Eq. 10 inverted by hand: v = (fy y + cy z + ty) / (z + tz)
    return (FY * y + TY - v * TZ) / (v - CY)


@pytest.mark.parametrize("form", ["eq14", "z_glo", "eq15"])
def test_forms_match_the_hand_formulas(form):
    calib = Calibration(KITTI_P2.double())
    segs = [(260.0, 200.0), (250.0, 195.0), (262.0, 204.0)]
    obj = _objects(segs, ((0,), (1, 2)), height=1.5)
    y = torch.tensor([1.7], dtype=torch.float64)
    z = complementary_depths_for(obj, y, calib, form, depth_range=None)
    assert z.shape == (1, 2)

    def one(vb, vt):
        if form == "eq14":
            return _z(1.7 - 1.5 / 2, (vb + vt) / 2)
        if form == "z_glo":
            return _z(1.7, vb)
        return _z(1.7 - 1.5, vt)

    expected = [one(*segs[0]), (one(*segs[1]) + one(*segs[2])) / 2]
    torch.testing.assert_close(z[0], torch.tensor(expected, dtype=torch.float64))


def test_one_segment_host_gives_eq14_at_the_centre_row():
    # a host without keypoints: S = 1, bottom = top = the projected 3D-centre row -> one depth
    calib = Calibration(KITTI_P2.double())
    obj = _objects([(230.0, 230.0)], ((0,),), height=1.6)
    z = complementary_depths_for(obj, torch.tensor([1.65], dtype=torch.float64), calib)
    assert z.shape == (1, 1)
    assert float(z[0, 0]) == pytest.approx(_z(1.65 - 0.8, 230.0), rel=1e-12)


def test_clamp_and_detach():
    calib = Calibration(KITTI_P2.double())
    obj = _objects([(CY, CY)], ((0,),))  # the principal row: division by zero -> far end
    z = complementary_depths_for(obj, torch.tensor([1.65], dtype=torch.float64), calib, depth_range=(0.1, 60.0))
    assert float(z) == 60.0
    seg = torch.tensor([[[250.0, 200.0]]], requires_grad=True)
    h = torch.tensor([1.5], requires_grad=True)
    obj = HostObjects(depths=h[:, None], log_sigmas=h[:, None], height=h, seg_v=seg, groups=((0,),),
                      ground_uv=seg[:, 0])
    z = complementary_depths_for(obj, torch.tensor([1.65]), Calibration(KITTI_P2), detach_inputs=True)
    assert not z.requires_grad


def test_merge_is_paper_eq2_by_hand():
    d = torch.tensor([[10.0, 12.0]])
    u = torch.log(torch.tensor([[1.0, 2.0]]))
    dc, uc = torch.tensor([[11.0]]), torch.log(torch.tensor([[0.5]]))
    z, sigma, depths, sigmas = merge_depths(d, u, dc, uc)
    w = torch.tensor([1 / 1.0, 1 / 2.0, 1 / 0.5])
    w = w / w.sum()
    assert float(z) == pytest.approx(float((w * torch.tensor([10.0, 12.0, 11.0])).sum()), rel=1e-6)
    assert float(sigma) == pytest.approx(float((w * torch.tensor([1.0, 2.0, 0.5])).sum()), rel=1e-6)
    assert depths.shape == (1, 3) and sigmas.shape == (1, 3)
    z_host, *_ = merge_depths(d, u)
    assert float(z_host) == pytest.approx((10 / 1 + 12 / 2) / (1 + 0.5), rel=1e-6)


def test_ground_height_on_a_flat_plane_and_out_to_img():
    calib = Calibration(KITTI_P2[None, None].double())
    plane = torch.tensor([[0.0, -1.0, 0.0, 1.65]], dtype=torch.float64)
    uv = torch.tensor([[[600.0, 250.0], [600.0, 100.0]]], dtype=torch.float64)  # second: above the horizon
    y = ground_height(plane, calib, uv, (-2.14, 4.09))
    assert float(y[0, 0]) == pytest.approx(1.65, abs=1e-9)
    assert -2.14 <= float(y[0, 1]) <= 4.09
    p = torch.tensor([[10.0, 20.0]])
    torch.testing.assert_close(out_to_img(p, torch.tensor([[19.0, 4.0]]), 4), torch.tensor([[21.0, 76.0]]))


@pytest.mark.parametrize("sum_invalid", [False, True])
def test_compensated_depth_loss_by_hand(sum_invalid):
    z = torch.tensor([[[10.0, 20.0, 30.0]]])
    u = torch.tensor([[[0.0, 0.5, -0.5]]])
    gt = torch.tensor([[12.0]])
    ok = torch.tensor([[[True, False, False]]])
    bad = torch.tensor([[[False, True, True]]])
    n_ok, n_bad = torch.tensor(1.0), torch.tensor(2.0)
    got = compensated_depth_loss(z, u, gt, group_valid=ok, group_invalid=bad, n_valid=n_ok, n_invalid=n_bad,
                                 weight=0.1, sum_invalid=sum_invalid)
    good = abs(10 - 12) * math.exp(0) + 0
    invalid = abs(20 - 12) * math.exp(-0.5) + abs(30 - 12) * math.exp(0.5)
    expected = 0.1 * (good / 1 + (invalid if sum_invalid else invalid / 2))
    assert float(got) == pytest.approx(expected, rel=1e-6)


def test_branch_with_own_stems_and_one_depth():
    branch = ComplementaryBranch(16, 8, "released", own_stems=True, num_depths=1).eval()
    out = branch(torch.randn(2, 16, 6, 10))
    assert out["comp_log_sigma"].shape == (2, 1, 6, 10)
    assert out["horizon"].shape == (2, 1, 6, 10)


@pytest.mark.parametrize("sum_invalid", [False, True])
def test_compensated_depth_loss_gradients_by_hand(sum_invalid):
    """Spec §5.8, weight w = 0.1: d/dz = w sign(z - z*) e^-u / n_valid on a valid group, exactly 0 on an
    invalid one (z_comp.detach()); d/du = w (1 - |z - z*| e^-u) / n_valid, resp. -w |z - z*| e^-u / n_invalid
    (the release's sum: no / n_invalid)."""
    z = torch.tensor([[[12.0, 9.0, 30.0]]], dtype=torch.float64, requires_grad=True)  # [1, 1, 3]
    u = torch.tensor([[[0.5, -0.3, 0.1]]], dtype=torch.float64, requires_grad=True)
    gt = torch.tensor([[10.0]], dtype=torch.float64)
    valid = torch.tensor([[[True, True, False]]])
    n_ok, n_bad = torch.tensor(2.0, dtype=torch.float64), torch.tensor(3.0, dtype=torch.float64)
    loss = compensated_depth_loss(z, u, gt, group_valid=valid, group_invalid=~valid, n_valid=n_ok, n_invalid=n_bad,
                                  weight=0.1, sum_invalid=sum_invalid)
    loss.backward()
    e = [math.exp(-0.5), math.exp(0.3), math.exp(-0.1)]
    div = 1.0 if sum_invalid else 3.0
    assert float(loss.detach()) == pytest.approx(0.1 * ((2 * e[0] + 0.5 + 1 * e[1] - 0.3) / 2 + 20 * e[2] / div),
                                                 rel=1e-12)
    assert z.grad[0, 0].tolist() == pytest.approx([0.1 * e[0] / 2, -0.1 * e[1] / 2, 0.0], rel=1e-12)
    assert float(z.grad[0, 0, 2]) == 0.0
    assert u.grad[0, 0].tolist() == pytest.approx([0.1 * (1 - 2 * e[0]) / 2, 0.1 * (1 - 1 * e[1]) / 2,
                                                   -0.1 * 20 * e[2] / div], rel=1e-12)


def test_detached_inputs_pass_no_gradient_but_the_sigma_still_learns():
    """``detach_inputs`` (``model.comp_gradient=false``): the complementary depth is a constant to the
    segment rows and the height (their gradient stays None), and the loss still trains the sigma."""
    seg = torch.tensor([[[250.0, 200.0]]], dtype=torch.float64, requires_grad=True)
    h = torch.tensor([1.5], dtype=torch.float64, requires_grad=True)
    obj = HostObjects(depths=h[:, None], log_sigmas=h[:, None], height=h, seg_v=seg, groups=((0,),),
                      ground_uv=seg[:, 0])
    calib = Calibration(KITTI_P2.double())
    z = complementary_depths_for(obj, torch.tensor([1.65], dtype=torch.float64), calib, detach_inputs=True)
    u = torch.zeros(1, 1, dtype=torch.float64, requires_grad=True)
    one = torch.tensor(1.0, dtype=torch.float64)
    loss = compensated_depth_loss(z[:, None], u[:, None], torch.tensor([[5.0]], dtype=torch.float64),
                                  group_valid=torch.tensor([[[True]]]), group_invalid=torch.tensor([[[False]]]),
                                  n_valid=one, n_invalid=one, weight=0.1)
    loss.backward()
    assert seg.grad is None and h.grad is None
    assert float(u.grad[0, 0]) == pytest.approx(0.1 * (1 - abs(float(z[0, 0]) - 5.0)), rel=1e-12)
