import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from monocd.geometry import (
    alpha_from_ry,
    box_corners,
    flip_box2d,
    flip_horizon,
    flip_location,
    flip_plane,
    flip_yaw,
    plane_to_horizon,
    project_boxes_2d,
    wrap_angle,
)
from tests.conftest import FIXTURE_IDS, fixture_camera_and_plane

W = 1242


fixture = fixture_camera_and_plane


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_flip_twice_is_identity(frame):
    calib, plane = fixture(frame)
    torch.testing.assert_close(calib.flipped(W).flipped(W).P, calib.P, rtol=0, atol=1e-12)
    torch.testing.assert_close(flip_plane(flip_plane(plane)), plane)
    box = torch.tensor([100.0, 150.0, 300.0, 200.0], dtype=torch.float64)
    torch.testing.assert_close(flip_box2d(flip_box2d(box, W), W), box)
    loc = torch.tensor([3.0, 1.5, 20.0], dtype=torch.float64)
    torch.testing.assert_close(flip_location(flip_location(loc)), loc)
    ry = torch.linspace(-3.1, 3.1, 13, dtype=torch.float64)
    torch.testing.assert_close(wrap_angle(flip_yaw(flip_yaw(ry)) - ry), torch.zeros_like(ry), rtol=0, atol=1e-12)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_flipped_horizon_is_mirrored_horizon(frame):
    calib, plane = fixture(frame)
    k, b = plane_to_horizon(plane, calib)
    kf, bf = plane_to_horizon(flip_plane(plane), calib.flipped(W))
    km, bm = flip_horizon(k, b, W)
    assert float(kf) == pytest.approx(float(km), abs=1e-12)
    assert float(bf) == pytest.approx(float(bm), abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(0.5, 2.5), z=st.floats(3, 70), ry=st.floats(-3.14, 3.14))
def test_flipped_box_projects_onto_mirrored_image(x, y, z, ry):
    calib, _ = fixture("000001")
    loc = torch.tensor([x, y, z], dtype=torch.float64)
    dims = torch.tensor([1.5, 1.6, 3.9], dtype=torch.float64)
    ryt = torch.tensor(ry, dtype=torch.float64)
    uv, _ = calib.project(box_corners(loc, dims, ryt))
    uvf, _ = calib.flipped(W).project(box_corners(flip_location(loc), dims, flip_yaw(ryt)))
    box, boxf = project_boxes_2d(uv), project_boxes_2d(uvf)
    torch.testing.assert_close(boxf, flip_box2d(box, W), rtol=0, atol=1e-8)
    # alpha of the flipped box is the flipped alpha
    a = alpha_from_ry(ryt, loc[0], loc[2])
    af = alpha_from_ry(flip_yaw(ryt), -loc[0], loc[2])
    assert abs(float(wrap_angle(af - flip_yaw(a)))) < 1e-9


def test_flips_by_hand_batched_and_dtype_preserving():
    from monocd.geometry import flip_calibration

    calib, _ = fixture("000000")
    torch.testing.assert_close(flip_calibration(calib, W).P, calib.flipped(W).P, rtol=0, atol=0)
    boxes = torch.tensor([[10.0, 20.0, 110.0, 80.0], [500.0, 150.0, 700.0, 300.0]], dtype=torch.float64)
    expect = torch.tensor([[W - 1 - 110.0, 20.0, W - 1 - 10.0, 80.0], [W - 1 - 700.0, 150.0, W - 1 - 500.0, 300.0]],
                          dtype=torch.float64)
    torch.testing.assert_close(flip_box2d(boxes, W), expect, rtol=0, atol=0)
    for dtype in (torch.float16, torch.float64):
        loc = torch.tensor([[1.5, 1.6, 20.0]], dtype=dtype)
        assert flip_location(loc).dtype == dtype
        assert torch.equal(flip_location(loc), torch.stack((-loc[:, 0], loc[:, 1], loc[:, 2]), -1))
        plane = torch.tensor([0.01, -0.99, 0.02, 1.65], dtype=dtype)
        assert flip_plane(plane).dtype == dtype
        assert torch.equal(flip_plane(plane), plane * torch.tensor([-1, 1, 1, 1], dtype=dtype))
