"""The synthetic scene generator: labels agree with what is rendered, KITTI's definitions, determinism."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from monocd.data.kitti import read_calib, read_label, read_plane, read_split
from monocd.data.synthetic import (
    KITTI_IMAGE_SIZE,
    frame_rng,
    generate_dataset,
    render_frame,
    sample_plane,
    split_ids,
)
from monocd.errors import MonocdError
from monocd.geometry import Calibration, alpha_from_ry, bev_corners, box_corners, plane_to_horizon, plane_y

SIZE = (621, 188)  # half KITTI: objects are big enough for pixel checks, frames take a few ms


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


@pytest.fixture(scope="module")
def frames():
    return [render_frame(frame_rng(11, i), SIZE) for i in range(6)]


def _projected(frame, obj) -> tuple[np.ndarray, np.ndarray]:
    corners = box_corners(_t(obj.location), _t(obj.dims), _t(obj.ry))
    uv, depth = Calibration(_t(frame.p2)).project(corners)
    return uv.numpy(), depth.numpy()


def _labelled(frame):
    return [(n, o) for n, o in enumerate(frame.objects) if o.type != "DontCare"]


def test_plane_y_puts_points_on_the_plane():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = rng.normal(size=3)
        n[1] = -abs(n[1]) - 0.5
        plane = np.append(n / np.linalg.norm(n), rng.uniform(1, 2))
        x, z = rng.uniform(-20, 20), rng.uniform(1, 80)
        y = float(plane_y(_t(plane), _t(x), _t(z)))
        assert abs(plane @ np.array([x, y, z, 1.0])) < 1e-9


def test_frames_have_objects_of_every_class(frames):
    types = {o.type for f in frames for o in f.objects}
    assert {"Car", "Pedestrian", "Cyclist"} <= types
    assert all(f.image.shape == (SIZE[1], SIZE[0], 3) and f.image.dtype == np.uint8 for f in frames)


def test_label_boxes_cover_their_rendered_objects(frames):
    """The object's pixels in the id mask lie inside its 2D box; unoccluded, untruncated objects fill it."""
    checked_tight = 0
    for f in frames:
        # every object that shows at all is labelled (as itself or as a DontCare region)
        shown = {int(v) for v in np.unique(f.mask) if 0 < v < 200}
        assert len(f.mask_ids) == len(f.objects) and shown == set(f.mask_ids)
        for n, o in _labelled(f):
            ys, xs = np.nonzero(f.mask == f.mask_ids[n])
            assert len(xs) > 0, o
            x1, y1, x2, y2 = o.box2d
            assert xs.min() >= x1 - 1 and xs.max() <= x2 + 1 and ys.min() >= y1 - 1 and ys.max() <= y2 + 1
            if o.truncated == 0 and o.occluded == 0:
                uv, _ = _projected(f, o)
                # the label's 3D box projects onto its 2D box (labels are written with 2 decimals)
                np.testing.assert_allclose(np.r_[uv.min(0), uv.max(0)], o.box2d, atol=0.6)
            if o.truncated == 0 and f.visible_fraction[n] == 1.0:
                # and the rendered object spans it when nothing hides any of it
                assert abs(xs.min() - x1) <= 1.5 and abs(xs.max() - x2) <= 1.5
                assert abs(ys.min() - y1) <= 1.5 and abs(ys.max() - y2) <= 1.5
                checked_tight += 1
    assert checked_tight >= 5


def test_alpha_truncation_occlusion_follow_kitti_definitions(frames):
    levels = set()
    for f in frames:
        W, H = SIZE
        for n, o in _labelled(f):
            x, _, z = o.location
            assert o.alpha == pytest.approx(float(alpha_from_ry(_t(o.ry), _t(x), _t(z))), abs=0.011)
            uv, _ = _projected(f, o)
            inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
            hull = cv2.convexHull(uv.astype(np.float32))
            area = cv2.contourArea(hull)
            rect = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], np.float32)
            clipped, _ = cv2.intersectConvexConvex(hull, rect)
            assert o.truncated == pytest.approx(1 - clipped / area, abs=0.011)
            if inside.all():
                assert o.truncated == 0
            else:  # a truncated object's 2D box reaches the border
                assert min(o.box2d[0], o.box2d[1]) < 0.01 or o.box2d[2] > W - 1.01 or o.box2d[3] > H - 1.01
            # occlusion from an independent silhouette: the convex hull of the projected corners
            sil = np.zeros((H, W), np.uint8)
            cv2.fillConvexPoly(sil, np.round(hull * 16).astype(np.int32), 1, cv2.LINE_8, shift=4)
            n_sil = max(np.count_nonzero(sil), 1)
            hidden = 1 - np.count_nonzero(f.mask == f.mask_ids[n]) / n_sil
            # the two rasterisations may differ on boundary pixels: allow half the boundary's share
            slack = 0.01 + 0.5 * cv2.arcLength(hull, True) / n_sil
            lo, hi = {0: (-1.0, 0.1), 1: (0.1, 0.5), 2: (0.5, 0.9)}[o.occluded]
            assert lo - slack <= hidden <= hi + slack, (o, hidden, slack)
            # exactly, with the generator's own pixel count (checked against ours above within the slack)
            own = 1 - f.visible_fraction[n]
            assert abs(own - hidden) <= slack and lo <= own < hi or (o.occluded == 2 and own == hi)
            levels.add(o.occluded)
    assert levels == {0, 1, 2}


def test_dontcare_marks_small_or_far_objects(frames):
    min_h = 15.0 * SIZE[1] / KITTI_IMAGE_SIZE[1]
    for f in frames:
        for o in f.objects:
            if o.type == "DontCare":
                assert o.location == (-1000.0, -1000.0, -1000.0) and o.occluded == -1
            else:
                assert o.box2d[3] - o.box2d[1] >= min_h and 3.0 <= o.location[2] <= 65.0


def test_objects_do_not_interpenetrate(frames):
    for f in frames:
        objs = [o for _, o in _labelled(f)]
        polys = [Polygon(bev_corners(_t(o.location[0]), _t(o.location[2]), _t(o.dims[1]), _t(o.dims[2]),
                                     _t(o.ry)).numpy()) for o in objs]
        for a, b in itertools.combinations(polys, 2):
            assert a.intersection(b).area < 1e-6


def test_camera_and_plane_are_kitti_like(frames):
    sx, sy = SIZE[0] / KITTI_IMAGE_SIZE[0], SIZE[1] / KITTI_IMAGE_SIZE[1]
    for f in frames:
        a, b, c, d = f.plane
        assert np.linalg.norm(f.plane[:3]) == pytest.approx(1.0) and b < 0 and 1.55 <= d <= 1.75
        assert abs(math.degrees(math.asin(a))) <= 2.0 + 1e-9 and abs(math.degrees(math.atan2(c, -b))) <= 3.0 + 1e-9
        assert 690 * sx < f.p2[0, 0] < 735 * sx and 690 * sy < f.p2[1, 1] < 735 * sy
        assert f.p2[0, 3] > 0 and f.p2[1, 3] < 0 and f.p2[2, 3] > 0  # KITTI's translation column signs
        k, bh = (float(v) for v in plane_to_horizon(_t(f.plane), Calibration(_t(f.p2))))
        assert (k, bh) == pytest.approx(f.horizon)
        assert 0 < bh < SIZE[1]


def test_horizon_splits_sky_and_ground(frames):
    """Far below the horizon background pixels are ground-coloured (green-ish / grey), far above sky-blue."""
    for f in frames:
        k, b = f.horizon
        H, W = f.mask.shape
        u = np.arange(W)
        v_h = k * u + b
        vv = np.arange(H)[:, None]
        far_below = (vv > v_h[None] + 0.25 * H) & (f.mask == 0)
        near_top = (vv < 4) & (vv < v_h[None] - 40)
        img = f.image.astype(int)
        assert (img[..., 0][near_top] > img[..., 2][near_top]).mean() > 0.95  # sky: blue > red
        assert far_below.sum() > 0
        assert (img[..., 0][far_below] - img[..., 2][far_below] < 60).mean() > 0.95  # no sky below


def test_bottom_centres_lie_on_the_written_plane(tmp_path: Path):
    generate_dataset(tmp_path, frames=3, seed=5, size=(320, 96), val_fraction=0.34)
    root = tmp_path / "training"
    n = 0
    for fid in read_split(tmp_path / "ImageSets" / "trainval.txt"):
        plane = read_plane(root / "planes" / f"{fid}.txt")
        for o in read_label(root / "label_2" / f"{fid}.txt"):
            if o.type != "DontCare":
                assert abs(plane @ np.array([*o.location, 1.0])) < 0.01  # 2-decimal labels
                n += 1
    assert n > 0


def test_dataset_layout_is_readable_by_the_kitti_readers(tmp_path: Path):
    summary = generate_dataset(tmp_path, frames=5, seed=1, size=(320, 96), val_fraction=0.4)
    train = read_split(tmp_path / "ImageSets" / "train.txt")
    val = read_split(tmp_path / "ImageSets" / "val.txt")
    assert sorted(train + val) == read_split(tmp_path / "ImageSets" / "trainval.txt") == [f"{i:06d}" for i in range(5)]
    assert len(val) == 2 and not set(train) & set(val)
    assert summary["frames"] == 5
    for fid in train + val:
        img = cv2.imread(str(tmp_path / "training" / "image_2" / f"{fid}.png"))
        assert img.shape == (96, 320, 3)
        assert read_calib(tmp_path / "training" / "calib" / f"{fid}.txt")["P2"].shape == (3, 4)
        read_label(tmp_path / "training" / "label_2" / f"{fid}.txt")


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_the_same_bytes(tmp_path: Path):
    generate_dataset(tmp_path / "a", frames=3, seed=9, size=(320, 96))
    generate_dataset(tmp_path / "b", frames=3, seed=9, size=(320, 96), workers=2)
    generate_dataset(tmp_path / "c", frames=3, seed=10, size=(320, 96))
    a, b, c = (_tree_bytes(tmp_path / x) for x in "abc")
    assert len(a) == 3 * 4 + 3 and a == b
    assert a["training/image_2/000000.png"] != c["training/image_2/000000.png"]


def test_tilt_bounds_the_road_plane_without_changing_the_draws():
    for i in range(20):
        default = sample_plane(frame_rng(7, i))
        flat = sample_plane(frame_rng(7, i), (0.0, 0.0))
        mild = sample_plane(frame_rng(7, i), (1.0, 0.5))
        assert flat[:3] == pytest.approx([0.0, -1.0, 0.0]) and flat[3] == default[3] == mild[3]
        a, b, c, _ = mild
        assert abs(math.degrees(math.asin(a))) <= 0.5 + 1e-9 and abs(math.degrees(math.atan2(c, -b))) <= 1.0 + 1e-9
        # the same uniform draws, scaled: the pitch of the mild plane is a third of the default's
        assert math.atan2(mild[2], -mild[1]) == pytest.approx(math.atan2(default[2], -default[1]) / 3, abs=1e-9)
    frame = render_frame(frame_rng(0, 1), SIZE, tilt_deg=(0.0, 0.0))
    assert frame.plane[:3] == pytest.approx([0.0, -1.0, 0.0])
    assert frame.horizon[0] == pytest.approx(0.0, abs=1e-9)  # a level road: a level horizon


def test_split_and_argument_errors():
    train, val = split_ids(10, 0, 0.2)
    assert len(val) == 2 and len(train) == 8
    assert split_ids(2, 0, 0.01)[1] and split_ids(2, 0, 0.99)[0]
    with pytest.raises(MonocdError):
        split_ids(10, 0, 1.5)
    with pytest.raises(MonocdError):
        render_frame(frame_rng(0, 0), (8, 8))
    with pytest.raises(MonocdError):
        render_frame(frame_rng(0, 0), SIZE, classes=("Tram",))


def test_synth_command_writes_the_dataset(tmp_path: Path, capsys):
    from monocd.cli import main

    assert main(["synth", "--out", str(tmp_path), "--frames", "2", "--seed", "3", "--size", "256x80"]) == 0
    assert (tmp_path / "training" / "planes" / "000001.txt").is_file()
    assert '"frames": 2' in capsys.readouterr().out
    assert main(["synth", "--out", str(tmp_path), "--frames", "2", "--size", "256by80"]) == 2
    assert main(["synth", "--out", str(tmp_path / "flat"), "--frames", "1", "--size", "256x80", "--tilt", "0,0"]) == 0
    assert read_plane(tmp_path / "flat" / "training" / "planes" / "000000.txt")[:3] == pytest.approx([0, -1, 0])
    assert main(["synth", "--out", str(tmp_path), "--frames", "2", "--tilt", "3"]) == 2
    assert "--tilt" in capsys.readouterr().err


def test_painter_order_uses_the_separating_line_not_the_centre_distance():
    """A long wall along z at x = 2 hides a box at (4, 12) whose centre is nearer than the wall's."""
    from monocd.data.synthetic import _depth_order

    wall = bev_corners(_t(2.0), _t(15.0), _t(1.0), _t(20.0), _t(-math.pi / 2)).numpy()  # x 1.5..2.5, z 5..25
    box = bev_corners(_t(4.0), _t(12.0), _t(0.6), _t(0.6), _t(0.0)).numpy()
    assert wall[:, 0].max() == pytest.approx(2.5) and wall[:, 1].min() == pytest.approx(5.0)
    uv = [np.array([[0.0, 0.0], [10.0, 10.0]])] * 2  # overlapping in the image
    dist = np.array([math.hypot(2, 15), math.hypot(4, 12)])
    assert _depth_order(np.stack([wall, box]), dist, uv) == [1, 0]  # box first, the wall drawn over it
    assert _depth_order(np.stack([box, wall]), dist[::-1], uv) == [0, 1]
    far = bev_corners(_t(0.0), _t(40.0), _t(1.6), _t(4.0), _t(0.0)).numpy()
    assert _depth_order(np.stack([far, box]), np.array([40.0, 12.6]), uv) == [0, 1]
