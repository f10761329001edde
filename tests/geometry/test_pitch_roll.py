"""Road planes from pitch / roll (the synthetic profiles' tilt) and back, against the rotation by hand."""

import math

import pytest
import torch

from monocd.geometry import plane_from_pitch_roll, plane_pitch_roll


def test_plane_from_pitch_roll_is_the_rotated_up_normal():
    # pitch 2 deg, roll 1 deg, 1.65 m below the camera: (sin r, -cos r cos p, cos r sin p, h), evaluated by hand
    p, r = math.radians(2.0), math.radians(1.0)
    got = plane_from_pitch_roll(torch.tensor(p, dtype=torch.float64), torch.tensor(r, dtype=torch.float64),
                                torch.tensor(1.65, dtype=torch.float64))
    want = torch.tensor([0.01745240643728351, -0.9992386149554826, 0.03489418134011367, 1.65], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-15)
    assert got[:3].norm().item() == pytest.approx(1.0, abs=1e-15)
    # a flat road: the normal points up (b = -1), d is the height
    flat = plane_from_pitch_roll(torch.zeros(()), torch.zeros(()), torch.tensor(1.5))
    assert flat.tolist() == [0.0, -1.0, 0.0, 1.5]


def test_plane_pitch_roll_inverts_it_batched():
    pitch = torch.tensor([[-0.03, 0.0], [0.01, 0.035]], dtype=torch.float64)
    roll = torch.tensor([[0.005, -0.017], [0.0, 0.012]], dtype=torch.float64)
    planes = plane_from_pitch_roll(pitch, roll, torch.full_like(pitch, 1.65))
    assert planes.shape == (2, 2, 4)
    p, r = plane_pitch_roll(planes)
    torch.testing.assert_close(p, pitch, rtol=0, atol=1e-15)
    torch.testing.assert_close(r, roll, rtol=0, atol=1e-15)
    # by hand for one plane: pitch = atan2(c, -b), roll = asin(a)
    plane = torch.tensor([0.2, -0.9, 0.3, 1.0], dtype=torch.float64)
    p1, r1 = plane_pitch_roll(plane)
    assert p1.item() == pytest.approx(math.atan2(0.3, 0.9), abs=1e-15)
    assert r1.item() == pytest.approx(math.asin(0.2), abs=1e-15)
    # |a| > 1 from rounding is clamped, not NaN
    p2, r2 = plane_pitch_roll(torch.tensor([1.0 + 1e-12, -0.0, 0.0, 1.0], dtype=torch.float64))
    assert r2.item() == pytest.approx(math.pi / 2) and not math.isnan(p2.item())


def test_plane_pitch_roll_clamps_the_lower_end_too():
    """The asin argument is clamped below too: a = -1 - 1e-12 from rounding gives roll = asin(-1) = -pi/2,
    not NaN."""
    _, r = plane_pitch_roll(torch.tensor([-1.0 - 1e-12, -0.0, 0.0, 1.0], dtype=torch.float64))
    assert r.item() == -math.pi / 2
