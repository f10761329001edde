import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from monocd.data.kitti import objects_to_arrays, read_label, read_p2
from monocd.geometry import (
    Calibration,
    alpha_from_ry,
    bev_corners,
    box_center,
    box_corners,
    box_keypoints,
    project_boxes_2d,
    ry_from_alpha,
    wrap_angle,
)
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE


def load(frame):
    labels = objects_to_arrays(read_label(KITTI_FIXTURE / "training" / "label_2" / f"{frame}.txt"))
    calib = Calibration(torch.from_numpy(read_p2(KITTI_FIXTURE / "training" / "calib" / f"{frame}.txt")))
    return labels, calib


def test_corners_of_one_real_box_by_hand():
    # 000001, line 2: Car, h w l = 1.67 1.87 3.69, bottom centre (-16.53, 2.39, 58.49), ry = 1.57
    labels, _ = load("000001")
    i = labels.types.index("Car")
    loc, dims, ry = (torch.as_tensor(a[i]) for a in (labels.location, labels.dims, labels.ry))
    corners = box_corners(loc, dims, ry)
    c, s = math.cos(1.57), math.sin(1.57)
    h, w, l = 1.67, 1.87, 3.69
    # corner 0 = (+l/2, 0, +w/2) rotated: x' = c x + s z, z' = -s x + c z
    expect0 = (-16.53 + c * l / 2 + s * w / 2, 2.39, 58.49 - s * l / 2 + c * w / 2)
    np.testing.assert_allclose(corners[0].numpy(), expect0, atol=1e-12)
    # corner 6 = (-l/2, -h, -w/2)
    expect6 = (-16.53 - c * l / 2 - s * w / 2, 2.39 - h, 58.49 + s * l / 2 - c * w / 2)
    np.testing.assert_allclose(corners[6].numpy(), expect6, atol=1e-12)
    kps = box_keypoints(loc, dims, ry)
    np.testing.assert_allclose(kps[8].numpy(), [-16.53, 2.39, 58.49], atol=1e-12)  # bottom centre
    np.testing.assert_allclose(kps[9].numpy(), [-16.53, 2.39 - h, 58.49], atol=1e-12)  # top centre
    np.testing.assert_allclose(box_center(loc, dims).numpy(), [-16.53, 2.39 - h / 2, 58.49])
    # vertical edges k, k + 4 share x and z
    np.testing.assert_allclose(corners[:4, [0, 2]].numpy(), corners[4:, [0, 2]].numpy())


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_projected_extent_matches_label_box(frame):
    labels, calib = load(frame)
    checked = 0
    for i, t in enumerate(labels.types):
        if t == "DontCare" or labels.truncated[i] > 0:
            continue
        corners = box_corners(*(torch.as_tensor(a[i]) for a in (labels.location, labels.dims, labels.ry)))
        uv, depth = calib.project(corners)
        assert (depth > 0).all()
        extent = project_boxes_2d(uv).numpy()
        # rigid objects: the label box is the projected 3D box; a person's box follows arms and legs
        tol = 12.0 if t in ("Pedestrian", "Person_sitting") else 3.0
        np.testing.assert_allclose(extent, labels.box2d[i], atol=tol, err_msg=f"{frame} object {i} ({t})")
        checked += 1
    assert checked >= 1


def test_alpha_matches_label_file():
    for frame in FIXTURE_IDS:
        labels, _ = load(frame)
        keep = [i for i, t in enumerate(labels.types) if t != "DontCare"]
        x, z = (torch.from_numpy(labels.location[keep, j]) for j in (0, 2))
        alpha = alpha_from_ry(torch.from_numpy(labels.ry[keep]), x, z)
        diff = wrap_angle(alpha - torch.from_numpy(labels.alpha[keep]))
        assert diff.abs().max() < 0.02  # labels are printed with 2 decimals


@settings(max_examples=200, deadline=None)
@given(ry=st.floats(-10, 10), x=st.floats(-40, 40), z=st.floats(0.5, 80))
def test_alpha_ry_round_trip(ry, x, z):
    ry, x, z = (torch.tensor(v, dtype=torch.float64) for v in (ry, x, z))
    back = ry_from_alpha(alpha_from_ry(ry, x, z), x, z)
    assert abs(float(wrap_angle(back - ry))) < 1e-9
    assert -math.pi <= float(back) < math.pi


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-30, 30), z=st.floats(1, 60), w=st.floats(0.2, 4), l=st.floats(0.2, 12), ry=st.floats(-4, 4))
def test_bev_corners_are_the_ccw_footprint(x, z, w, l, ry):
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    bev = bev_corners(t(x), t(z), t(w), t(l), t(ry)).numpy()
    poly = Polygon(bev)
    assert poly.is_valid and poly.exterior.is_ccw
    assert poly.area == pytest.approx(w * l, rel=1e-9)
    corners = box_corners(torch.tensor([x, 1.0, z], dtype=torch.float64), t([1.5, w, l]), t(ry))
    footprint = corners[:4][:, [0, 2]].numpy()
    assert sorted(map(tuple, np.round(footprint, 9))) == sorted(map(tuple, np.round(bev, 9)))


def test_batched_shapes():
    loc = torch.zeros(2, 5, 3)
    dims = torch.ones(2, 5, 3)
    ry = torch.zeros(2, 5)
    assert box_corners(loc, dims, ry).shape == (2, 5, 8, 3)
    assert box_keypoints(loc, dims, ry).shape == (2, 5, 10, 3)
    assert bev_corners(ry, ry, ry + 1, ry + 2, ry).shape == (2, 5, 4, 2)


def test_dtype_is_preserved():
    for dtype in (torch.float16, torch.float64):
        c = box_corners(torch.tensor([1.0, 1.5, 10.0], dtype=dtype), torch.tensor([1.5, 1.6, 3.9], dtype=dtype),
                        torch.tensor(0.3, dtype=dtype))
        assert c.dtype == dtype
