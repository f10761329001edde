import dataclasses
import math

import numpy as np
import pytest
import torch

from monocd.data.kitti import KittiObject, objects_to_arrays, read_label, read_p2, read_plane
from monocd.data.targets import (
    FilterConfig,
    TargetConfig,
    border_intersection,
    draw_gaussian,
    edge_indices,
    encode_targets,
    gaussian_kernel,
    gaussian_radius,
    gaussian_radius_cases,
    horizon_heatmap,
)
from monocd.errors import MonocdError
from tests.conftest import FIXTURE_IDS, KITTI_FIXTURE

CLASSES3 = ("Car", "Pedestrian", "Cyclist")
TRAIN = KITTI_FIXTURE / "training"
SIZES = {"000000": (1224, 370), "000001": (1242, 375), "000002": (1242, 375)}  # (W, H) of the PNGs


def load(frame):
    return (objects_to_arrays(read_label(TRAIN / "label_2" / f"{frame}.txt")),
            read_p2(TRAIN / "calib" / f"{frame}.txt"), read_plane(TRAIN / "planes" / f"{frame}.txt"))


def project(P, X):
    """Hand-written pinhole projection with the full P2 (oracle, independent of monocd.geometry)."""
    X = np.asarray(X, float).reshape(-1, 3)
    h = np.c_[X, np.ones(len(X))] @ P.T
    return h[:, :2] / h[:, 2:3]


def corners_by_hand(loc, dims, ry):
    h, w, l = dims
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for sx, sy, sz in [(1, 0, 1), (1, 0, -1), (-1, 0, -1), (-1, 0, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1),
                       (-1, -1, 1)]:
        dx, dy, dz = sx * l / 2, sy * h, sz * w / 2
        pts.append((loc[0] + c * dx + s * dz, loc[1] + dy, loc[2] - s * dx + c * dz))
    pts = np.array(pts)
    return np.vstack([pts, pts[:4].mean(0), pts[4:].mean(0)])


def car(x, z, ry=0.0, dims=(1.5, 1.6, 3.9), P=None, size=(1242, 375), y=1.65, trunc=0.0, occ=0):
    """A hand-made label object on a flat road, its 2D box = projected extent clipped to the image."""
    uv = project(P, corners_by_hand((x, y, z), dims, ry)[:8])
    W, H = size
    box = (max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), W - 1), min(uv[:, 1].max(), H - 1))
    return KittiObject("Car", trunc, occ, 0.0, box, dims, (x, y, z), ry)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_real_fixture_peaks_at_projected_centres_and_keypoints(frame):
    labels, P, plane = load(frame)
    W, H = SIZES[frame]
    t = encode_targets(labels, P, plane, (W, H), classes=CLASSES3, filters=FilterConfig.lenient())
    pad = np.array([(1280 - W) // 2, (384 - H) // 2])
    # the objects that pass the lenient filter, by hand: a 3-class type, z > 0, not (trunc >= 0.9 and small)
    expect = [i for i, ty in enumerate(labels.types) if ty in CLASSES3]
    assert t["mask"].sum() == len(expect) > 0
    for slot, i in enumerate(expect):
        loc, dims, ry = labels.location[i], labels.dims[i], labels.ry[i]
        centre = np.array([loc[0], loc[1] - dims[0] / 2, loc[2]])
        pc = (project(P, centre)[0] + pad) / 4  # inside the image on these frames
        assert not t["trunc"][slot]
        c = t["center"][slot]
        assert (c == np.floor(pc + 0.5)).all()
        assert t["heatmap"][CLASSES3.index(labels.types[i]), c[1], c[0]] == 1.0
        assert t["cls"][slot] == CLASSES3.index(labels.types[i])
        np.testing.assert_allclose(c + t["offset_3d"][slot], pc, atol=1e-4)
        kp = (project(P, corners_by_hand(loc, dims, ry)) + pad) / 4
        np.testing.assert_allclose(c + t["keypoints"][slot], kp, atol=1e-4)
        np.testing.assert_allclose(t["dims"][slot], dims, atol=1e-6)
        np.testing.assert_allclose(t["location"][slot], loc, atol=1e-5)
        assert t["depth"][slot] == pytest.approx(loc[2], abs=1e-5)
        alpha = (ry - math.atan2(loc[0], loc[2]) + math.pi) % (2 * math.pi) - math.pi
        assert t["alpha"][slot] == pytest.approx(alpha, abs=1e-5)
    # one peak of exactly 1 per object
    assert (t["heatmap"] == 1).sum() == len(expect)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_real_fixture_horizon_column_maxima_on_planes_horizon(frame):
    labels, P, plane = load(frame)
    W, H = SIZES[frame]
    t = encode_targets(labels, P, plane, (W, H))
    a, b, c, _ = plane
    fx, fy, cx, cy = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
    k = a * fy / (fx * -b)  # spec §4.1, by hand
    b_h = c * fy / -b + cy - k * cx
    np.testing.assert_allclose(t["horizon_line"], [k, b_h], rtol=1e-5)
    px, py = (1280 - W) // 2, (384 - H) // 2
    u = np.arange(320)
    v_true = k * u + (b_h + py - k * px) / 4
    hz = t["horizon_heatmap"][0]
    assert hz.shape == (96, 320)
    assert (hz.max(0) == 1).all()
    assert np.abs(hz.argmax(0) - v_true).max() <= 0.5 + 1e-6
    # vertical profile of each column (spec §4.3): 1 at the line, then ~0.487, ~0.056
    col = hz[:, 100]
    r = col.argmax()
    np.testing.assert_allclose(col[r - 2:r + 3], [0.056, 0.487, 1, 0.487, 0.056], atol=2e-3)


def test_strict_default_filter_on_fixtures():
    # released config: Car only, strict. 000001's car is 21.6 px high (< 25) and goes; 000002's stays.
    counts = []
    for frame in FIXTURE_IDS:
        labels, P, plane = load(frame)
        counts.append(int(encode_targets(labels, P, plane, SIZES[frame])["mask"].sum()))
    assert counts == [0, 0, 1]
    cfg = TargetConfig()
    assert cfg.classes == ("Car",) and cfg.max_objects == 40 and cfg.canvas == (1280, 384)
    labels, P, plane = load("000002")
    np.testing.assert_array_equal(encode_targets(labels, P, plane, SIZES["000002"], **cfg.kwargs())["center"],
                                  encode_targets(labels, P, plane, SIZES["000002"])["center"])


def test_filters_each_rule():
    _, P, plane = load("000002")
    objs = [car(0, 20, P=P), car(3, 20, P=P, occ=3), car(-3, 20, P=P, trunc=0.6), car(0, 70, P=P),
            car(0, 1.0, P=P)]
    t = encode_targets(objects_to_arrays(objs), P, plane, (1242, 375))
    assert t["mask"].sum() == 1 and t["location"][0, 0] == 0
    t = encode_targets(objects_to_arrays(objs), P, plane, (1242, 375), filters=FilterConfig.lenient())
    # all but the one behind the camera; the one at 1.5 m has its centre below the image: truncated
    assert t["mask"].sum() == 5 and t["trunc"][:5].tolist() == [False] * 4 + [True]


def test_no_objects_gives_valid_targets():
    _, P, plane = load("000001")
    t = encode_targets(objects_to_arrays([]), P, plane, (1242, 375))
    assert not t["mask"].any() and t["heatmap"].max() == 0 and t["n_dropped"] == 0
    assert t["horizon_heatmap"].max() == 1 and t["edge_len"] > 0
    assert t["keypoints"].shape == (40, 10, 2) and t["heatmap"].shape == (1, 96, 320)


def test_more_objects_than_slots_keeps_nearest():
    _, P, plane = load("000001")
    objs = [car(x, z, P=P) for z in (10, 14, 18, 22, 26, 30, 34) for x in (-6, -3, 0, 3, 6, 9, -9)]
    assert len(objs) == 49
    t = encode_targets(objects_to_arrays(objs), P, plane, (1242, 375), max_objects=40)
    assert t["mask"].sum() == 40 and t["n_dropped"] == 9  # all 49 are valid targets
    kept_far = t["depth"][t["mask"]].max()
    all_z = sorted(o.location[2] for o in objs)
    assert kept_far <= all_z[39] + 1e-6
    # every valid object still has its heatmap peak
    assert (t["heatmap"] == 1).sum() == 49


def test_centre_outside_image_uses_border_intersection():
    _, P, plane = load("000001")
    W, H = 1242, 375
    obj = car(-5.6, 6.0, ry=0.3, P=P)  # projected centre left of the image, box clipped at u = 0
    centre = np.array([obj.location[0], obj.location[1] - obj.dims[0] / 2, obj.location[2]])
    pc = project(P, centre)[0]
    assert pc[0] < 0
    t = encode_targets(objects_to_arrays([obj]), P, plane, (W, H))
    assert t["mask"][0] and t["trunc"][0]
    pad = np.array([19, 4])
    c = t["center"][0]
    assert c[0] == math.ceil(19 / 4)  # x_min of the valid region
    # the integer centre is the border point on the line from the projected centre to the box centre
    box = np.array(obj.box2d)
    bc = (box[:2] + box[2:]) / 2
    s = (0 - pc[0]) / (bc[0] - pc[0])
    inter = pc + s * (bc - pc)
    assert abs(c[1] - np.floor((inter[1] + pad[1]) / 4 + 0.5)) <= 0
    np.testing.assert_allclose(c + t["offset_3d"][0], (pc + pad) / 4, atol=1e-4)
    heat = t["heatmap"][0]
    assert heat[c[1], c[0]] == 1
    # 1-D Gaussian along the left border: nothing beside the centre column
    nz_cols = np.nonzero(heat.max(0))[0]
    assert list(nz_cols) == [c[0]]
    assert (heat[:, c[0]] > 0).sum() > 1


def test_centre_outside_and_box_centre_outside_is_dropped():
    _, P, plane = load("000001")
    obj = KittiObject("Car", 0.0, 0, 0.0, (-200.0, 150.0, -10.0, 250.0), (1.5, 1.6, 3.9), (-12.0, 1.65, 6.0), 0.0)
    t = encode_targets(objects_to_arrays([obj]), P, plane, (1242, 375))
    assert not t["mask"].any()


def test_border_intersection_vertical_and_horizontal_lines():
    p = np.array([[50.0, -30.0], [-20.0, 40.0]])
    q = np.array([[50.0, 60.0], [30.0, 40.0]])
    pt, edge, found = border_intersection(p, q, (100, 80))
    assert found.all()
    np.testing.assert_allclose(pt, [[50, 0], [0, 40]])
    assert list(edge) == [2, 0]


def test_another_image_size_and_too_large_image():
    _, P, plane = load("000001")
    P = P.copy()
    P[0, 2], P[1, 2] = 320.0, 100.0  # a 640 x 200 camera
    objs = [car(0, 12, P=P, size=(640, 200)), car(2, 25, P=P, size=(640, 200))]
    t = encode_targets(objects_to_arrays(objs), P, plane, (640, 200), canvas=(704, 224))
    assert t["mask"].sum() == 2 and t["heatmap"].shape == (1, 56, 176)
    assert tuple(t["pad"]) == (32, 12) and tuple(t["image_size"]) == (640, 200)
    for s in range(2):
        c = t["center"][s]
        assert t["heatmap"][0, c[1], c[0]] == 1
    with pytest.raises(MonocdError, match="canvas"):
        encode_targets(objects_to_arrays(objs), P, plane, (1400, 400))


def test_orientation_bins():
    _, P, plane = load("000001")
    # x = 0: alpha = ry
    for ry, bins in [(0.0, [1, 0, 0, 0]), (math.pi / 4, [1, 1, 0, 0]), (3.0, [0, 0, 1, 0]), (-1.2, [0, 0, 0, 1])]:
        t = encode_targets(objects_to_arrays([car(0, 15, ry=ry, P=P)]), P, plane, (1242, 375))
        assert list(t["ori_bin"][0].astype(int)) == bins, ry
        centres = np.array([0, math.pi / 2, math.pi, -math.pi / 2])
        off = (ry - centres + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(t["ori_offset"][0], np.where(np.array(bins, bool), off, 0), atol=1e-6)


def test_keypoint_visibility_and_depth_groups_for_a_cut_box():
    _, P, plane = load("000001")
    obj = car(-5.2, 7.0, ry=0.2, P=P)  # left part outside the image
    t = encode_targets(objects_to_arrays([obj]), P, plane, (1242, 375), filters=FilterConfig.lenient())
    assert t["mask"][0]
    uv = project(P, corners_by_hand(obj.location, obj.dims, obj.ry))
    raw = (uv[:, 0] >= 0) & (uv[:, 0] <= 1241) & (uv[:, 1] >= 0) & (uv[:, 1] <= 374)
    assert not raw.all() and raw.any()
    vis = t["keypoint_vis"][0]
    for kk in range(4):
        assert vis[kk] == vis[kk + 4] == (raw[kk] | raw[kk + 4])
    assert vis[8] == vis[9] == (raw[8] | raw[9])
    assert t["depth_valid"][0].tolist() == [vis[8] and vis[9], vis[[0, 2, 4, 6]].all(), vis[[1, 3, 5, 7]].all()]


def test_box_target_projected_when_inside_else_label_box():
    labels, P, plane = load("000002")
    t = encode_targets(labels, P, plane, (1242, 375))
    i = labels.types.index("Car")
    uv = project(P, corners_by_hand(labels.location[i], labels.dims[i], labels.ry[i])[:8])
    ext = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    assert ext[0] >= 0 and ext[2] <= 1241
    np.testing.assert_allclose(t["box2d"][0], ext, atol=1e-3)
    c = t["center"][0]
    box_out = (ext + np.array([19, 4, 19, 4])) / 4
    assert t["box2d_valid"][0]
    np.testing.assert_allclose(t["box2d_ltrb"][0], [c[0] - box_out[0], c[1] - box_out[1], box_out[2] - c[0],
                                                   box_out[3] - c[1]], atol=1e-3)


def test_edge_indices_loop():
    W, H = 1242, 375
    pad = (19, 4)
    e, n = edge_indices((W, H), pad, 4, (320, 96))
    x0, y0, x1, y1 = math.ceil(19 / 4), 1, (19 + W - 1) // 4, (4 + H - 1) // 4
    assert e.shape == (832, 2) and n == 2 * (y1 - y0) + 2 * (x1 - x0)
    loop = e[:n + 1]
    assert tuple(loop[0]) == (x0, y0) and tuple(loop[n]) == (x0, y0)
    steps = np.abs(np.diff(loop, axis=0)).sum(1)
    assert (steps == 1).all()
    on_border = (loop[:, 0] == x0) | (loop[:, 0] == x1) | (loop[:, 1] == y0) | (loop[:, 1] == y1)
    assert on_border.all() and len({tuple(p) for p in loop[:n]}) == n
    assert (e[n + 1:] == 0).all()


def test_horizon_heatmap_steep_and_absent_lines():
    # far above the map: nothing drawn; a steep line: one peak per column where it is inside
    assert horizon_heatmap(0.0, -10.0, (40, 20), 2).max() == 0
    hz = horizon_heatmap(3.0, -30.0, (40, 20), 2)
    u = np.arange(40)
    v = np.floor(3.0 * u - 30 + 0.5)
    inside = (v >= 0) & (v < 20)
    assert (hz.max(0)[inside] == 1).all() and (hz == 1).sum() == inside.sum()
    g = gaussian_kernel(2, 2)
    assert g.shape == (5, 5) and g[2, 2] == 1 and g[2, 0] == pytest.approx(math.exp(-4 / (2 * (5 / 6) ** 2)))


# CenterNet's radius rule by hand (spec §2.1): for a box h x w and overlap o, the three CornerNet
# quadratics a r^2 - b r + c = 0 are
#   case 1: a = 1,    b = h + w,          c = w h (1 - o) / (1 + o)
#   case 2: a = 4,    b = 2 (h + w),      c = (1 - o) w h
#   case 3: a = 4 o,  b = -2 o (h + w),   c = (o - 1) w h
# and CenterNet takes r = (b + sqrt(b^2 - 4 a c)) / 2 for each (the quadratic formula would divide cases
# 2 and 3 by 2a), then the smallest. Written out for three boxes:
RADIUS_CASES = [
    # (h, w, o): (r1, r2, r3)
    ((10.0, 10.0, 0.7), (10 + math.sqrt(100 - 300 / 17),  # (20 + sqrt(400 - 1200/17)) / 2
                         20 + math.sqrt(280),  # (40 + sqrt(1600 - 480)) / 2
                         -14 + math.sqrt(280))),  # (-28 + sqrt(784 + 336)) / 2
    ((20.0, 5.0, 0.3), (12.5 + math.sqrt(156.25 - 700 / 13),  # (25 + sqrt(625 - 2800/13)) / 2
                        25 + math.sqrt(345),  # (50 + sqrt(2500 - 1120)) / 2
                        -7.5 + math.sqrt(140.25))),  # (-15 + sqrt(225 + 336)) / 2
    ((3.0, 40.0, 0.1), (21.5 + math.sqrt(462.25 - 1080 / 11),  # (43 + sqrt(1849 - 4320/11)) / 2
                        43 + math.sqrt(1417),  # (86 + sqrt(7396 - 1728)) / 2
                        -4.3 + math.sqrt(61.69))),  # (-8.6 + sqrt(73.96 + 172.8)) / 2
    # a box under one out px: every discriminant is below 1 (the roots scale with the box: 1/100 of 10 x 10)
    ((0.1, 0.1, 0.7), (0.1 + math.sqrt(0.01 - 0.003 / 1.7),  # (0.2 + sqrt(0.04 - 0.012/1.7)) / 2
                       0.2 + math.sqrt(0.028),  # (0.4 + sqrt(0.16 - 0.048)) / 2
                       -0.14 + math.sqrt(0.028))),  # (-0.28 + sqrt(0.0784 + 0.0336)) / 2
]


@pytest.mark.parametrize("box, roots", RADIUS_CASES)
def test_gaussian_radius_cases_are_centernets_three_roots(box, roots):
    """Each of the three roots against the hand values above, CenterNet's ``/ 2`` kept in cases 2 and 3:
    a case 2 "corrected" to ``/ (2a)`` gives a quarter of the pinned value and fails here (it cannot
    fail on the radius itself: case 3 stays the smallest, see the next test)."""
    h, w, o = box
    got = gaussian_radius_cases(np.array([h]), np.array([w]), o)
    assert got.shape == (3, 1)
    np.testing.assert_allclose(got[:, 0], roots, rtol=1e-12)
    # the argument order is (height, width): case 1 and 2 are symmetric, so only the product matters,
    # but the radius is asked as gaussian_radius(box h, box w); swapping gives the same roots
    np.testing.assert_allclose(gaussian_radius_cases(np.array([w]), np.array([h]), o)[:, 0], roots, rtol=1e-12)
    if o == 0.7:  # the default overlap
        np.testing.assert_allclose(gaussian_radius_cases(np.array([h]), np.array([w]))[:, 0], roots, rtol=1e-12)


def test_gaussian_radius_takes_the_smallest_root_which_is_case_3():
    """The radius is the smallest root, here always case 3 (``r3 = 2 s (sqrt(o) - o)`` for a square of
    side s); the default overlap is 0.7; a zero-height box has radius 0; a batch is computed elementwise."""
    hs = np.array([b[0] for b, _ in RADIUS_CASES[:3]])
    ws = np.array([b[1] for b, _ in RADIUS_CASES[:3]])
    for (h, w, o), roots in RADIUS_CASES:
        r = gaussian_radius(np.array([h]), np.array([w]), o)
        assert r[0] == pytest.approx(min(roots), rel=1e-12) and min(roots) == roots[2]
    np.testing.assert_allclose(gaussian_radius(hs, ws, 0.7), [
        -14 + math.sqrt(280),  # 10 x 10
        (-0.7 * 50 + math.sqrt(0.49 * 2500 + 4 * 2.8 * 0.3 * 100)) / 2,  # 20 x 5 at o = 0.7
        (-0.7 * 86 + math.sqrt(0.49 * 86 ** 2 + 4 * 2.8 * 0.3 * 120)) / 2,  # 3 x 40 at o = 0.7
    ], rtol=1e-12)
    assert gaussian_radius(np.array([10.0]), np.array([10.0]))[0] == pytest.approx(-14 + math.sqrt(280), rel=1e-12)
    for s, o in ((8.0, 0.25), (12.0, 0.5), (4.0, 0.9)):
        assert gaussian_radius(np.array([s]), np.array([s]), o)[0] == pytest.approx(2 * s * (math.sqrt(o) - o),
                                                                                      rel=1e-12)
    assert gaussian_radius(np.array([0.0]), np.array([30.0]), 0.7)[0] == 0.0


@pytest.mark.parametrize("o", [0.7, 0.3])
@pytest.mark.parametrize("cls_name", CLASSES3)
def test_heatmap_peak_radius_is_int_of_the_case_3_root_of_the_output_box(cls_name, o):
    """Where the radius is used (a non-truncated object, MonoFlex path): the Gaussian drawn into the
    object's class channel spans ``int(r)`` output pixels either side of the centre, ``r`` the case-3 root
    of the 2D box target in output pixels (``(box + pad) / 4``), with sigma ``(2 r + 1) / 6``; the
    ``min_overlap`` given is the one used (kills ``encode_targets`` 513)."""
    _, P, plane = load("000001")
    dims = {"Car": (1.5, 1.6, 3.9), "Pedestrian": (1.8, 0.6, 0.8), "Cyclist": (1.7, 0.6, 1.8)}[cls_name]
    obj = car(1.0, 12.0, ry=0.4, P=P, dims=dims)
    obj = KittiObject(cls_name, obj.truncated, obj.occluded, obj.alpha, obj.box2d, obj.dims, obj.location, obj.ry)
    t = encode_targets(objects_to_arrays([obj]), P, plane, (1242, 375), classes=CLASSES3,
                       filters=FilterConfig.lenient(), min_overlap=o)
    assert t["mask"][0] and not t["trunc"][0]
    k = CLASSES3.index(cls_name)
    box_out = (t["box2d"][0].astype(np.float64) + [19, 4, 19, 4]) / 4  # pad (19, 4) for 1242x375 on 1280x384
    h, w = box_out[3] - box_out[1], box_out[2] - box_out[0]
    r3 = (-2 * o * (h + w) + math.sqrt(4 * o * o * (h + w) ** 2 + 16 * o * (1 - o) * w * h)) / 2
    r = int(r3)
    assert r >= 2  # a non-trivial radius for each class at 12 m
    cx, cy = t["center"][0]
    heat = t["heatmap"][k]
    row, col = heat[cy], heat[:, cx]
    assert (np.nonzero(row)[0] == np.arange(cx - r, cx + r + 1)).all()
    assert (np.nonzero(col)[0] == np.arange(cy - r, cy + r + 1)).all()
    sigma = (2 * r + 1) / 6
    assert row[cx + r] == pytest.approx(math.exp(-r * r / (2 * sigma * sigma)), rel=1e-6)
    assert t["heatmap"][[i for i in range(3) if i != k]].max() == 0  # nothing in the other classes


def test_lenient_filters_are_monoflex_defaults():
    """``FilterConfig.lenient``: no occlusion / truncation / box-height / depth filter beyond z > 0 (kills
    its mutants 9 and 10, a 1 px minimum box height or a 1 m minimum depth)."""
    assert FilterConfig.lenient() == FilterConfig(max_occlusion=None, max_truncation=None, min_box_height=0.0,
                                                  min_depth=0.0, max_depth=math.inf)


@pytest.mark.parametrize("cx, cy", [(0, 0), (7, 4), (0, 4), (7, 0)])
def test_draw_gaussian_clipped_at_each_corner_is_the_kernels_part(cx, cy):
    """A radius-2 Gaussian centred on a corner of an 8 x 5 map is the matching 3 x 3 quarter of the 5 x 5
    kernel (kills ``draw_gaussian`` 22, a first row of 1, and 41, a wrong bottom bound of the slice)."""
    heat = np.zeros((5, 8), np.float32)
    draw_gaussian(heat, cx, cy, 2, 2)
    g = gaussian_kernel(2, 2)
    ys = slice(2, 5) if cy == 0 else slice(0, 3)
    xs = slice(2, 5) if cx == 0 else slice(0, 3)
    expect = np.zeros_like(heat)
    expect[max(cy - 2, 0):cy + 3, max(cx - 2, 0):cx + 3] = g[ys, xs]
    np.testing.assert_array_equal(heat, expect)
    assert heat[cy, cx] == 1.0


@pytest.mark.parametrize("cx, cy", [(-10, 2), (20, 2), (3, -10), (3, 20), (-3, 2), (10, 2)])
def test_draw_gaussian_outside_the_map_draws_nothing(cx, cy):
    """A centre 3 or more px beyond the 8 x 5 map (radius 2) leaves it unchanged, without an error
    (kills ``draw_gaussian`` 30: returning only when both ranges are empty)."""
    heat = np.zeros((5, 8), np.float32)
    draw_gaussian(heat, cx, cy, 2, 2)
    assert heat.max() == 0.0


def test_encode_targets_takes_torch_calibration_and_plane():
    """``P2`` and the plane may be torch tensors (float32 here): the targets equal those of the float64 numpy
    inputs rounded the same way (kills ``_as_numpy`` 1); a wrong shape is named in the error (8)."""
    from monocd.data.targets import _as_numpy
    labels, P, plane = load("000001")
    P32, plane32 = P.astype(np.float32), np.asarray(plane, np.float32)
    a = encode_targets(labels, P32.astype(np.float64), plane32.astype(np.float64), (1242, 375))
    b = encode_targets(labels, torch.from_numpy(P32), torch.from_numpy(plane32), (1242, 375))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    arr = _as_numpy(torch.tensor([1.0, 2.0, 3.0, 4.0]), (4,), "plane")
    assert arr.dtype == np.float64 and arr.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert _as_numpy(np.zeros(4, np.float32), (4,), "plane").dtype == np.float64
    with pytest.raises(ValueError, match=r"plane must have shape \(4,\), got \(3,\)"):
        _as_numpy(np.zeros(3), (4,), "plane")


def test_border_intersection_by_hand():
    """``border_intersection`` on a 100 x 50 image (border x = 0, x = 99, y = 0, y = 49) line by line,
    each crossing written out (t the line parameter from p towards q):

    - slanted from the left, p (-10, 20) q (0, 30): x = 0 at t = 1, y = 30 (kills ``p - t d``, 35);
    - from the right, p (150, 30) q (90, 30): x = 99, y = 30;
    - from above, p (40, -20) q (40, 10): y = 0, x = 40; from below, p (60, 80) q (60, 40): y = 49
      (the bottom edge at H - 1: 29, 30, 118);
    - through the corner (0, 49) from p (-10, 59): x = 0 at t = 1 (the first of the tied edges);
    - exactly eps = 1e-6 outside each side: still on the border (46, 49, 54, 57, 58), clipped onto it
      (107, 115, 117);
    - 0.5 px outside (x = -0.5, x = 100.5, y = 49.5) or passing the corner (-6.375, 49) / (106.375, 49):
      missed, ``found`` False, the point the x = 0 crossing clipped into the image (40, 42 - 45, 48, 51, 59,
      108); a line at y = 48.5 is found (60).
    Vertical and horizontal lines divide by zero: no floating-point warning may escape (12 - 15)."""
    import warnings

    eps = 1e-6
    lines = [  # p, q, point, edge, found
        ((-10, 20), (0, 30), (0, 30), 0, True),
        ((150, 30), (90, 30), (99, 30), 1, True),
        ((40, -20), (40, 10), (40, 0), 2, True),
        ((60, 80), (60, 40), (60, 49), 3, True),
        ((-10, 59), (0, 49), (0, 49), 0, True),
        ((-eps, -5), (-eps, 5), (0, 0), 2, True),  # x = -eps
        ((100 - 1 + eps, -5), (100 - 1 + eps, 5), (99, 0), 2, True),  # x = W - 1 + eps
        ((-1, -eps), (1, -eps), (0, 0), 0, True),  # y = -eps
        ((-1, 50 - 1 + eps), (1, 50 - 1 + eps), (0, 49), 0, True),  # y = H - 1 + eps
        ((-0.5, -5), (-0.5, 5), (0, 49), 0, False),  # x = 0 "crossing" at t = +inf: y = +inf, clipped
        ((100.5, -5), (100.5, 5), (0, 0), 0, False),  # t = -inf there: y = -inf, clipped
        ((-5, 49.5), (5, 49.5), (0, 49), 0, False),  # the x = 0 crossing (0, 49.5), clipped
        ((-10, 20), (-5, 60), (0, 49), 0, False),  # crosses y = 49 at x = -6.375; x = 0 at y = 100
        ((110, 20), (105, 60), (0, 49), 0, False),  # crosses y = 49 at x = 106.375; x = 0 at y = 900
        ((-10, 30), (-5, -10), (0, 0), 0, False),  # x = 0 at t = 2, y = -50
        ((-5, 48.5), (5, 48.5), (0, 48.5), 0, True),
    ]
    p = np.array([line[0] for line in lines], float)
    q = np.array([line[1] for line in lines], float)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        point, edge, found = border_intersection(p, q, (100, 50))
    assert edge.dtype == np.int64 and found.dtype == bool and point.shape == (len(lines), 2)
    for i, (_, _, pt, e, ok) in enumerate(lines):
        assert bool(found[i]) is ok, i
        assert int(edge[i]) == e, i
        np.testing.assert_allclose(point[i], pt, rtol=0, atol=1e-9, err_msg=str(i))
    # no line at all: empty results of the right shapes and dtypes (87, 103)
    point, edge, found = border_intersection(np.zeros((0, 2)), np.zeros((0, 2)), (100, 50))
    assert point.shape == (0, 2) and edge.shape == (0,) and found.shape == (0,)
    assert edge.dtype == np.int64 and found.dtype == bool


def test_encode_targets_integer_fields_are_int64_and_inputs_are_named_in_errors():
    """``pad``, ``image_size``, ``edge_len`` and ``center`` are int64 whatever the platform default (kills
    ``encode_targets`` 77, 79, 84, 86, 131, 133 and the ``center.astype(None)`` mutant); a P2 or plane
    of the wrong shape is named in the error (27, 33, 34, 38, 43, 44)."""
    labels, P, plane = load("000001")
    t = encode_targets(labels, P, plane, (1242, 375))
    for key in ("pad", "image_size", "edge_len", "center", "cls"):
        assert t[key].dtype == np.int64, key
    assert t["pad"].tolist() == [19, 4] and t["image_size"].tolist() == [1242, 375]
    with pytest.raises(ValueError, match=r"^P2 must have shape \(3, 4\), got \(3, 3\)$"):
        encode_targets(labels, P[:, :3], plane, (1242, 375))
    with pytest.raises(ValueError, match=r"^ground_plane must have shape \(4,\), got \(3,\)$"):
        encode_targets(labels, P, plane[:3], (1242, 375))


def test_encode_targets_passes_the_horizon_radius():
    """``horizon_radius`` reaches the horizon heatmap (kills ``encode_targets`` 106): radius 1 and 3 draw
    exactly what :func:`horizon_heatmap` draws with them."""
    from monocd.data.targets import horizon_heatmap as hh
    from monocd.geometry import Calibration, plane_to_horizon
    labels, P, plane = load("000001")
    k, b = (float(v) for v in plane_to_horizon(torch.as_tensor(plane, dtype=torch.float64),
                                               Calibration(torch.as_tensor(P, dtype=torch.float64))))
    for r in (1, 3):
        t = encode_targets(labels, P, plane, (1242, 375), horizon_radius=r)
        np.testing.assert_array_equal(t["horizon_heatmap"][0], hh(k, (b + 4 - k * 19) / 4, (320, 96), r))
    assert not np.array_equal(encode_targets(labels, P, plane, (1242, 375), horizon_radius=1)["horizon_heatmap"],
                              encode_targets(labels, P, plane, (1242, 375), horizon_radius=3)["horizon_heatmap"])


@pytest.mark.parametrize("field, value, filters", [
    ("occluded", 1, FilterConfig(max_occlusion=1)),  # kept at occlusion == max (202)
    ("truncated", 0.3, FilterConfig(max_truncation=0.3)),  # kept at truncation == max (206)
    ("z", 12.0, FilterConfig(min_depth=12.0)),  # kept at z == min_depth (217)
    ("z", 12.0, FilterConfig(max_depth=12.0)),  # kept at z == max_depth (218)
    ("box_height", 40.0, FilterConfig(min_box_height=40.0)),  # kept at box height == min (212)
])
def test_filters_keep_objects_exactly_at_their_limits(field, value, filters):
    """Spec §1.2: the strict filters drop ``occluded > max``, ``truncated > max``, box height ``< min`` and
    ``z`` outside ``[min, max]``: an object exactly at a limit is kept, one just past it is dropped."""
    _, P, plane = load("000001")
    base = car(1.0, 12.0, P=P)

    def with_value(v):
        o = base
        if field == "occluded":
            o = KittiObject("Car", 0.0, int(v), 0.0, o.box2d, o.dims, o.location, o.ry)
        elif field == "truncated":
            o = KittiObject("Car", float(v), 0, 0.0, o.box2d, o.dims, o.location, o.ry)
        elif field == "z":
            o = car(1.0, float(v), P=P)
        else:  # a label box of the given height (the encoder uses it for the height filter)
            x1, y1, x2, _ = o.box2d
            o = KittiObject("Car", 0.0, 0, 0.0, (x1, y1, x2, y1 + float(v)), o.dims, o.location, o.ry)
        return encode_targets(objects_to_arrays([o]), P, plane, (1242, 375), filters=filters)["mask"].sum()

    assert with_value(value) == 1
    past = {"occluded": value + 1, "truncated": value + 0.01, "box_height": value - 0.01,
            "z": value - 0.01 if filters.min_depth == value else value + 0.01}[field]
    assert with_value(past) == 0


def test_float32_labels_encode_like_float64_labels():
    """Label arrays in float32 are read as float64 (kills ``encode_targets`` 156 - 191, ``np.asarray(x,
    None)``): the targets equal those of the same values given in float64."""
    labels, P, plane = load("000001")
    lab32 = dataclasses.replace(labels, location=labels.location.astype(np.float32),
                                dims=labels.dims.astype(np.float32), ry=labels.ry.astype(np.float32),
                                box2d=labels.box2d.astype(np.float32), truncated=labels.truncated.astype(np.float32))
    lab64 = dataclasses.replace(labels, **{k: getattr(lab32, k).astype(np.float64)
                                           for k in ("location", "dims", "ry", "box2d", "truncated")})
    a = encode_targets(lab64, P, plane, (1242, 375), classes=CLASSES3)
    b = encode_targets(lab32, P, plane, (1242, 375), classes=CLASSES3)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_canvas_layout_limits_and_messages():
    """An image exactly the canvas size fits (kills ``canvas_layout`` 16, 17); a canvas whose width alone
    is not a multiple of the down ratio is refused with its size in the message (11, 14); the suggested
    canvas is rounded up to the down ratio in integers (28, 37)."""
    from monocd.data.targets import canvas_layout
    assert canvas_layout((1280, 384), (1280, 384), 4) == ((0, 0), (320, 96))
    with pytest.raises(MonocdError, match=r"^canvas 1282x384 must be a multiple of the down ratio 4$"):
        canvas_layout((1242, 375), (1282, 384), 4)
    with pytest.raises(MonocdError, match=r"at least 1301x390 \(multiples of 4, e\.g\. 1304x392\)$"):
        canvas_layout((1301, 390), (1280, 384), 4)


def test_valid_region_and_edge_loop_by_hand():
    """``valid_region`` of a 255 x 77 image at pad (0, 0), ratio 4: (0, 0, 254 // 4, 76 // 4) = (0, 0, 63, 19),
    integers (kills 7, 10, 16); at pad (19, 4) of 1242 x 375: (ceil(19/4), ceil(4/4), 1260 // 4, 378 // 4).
    A one-pixel valid region has an edge loop of one point and length 0 (``edge_indices`` 97)."""
    from monocd.data.targets import valid_region
    r = valid_region((255, 77), (0, 0), 4)
    assert r == (0, 0, 63, 19) and all(type(v) is int for v in r)
    r = valid_region((1242, 375), (19, 4), 4)
    assert r == (5, 1, 315, 94) and all(type(v) is int for v in r)
    loop, n = edge_indices((1, 1), (0, 0), 4, (1, 1))
    assert n == 0 and loop.dtype == np.int64 and loop.tolist() == [[0, 0], [0, 0], [0, 0], [0, 0]]


def test_horizon_heatmap_default_radius_absent_and_far_lines():
    """Radius 2 by default (kills ``horizon_heatmap`` 1); a line with a NaN intercept or slope is absent
    (9); a line 1e30 px above or below the map draws nothing and casts no NaN / overflow (23, 24)."""
    import warnings
    np.testing.assert_array_equal(horizon_heatmap(0.1, 5.0, (40, 12)), horizon_heatmap(0.1, 5.0, (40, 12), 2))
    assert not np.array_equal(horizon_heatmap(0.1, 5.0, (40, 12)), horizon_heatmap(0.1, 5.0, (40, 12), 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k, b in ((0.0, math.nan), (math.nan, 3.0), (0.0, 1e30), (0.0, -1e30)):
            assert horizon_heatmap(k, b, (40, 12)).max() == 0.0, (k, b)


def _cut_car(P, box2d, truncated):
    """The car of ``test_centre_outside_image_uses_border_intersection`` (projected centre left of the
    image, so its label box is the 2D box) with the given label box and truncation."""
    o = car(-5.6, 6.0, ry=0.3, P=P)
    return KittiObject("Car", truncated, 0, 0.0, box2d, o.dims, o.location, o.ry)


@pytest.mark.parametrize("box2d, truncated, kept", [
    ((0.0, 150.0, 30.0, 170.0), 0.9, False),  # truncation == 0.9 and smaller side == 20: dropped (304, 315)
    ((0.0, 150.0, 30.0, 170.0), 0.89, True),  # truncation under 0.9: kept
    ((5.0, 150.0, 20.0, 190.0), 0.95, False),  # 15 wide, 40 high: dropped (309, 310)
    ((5.0, 150.0, 45.0, 165.0), 0.95, False),  # 40 wide, 15 high: dropped (312, 314)
    ((100.0, 150.0, 160.0, 200.0), 0.95, True),  # 60 x 50: kept (311: x2 - y1 = 10)
    ((0.0, 150.0, 30.0, 170.01), 0.99, True),  # smaller side 20.01: kept
])
def test_annotation_filter_of_cut_boxes(box2d, truncated, kept):
    """Spec §1.2 step 5: an object with ``truncated >= 0.9`` whose 2D box has a side ``<= 20`` px is
    dropped (kills ``encode_targets`` 299, 301, 304, 309 - 315), by hand per box; the strict and lenient
    filters apply it alike."""
    _, P, plane = load("000001")
    t = encode_targets(objects_to_arrays([_cut_car(P, box2d, truncated)]), P, plane, (1242, 375),
                       filters=FilterConfig.lenient())
    assert bool(t["mask"][0]) is kept
    if kept:
        np.testing.assert_allclose(t["box2d"][0], box2d, atol=1e-4)  # the label box is the target box


def test_boundary_heatmap_ratio_defaults_to_one_half():
    """A truncated object's Gaussian is 1-D along its border with radius ``int(0.5 * extent)`` by default
    (kills ``encode_targets`` 3, a default of 1.5): the default equals ``heatmap_ratio=0.5`` and differs
    from 1.5."""
    _, P, plane = load("000001")
    labels = objects_to_arrays([car(-5.6, 6.0, ry=0.3, P=P)])
    default = encode_targets(labels, P, plane, (1242, 375))
    np.testing.assert_array_equal(default["heatmap"], encode_targets(labels, P, plane, (1242, 375),
                                                                     heatmap_ratio=0.5)["heatmap"])
    wide = encode_targets(labels, P, plane, (1242, 375), heatmap_ratio=1.5)["heatmap"]
    assert (wide > 0).sum() > (default["heatmap"] > 0).sum() > 1


def test_consider_outside_false_drops_cut_objects_and_anno_drops_stay_dropped():
    """With ``consider_outside=False`` the car whose projected centre is left of the image is dropped
    (kills ``encode_targets`` 372); with the default a cut car dropped by the annotation filter is not
    revived by its in-image box centre (373)."""
    _, P, plane = load("000001")
    labels = objects_to_arrays([car(-5.6, 6.0, ry=0.3, P=P)])
    assert encode_targets(labels, P, plane, (1242, 375), filters=FilterConfig.lenient())["mask"].sum() == 1
    strict = dataclasses.replace(FilterConfig.lenient(), consider_outside=False)
    assert encode_targets(labels, P, plane, (1242, 375), filters=strict)["mask"].sum() == 0
    small = objects_to_arrays([_cut_car(P, (5.0, 150.0, 20.0, 190.0), 0.95)])
    assert encode_targets(small, P, plane, (1242, 375), filters=FilterConfig.lenient())["mask"].sum() == 0


def test_a_far_pedestrian_with_radius_under_one_is_a_single_peak():
    """A pedestrian at 60 m has an output box of about 1.7 x 4.4 px: its case-3 root is under 1, so the
    radius is 0 and the heatmap holds the peak pixel alone (kills ``encode_targets`` 506, a minimum radius
    of 1)."""
    _, P, plane = load("000001")
    o = car(1.0, 60.0, P=P, dims=(1.8, 0.6, 0.8))
    o = KittiObject("Pedestrian", 0.0, 0, 0.0, o.box2d, o.dims, o.location, o.ry)
    t = encode_targets(objects_to_arrays([o]), P, plane, (1242, 375), classes=CLASSES3,
                       filters=FilterConfig.lenient())
    b = (t["box2d"][0].astype(np.float64) + [19, 4, 19, 4]) / 4
    h, w = b[3] - b[1], b[2] - b[0]
    r3 = (-1.4 * (h + w) + math.sqrt(1.96 * (h + w) ** 2 + 16 * 0.7 * 0.3 * w * h)) / 2
    assert 0 < r3 < 1
    assert (t["heatmap"] > 0).sum() == 1 and t["heatmap"][1].max() == 1.0


def test_truncated_car_gaussian_is_vertical_with_half_the_box_extent():
    """Spec §1.5: the car cut by the left border gets a 1-D Gaussian along that border, radius
    ``ry = int(0.5 min(cy - y1, y2 - cy))`` of its output box (rx set to 0): the nonzero heat is the centre
    column, rows cy - ry .. cy + ry. (The centre sits on the border, so the extent towards it is under one
    output pixel and rx is 0 already: mutants of the rx arithmetic and of the 1-D switch, ``encode_targets``
    530 - 563, survive this test; they need a box reaching past the border.)"""
    _, P, plane = load("000001")
    t = encode_targets(objects_to_arrays([car(-5.6, 6.0, ry=0.3, P=P)]), P, plane, (1242, 375))
    assert t["trunc"][0]
    cx, cy = (int(v) for v in t["center"][0])
    b = (t["box2d"][0].astype(np.float64) + [19, 4, 19, 4]) / 4
    ry = int(0.5 * min(cy - b[1], b[3] - cy))
    assert ry >= 2
    rows, cols = np.nonzero(t["heatmap"][0])
    assert set(cols.tolist()) == {cx}
    assert rows.tolist() == list(range(cy - ry, cy + ry + 1))
