"""Device-agnostic geometry: every helper keeps its inputs' device. Run on torch's ``meta`` device, which
CPU-only CI has: a constant made on the default device instead of the input's would fail to mix with it."""

from __future__ import annotations

import torch

from monocd.geometry import (
    Calibration,
    box_corners,
    flat_plane,
    flip_location,
    flip_plane,
    horizon_to_plane,
)

META = torch.device("meta")


def test_helpers_keep_the_meta_device():
    loc = torch.zeros(2, 3, device=META, dtype=torch.float64)
    assert flip_location(loc).device == META
    assert flip_plane(torch.zeros(4, device=META)).device == META
    assert box_corners(loc, torch.ones(2, 3, device=META, dtype=torch.float64),
                       torch.zeros(2, device=META, dtype=torch.float64)).device == META
    assert flat_plane(1.65, device=META).device == META
    calib = Calibration(torch.zeros(3, 4, device=META, dtype=torch.float64))
    k = torch.zeros(2, device=META, dtype=torch.float64)
    assert horizon_to_plane(k, k, calib, 1.65).device == META
    assert calib.flipped(1242).P.device == META
