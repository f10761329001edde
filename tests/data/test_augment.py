import math

import numpy as np
import pytest

from monocd.data.augment import flip_labels, flip_p2, flip_plane_np, hflip_sample
from monocd.data.kitti import objects_to_arrays, read_label, read_p2, read_plane
from monocd.data.targets import (
    FLIP_DEPTH_GROUP_PERM,
    FLIP_KEYPOINT_PERM,
    FLIP_ORI_BIN_PERM,
    FilterConfig,
    encode_targets,
)
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE
from tests.data.test_targets import SIZES, car, project

TRAIN = KITTI_FIXTURE / "training"
CLASSES3 = ("Car", "Pedestrian", "Cyclist")


def frame(fid, extra_truncated=False):
    objs = read_label(TRAIN / "label_2" / f"{fid}.txt")
    P = read_p2(TRAIN / "calib" / f"{fid}.txt")
    if extra_truncated:  # a car whose projected centre is left of the image, and one cut at the right
        objs = objs + [car(-5.6, 6.0, ry=0.3, P=P, size=SIZES[fid]), car(6.0, 7.0, ry=2.0, P=P, size=SIZES[fid])]
    return objects_to_arrays(objs), P, read_plane(TRAIN / "planes" / f"{fid}.txt")


def encode_both(fid, down_ratio):
    labels, P, plane = frame(fid, extra_truncated=True)
    W, H = SIZES[fid]
    kw = dict(classes=CLASSES3, filters=FilterConfig.lenient(), down_ratio=down_ratio)
    t0 = encode_targets(labels, P, plane, (W, H), **kw)
    t1 = encode_targets(flip_labels(labels, W), flip_p2(P, W), flip_plane_np(plane), (W, H), **kw)
    return t0, t1, labels, P


@pytest.mark.parametrize("fid", FIXTURE_IDS)
def test_flipped_targets_equal_mirrored_targets(fid):
    # With down ratio 1 and an even horizontal padding the output map mirrors exactly (u -> Wc - 1 - u).
    t0, t1, labels, P = encode_both(fid, down_ratio=1)
    m = t0["mask"]
    assert m.sum() >= 2 and (t1["mask"] == m).all() and t0["trunc"][m].any()
    np.testing.assert_allclose(t1["heatmap"], t0["heatmap"][..., ::-1], atol=1e-6)
    np.testing.assert_allclose(t1["horizon_heatmap"], t0["horizon_heatmap"][..., ::-1], atol=1e-6)
    Wc = 1280
    assert (t1["center"][m, 0] == Wc - 1 - t0["center"][m, 0]).all()
    assert (t1["center"][m, 1] == t0["center"][m, 1]).all()
    assert (t1["keypoint_vis"][m] == t0["keypoint_vis"][m][:, FLIP_KEYPOINT_PERM]).all()
    assert (t1["depth_valid"][m] == t0["depth_valid"][m][:, FLIP_DEPTH_GROUP_PERM]).all()
    assert (t1["ori_bin"][m] == t0["ori_bin"][m][:, FLIP_ORI_BIN_PERM]).all()
    np.testing.assert_allclose(t1["ori_offset"][m], -t0["ori_offset"][m][:, FLIP_ORI_BIN_PERM], atol=1e-5)
    kp0, kp1 = t0["keypoints"][m][:, FLIP_KEYPOINT_PERM], t1["keypoints"][m]
    np.testing.assert_allclose(kp1[..., 0], -kp0[..., 0], atol=1e-3)
    np.testing.assert_allclose(kp1[..., 1], kp0[..., 1], atol=1e-3)
    np.testing.assert_allclose(t1["offset_3d"][m], t0["offset_3d"][m] * [-1, 1], atol=1e-3)
    assert (t1["trunc"] == t0["trunc"]).all() and (t1["box2d_valid"] == t0["box2d_valid"]).all()
    W = SIZES[fid][0]
    b0, b1 = t0["box2d"][m], t1["box2d"][m]
    np.testing.assert_allclose(b1, np.c_[W - 1 - b0[:, 2], b0[:, 1], W - 1 - b0[:, 0], b0[:, 3]], atol=1e-3)
    np.testing.assert_allclose(t1["alpha"][m], (math.pi - t0["alpha"][m] + math.pi) % (2 * math.pi) - math.pi,
                               atol=1e-5)


@pytest.mark.parametrize("fid", FIXTURE_IDS)
def test_flipped_targets_at_down_ratio_4(fid):
    # At down ratio 4 output pixel i is padded pixel 4 i, so the mirror is x -> (Wc - 1) / 4 - x (not an
    # array flip): continuous centres mirror exactly, integer peaks follow them, the rest is exact.
    t0, t1, _, _ = encode_both(fid, down_ratio=4)
    m = t0["mask"]
    assert (t1["mask"] == m).all()
    pc0 = t0["center"][m] + t0["offset_3d"][m]
    pc1 = t1["center"][m] + t1["offset_3d"][m]
    np.testing.assert_allclose(pc1[:, 0], 1279 / 4 - pc0[:, 0], atol=1e-3)
    np.testing.assert_allclose(pc1[:, 1], pc0[:, 1], atol=1e-3)
    for s in np.nonzero(m)[0]:
        c = t1["center"][s]
        assert t1["heatmap"][t1["cls"][s], c[1], c[0]] == 1
    assert (t1["keypoint_vis"][m] == t0["keypoint_vis"][m][:, FLIP_KEYPOINT_PERM]).all()
    assert (t1["ori_bin"][m] == t0["ori_bin"][m][:, FLIP_ORI_BIN_PERM]).all()
    # horizon: the flipped plane's horizon is the mirrored line (slope negated)
    k0, b0 = t0["horizon_line"]
    k1, b1 = t1["horizon_line"]
    W = SIZES[fid][0]
    assert k1 == pytest.approx(-k0, rel=1e-5) and b1 == pytest.approx(k0 * (W - 1) + b0, rel=1e-5)


def test_flipped_box_projects_onto_flipped_image():
    labels, P, plane = frame("000001")
    W = 1242
    img = np.zeros((375, W, 3), np.uint8)
    img[:, :10] = 255
    img2, P2, lab2, plane2 = hflip_sample(img, P, labels, plane)
    assert (img2[:, -10:] == 255).all() and (img2[:, :-10] == 0).all()
    i = labels.types.index("Car")
    u0 = project(P, labels.location[i])[0]
    u1 = project(P2, lab2.location[i])[0]
    np.testing.assert_allclose(u1, [W - 1 - u0[0], u0[1]], atol=1e-9)
    np.testing.assert_allclose(plane2, plane * [-1, 1, 1, 1])
    np.testing.assert_allclose(flip_labels(lab2, W).box2d, labels.box2d, atol=1e-9)
    np.testing.assert_allclose(flip_p2(P2, W), P, atol=1e-9)
