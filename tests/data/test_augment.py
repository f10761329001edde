import dataclasses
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


def hand_labels():
    """One object of every class (and a DontCare row), values chosen so that each flipped field is
    easy to write out by hand below."""
    from monocd.data.kitti import LabelArrays
    return LabelArrays(
        types=["Car", "Pedestrian", "Cyclist", "DontCare"],
        truncated=np.array([0.2, 0.0, 0.5, -1.0]),
        occluded=np.array([1, 0, 2, -1], np.int64),
        alpha=np.array([-1.2, 0.5, 0.0, -10.0]),
        box2d=np.array([[100.0, 150.0, 300.0, 250.0], [700.5, 160.25, 720.75, 230.0],
                        [0.0, 100.0, 1241.0, 374.0], [10.0, 20.0, 30.0, 40.0]]),
        dims=np.array([[1.5, 1.6, 3.9], [1.8, 0.6, 0.8], [1.7, 0.6, 1.8], [-1.0, -1.0, -1.0]]),
        location=np.array([[-3.0, 1.7, 15.0], [2.0, 1.6, 10.0], [0.0, 1.5, 30.0], [-1000.0, -1000.0, -1000.0]]),
        ry=np.array([-1.4, 0.3, math.pi / 2, -10.0]),
        score=np.array([0.9, 0.8, 0.7, 1.0]),
    )


def test_flip_labels_flips_every_field_of_every_class_by_hand():
    """Every field of ``flip_labels`` against labels flipped by hand (W = 1242, so u -> 1241 - u):
    x -> -x, ry and alpha -> pi - angle wrapped to [-pi, pi), 2D box x1, x2 -> 1241 - x2, 1241 - x1;
    type, truncation, occlusion, dims and score unchanged. Alpha is checked on its own (the encoder
    recomputes alpha from ry, so a flip that left alpha alone passed every target test)."""
    labels = hand_labels()
    before = {k: np.copy(getattr(labels, k)) for k in ("alpha", "box2d", "location", "ry")}
    out = flip_labels(labels, 1242)
    assert out.types == ["Car", "Pedestrian", "Cyclist", "DontCare"]
    np.testing.assert_array_equal(out.truncated, [0.2, 0.0, 0.5, -1.0])
    np.testing.assert_array_equal(out.occluded, [1, 0, 2, -1])
    np.testing.assert_array_equal(out.dims, labels.dims)
    np.testing.assert_array_equal(out.score, [0.9, 0.8, 0.7, 1.0])
    np.testing.assert_allclose(out.box2d, [[941.0, 150.0, 1141.0, 250.0], [520.25, 160.25, 540.5, 230.0],
                                           [0.0, 100.0, 1241.0, 374.0], [1211.0, 20.0, 1231.0, 40.0]], atol=1e-12)
    np.testing.assert_allclose(out.location, [[3.0, 1.7, 15.0], [-2.0, 1.6, 10.0], [0.0, 1.5, 30.0],
                                              [1000.0, -1000.0, -1000.0]], atol=1e-12)
    # pi - (-1.4) = pi + 1.4 wraps to 1.4 - pi; pi - 0.3; pi - pi/2 = pi/2; pi + 10 wraps to 10 - 3 pi
    np.testing.assert_allclose(out.ry, [1.4 - math.pi, math.pi - 0.3, math.pi / 2, 10 - 3 * math.pi], atol=1e-12)
    # pi + 1.2 wraps to 1.2 - pi; pi - 0.5; pi - 0 = pi wraps to -pi (the interval is [-pi, pi))
    np.testing.assert_allclose(out.alpha, [1.2 - math.pi, math.pi - 0.5, -math.pi, 10 - 3 * math.pi], atol=1e-12)
    for k, v in before.items():  # the input is not modified in place
        np.testing.assert_array_equal(getattr(labels, k), v)



def test_flip_labels_of_an_odd_width_and_twice_is_the_identity():
    """Width 375 (odd): the centre column 187 maps onto itself; flipping twice gives the labels back."""
    labels = hand_labels()
    out = flip_labels(labels, 375)
    np.testing.assert_allclose(out.box2d[0], [374 - 300.0, 150.0, 374 - 100.0, 250.0])
    centred = dataclasses.replace(labels, box2d=np.array([[187.0, 0.0, 187.0, 1.0]] * 4))
    np.testing.assert_array_equal(flip_labels(centred, 375).box2d, centred.box2d)
    back = flip_labels(out, 375)
    for k in ("box2d", "location"):
        np.testing.assert_allclose(getattr(back, k), getattr(labels, k), atol=1e-12)
    for k in ("alpha", "ry"):  # the DontCare -10 comes back wrapped: -10 + 4 pi
        np.testing.assert_allclose(getattr(back, k), [*getattr(labels, k)[:3], 4 * math.pi - 10], atol=1e-12)


def test_flip_labels_of_one_object_and_of_none():
    """A frame with one object is flipped too (kills ``flip_labels`` mutant 2, an early return at
    ``len == 1``); a frame with none comes back as an equal, empty copy (mutant 3)."""
    from monocd.data.kitti import objects_to_arrays as to_arrays
    one = dataclasses.replace(hand_labels())
    one = dataclasses.replace(one, types=one.types[1:2], truncated=one.truncated[1:2], occluded=one.occluded[1:2],
                              alpha=one.alpha[1:2], box2d=one.box2d[1:2], dims=one.dims[1:2],
                              location=one.location[1:2], ry=one.ry[1:2], score=one.score[1:2])
    out = flip_labels(one, 1242)
    np.testing.assert_allclose(out.location, [[-2.0, 1.6, 10.0]])
    np.testing.assert_allclose(out.alpha, [math.pi - 0.5])
    empty = to_arrays([])
    out = flip_labels(empty, 1242)
    assert out is not empty and len(out) == 0 and out.box2d.shape == (0, 4) and out.location.shape == (0, 3)


def test_flips_return_float64_for_float32_and_integer_inputs():
    """Labels, P2 and planes are flipped in float64 whatever dtype they arrive in: a float32 or integer
    array would otherwise flip in its own dtype (``pi - alpha`` rounded to float32, integer boxes). Kills
    the ``np.asarray(x, None)`` / dropped-dtype mutants of ``flip_labels`` (18, 20, 27, 29, 33, 35, 39, 41),
    ``flip_p2`` (5, 7) and ``flip_plane_np`` (4, 6)."""
    lab = hand_labels()
    lab32 = dataclasses.replace(lab, alpha=lab.alpha.astype(np.float32), location=lab.location.astype(np.float32),
                                ry=lab.ry.astype(np.float32), box2d=lab.box2d.astype(np.int64))
    out = flip_labels(lab32, 1242)
    for k in ("alpha", "box2d", "location", "ry"):
        assert getattr(out, k).dtype == np.float64, k
    # pi - float32(0.5) in float64 is exact to 1e-15; the float32 flip would be off by ~1e-7
    assert out.alpha[1] == math.pi - float(np.float32(0.5))
    np.testing.assert_array_equal(out.box2d[0], [941.0, 150.0, 1141.0, 250.0])
    P = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                  [0.0, 0.0, 1.0, 0.002745884]], np.float32)
    P2 = flip_p2(P, 1242)
    assert P2.dtype == np.float64
    np.testing.assert_allclose(flip_p2(P2, 1242), P.astype(np.float64), rtol=0, atol=1e-9)
    plane = np.array([0.01, -1.0, 0.02, 1.65], np.float32)
    flipped = flip_plane_np(plane)
    assert flipped.dtype == np.float64
    np.testing.assert_array_equal(flipped, plane.astype(np.float64) * [-1, 1, 1, 1])
    assert flip_plane_np(np.array([0, -1, 0, 2])).dtype == np.float64
