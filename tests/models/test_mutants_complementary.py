"""Details of :mod:`monocd.models.complementary` that the other tests leave open (found by mutation testing,
docs/testing.md): the horizon fit options of ``ground_planes``, the NaN / inf ends and the depth mask of
``local_ground_height``, and the default of ``compensated_depth_loss``. Each check is a formula written out
below (or, for the RANSAC seed and the release fit, the same call with the option spelled out).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor

from monocd.geometry import Calibration
from monocd.models.complementary import (
    HostObjects,
    compensated_depth_loss,
    ground_planes,
    local_ground_height,
)

P2 = torch.tensor([[[20.0, 0.0, 10.0, 0.5], [0.0, 21.0, 6.0, -0.1], [0.0, 0.0, 1.0, 0.01]]], dtype=torch.float64)
PAD = torch.tensor([[2.0, 3.0]])
IMAGE_SIZE = torch.tensor([[20, 12]])
HO, WO = 5, 6


def planes(horizon: Tensor, *, down_ratio: int = 4, camera_height: float = 1.65, image_size: Tensor = IMAGE_SIZE,
           **kw) -> tuple[Tensor, Tensor]:
    line, plane = ground_planes({"horizon": horizon}, Calibration(P2), pad=PAD, image_size=image_size,
                                down_ratio=down_ratio, camera_height=camera_height, y_source="horizon",
                                plane=None, **kw)
    return line, plane


def straight(row: int) -> Tensor:
    h = torch.full((1, 1, HO, WO), -8.0)
    h[..., row, :] = 8.0
    return h


def tie_heatmap() -> Tensor:
    """Peaks on row 1, but column 2 saturates on rows 1 (logit 20) and 3 (logit 30): the released fit (clamped
    probabilities, first maximum) sees a straight line, the plain fit (logits) one point on row 3."""
    h = straight(1)
    h[..., 1, :] = 30.0
    h[..., 1, 2] = 20.0
    h[..., 3, 2] = 30.0
    return h


def flat_line_plane(b_h: float, camera_height: float) -> np.ndarray:
    """Eq. 11 for k = 0: ``n = (b_h - cy) / fy``, ``F = (1 + n^2)^-1/2``, plane ``(0, -F, n F, h)``."""
    fy, cy = float(P2[0, 1, 1]), float(P2[0, 1, 2])
    n = (b_h - cy) / fy
    F = 1 / math.sqrt(1 + n * n)
    return np.array([0.0, -F, n * F, camera_height])


@pytest.mark.parametrize("down_ratio", [2, 4])
def test_straight_horizon_line_and_plane(down_ratio: int) -> None:
    """A straight peak row r: ``k = 0``, ``b_h = r * down_ratio + k pad_x - pad_y`` (img px) and the plane of
    Eq. 11 at ``camera_height`` (1.2 m), with the default (least-squares) fit."""
    line, plane = planes(straight(1), down_ratio=down_ratio, camera_height=1.2)
    b_h = 1 * down_ratio - float(PAD[0, 1])
    assert line[0].tolist() == pytest.approx([0.0, b_h], abs=1e-6)
    assert plane[0].tolist() == pytest.approx(flat_line_plane(b_h, 1.2).tolist(), abs=1e-6)


def test_released_fit_reaches_ground_planes() -> None:
    """``released=True``: the clamped probabilities tie on column 2 and the first row wins, so the line is
    the straight ``k = 0, b_h = 4 * 1 - pad_y``; the default (plain) fit is tilted by row 3."""
    line, plane = planes(tie_heatmap(), released=True)
    assert line[0].tolist() == pytest.approx([0.0, 4.0 - float(PAD[0, 1])], abs=1e-6)
    assert plane[0].tolist() == pytest.approx(flat_line_plane(4.0 - float(PAD[0, 1]), 1.65).tolist(), abs=1e-6)
    default, explicit = planes(tie_heatmap())[0], planes(tie_heatmap(), released=False)[0]
    torch.testing.assert_close(default, explicit, rtol=0, atol=0)
    assert abs(float(default[0, 0])) > 1e-3  # the plain fit follows row 3


def test_ransac_seed_defaults_to_0_and_reaches_the_fit() -> None:
    """Two straight rows (5 and 20) with 29 columns each tie under RANSAC; the seeded draws pick one: each
    result is the flat line ``k = 0, b_h = 4 r - pad_y`` of its row, r = 20 for seed 0 (the default) and
    r = 5 for seed 1."""
    horizon = torch.full((1, 1, 30, 60), -8.0)
    horizon[..., 5, 0::2] = 8.0
    horizon[..., 20, 1::2] = 8.0
    kw = {"horizon_fit": "ransac", "image_size": torch.tensor([[232, 116]])}  # columns 1 .. 58 on the image
    pad_y = float(PAD[0, 1])
    for line in (planes(horizon, **kw)[0], planes(horizon, ransac_seed=0, **kw)[0]):
        assert line[0].tolist() == pytest.approx([0.0, 4 * 20 - pad_y], abs=1e-6)
    assert planes(horizon, ransac_seed=1, **kw)[0][0].tolist() == pytest.approx([0.0, 4 * 5 - pad_y], abs=1e-6)


def test_unknown_y_source_names_the_choices() -> None:
    """The error lists the valid ``y_source`` values."""
    with pytest.raises(ValueError, match=r"y_source must be one of \('horizon', 'fixed', 'plane', 'local'\), got 'x'"):
        ground_planes({}, Calibration(P2), pad=PAD, image_size=IMAGE_SIZE, down_ratio=4, camera_height=1.65,
                      y_source="x", plane=None)


# ------------------------------------------------------------------------------------------------------------
# local_ground_height
# ------------------------------------------------------------------------------------------------------------
def host(depths: list[float], log_sigmas: list[float], uv: tuple[float, float],
         depth_valid: list[bool] | None = None) -> HostObjects:
    d = torch.tensor([depths], dtype=torch.float64)
    return HostObjects(depths=d, log_sigmas=torch.tensor([log_sigmas], dtype=torch.float64),
                       height=torch.ones(1, dtype=torch.float64), seg_v=torch.zeros(1, 1, 2, dtype=torch.float64),
                       groups=((0,),), ground_uv=torch.tensor([uv], dtype=torch.float64),
                       depth_valid=None if depth_valid is None else torch.tensor([depth_valid]))


def unproject_y(P: np.ndarray, u: float, v: float, z: float) -> float:
    """y of ``P[:, :3] (x, y, z) + P[:, 3] = w (u, v, 1)`` at known z (two linear equations in x, y)."""
    A = np.array([[P[0, 0] - u * P[2, 0], P[0, 1] - u * P[2, 1]], [P[1, 0] - v * P[2, 0], P[1, 1] - v * P[2, 1]]])
    r = np.array([u * P[2, 3] - P[0, 3] - (P[0, 2] - u * P[2, 2]) * z, v * P[2, 3] - P[1, 3] - (P[1, 2] - v * P[2, 2]) * z])
    return float(np.linalg.solve(A, r)[1])


def test_local_height_merges_only_the_valid_depths_on_a_general_camera() -> None:
    """``y = y(unproject(u, v, z))`` with ``z = sum_valid z_i e^-u_i / sum_valid e^-u_i``, on a camera whose
    rows mix x into v (P[1, 0] != 0), so u and v both matter; clamped to (-5, 5)."""
    P = P2.clone()
    P[0, 1, 0] = 4.0
    calib = Calibration(P)
    depths, sig, valid, uv = [8.0, 12.0, 20.0], [0.1, -0.3, 0.5], [True, True, False], (14.0, 9.0)
    z = sum(zi * math.exp(-si) for zi, si, ok in zip(depths, sig, valid) if ok) / \
        sum(math.exp(-si) for si, ok in zip(sig, valid) if ok)
    expected = unproject_y(P[0].numpy(), *uv, z)
    assert -5 < expected < 5
    y = local_ground_height(host(depths, sig, uv, valid), calib, (-5.0, 5.0))
    assert float(y[0]) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize(("depth", "uv", "end"), [(math.nan, (14.0, 9.0), 1), (math.inf, (14.0, 2.0), 0),
                                                 (math.inf, (6.0, 9.0), 1)])
def test_local_height_sends_nan_and_inf_to_the_range_ends(depth: float, uv: tuple[float, float], end: int) -> None:
    """NaN y -> the far end ``y_range[1]``; at z = inf, on the camera with P[1, 0] = 4,
    ``y = (a00 r1 - r0 a10) / det`` with ``r0 ~ (u - cx) z``, ``r1 ~ (v - cy) z``: -inf (u > cx, v < cy) ->
    ``y_range[0]``, +inf (u < cx, v > cy) -> ``y_range[1]``."""
    P = P2.clone()
    P[0, 1, 0] = 4.0
    y_range = (-2.0, 3.0)
    y = local_ground_height(host([depth], [0.0], uv), Calibration(P), y_range)
    assert float(y[0]) == y_range[end]


def test_compensated_depth_loss_averages_the_invalid_groups_by_default() -> None:
    """``w (sum_valid |z - z*| e^-u + u) / n_valid + w (sum_invalid |z - z*| e^-u) / n_invalid``."""
    z = torch.tensor([[[7.0, 9.0, 4.0]]])
    u = torch.tensor([[[0.2, -0.1, 0.4]]])
    z_gt = torch.tensor([[8.0]])
    valid = torch.tensor([[[True, False, False]]])
    got = compensated_depth_loss(z, u, z_gt, group_valid=valid, group_invalid=~valid, n_valid=torch.tensor(1.0),
                                 n_invalid=torch.tensor(2.0), weight=0.1)
    expected = 0.1 * ((1.0 * math.exp(-0.2) + 0.2) + (1.0 * math.exp(0.1) + 4.0 * math.exp(-0.4)) / 2)
    assert float(got) == pytest.approx(expected, rel=1e-6)
