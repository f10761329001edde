"""Drawing: boxes land where the geometry projects them, odd inputs do not break, `monocd show` writes PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from monocd.cli import main
from monocd.commands.show import show_frame
from monocd.data.kitti import KittiObject, objects_to_arrays, read_p2
from monocd.data.synthetic import generate_dataset
from monocd.geometry import Calibration, box_keypoints
from monocd.viz import CLASS_COLOURS, draw_bev, draw_front, draw_horizon, frame_view, side_by_side
from monocd.viz.scene import MIN_BEV_SIZE

P2 = np.array([[700.0, 0, 600, 45], [0, 700, 180, -0.3], [0, 0, 1, 0.005]])


def _car(x=0.0, y=1.6, z=20.0, ry=0.3, type="Car") -> KittiObject:
    return KittiObject(type, 0.0, 0, 0.0, (0, 0, 10, 10), (1.5, 1.6, 3.9), (x, y, z), ry)


def test_draw_front_marks_the_projected_bottom_centre():
    img = np.zeros((375, 1242, 3), np.uint8)
    obj = _car()
    out = draw_front(img, [obj], P2)
    assert out.shape == img.shape and out is not img and img.max() == 0
    kp = box_keypoints(torch.tensor(obj.location), torch.tensor(obj.dims), torch.tensor(obj.ry))
    uv, _ = Calibration(torch.tensor(P2)).project(kp)
    u, v = np.round(uv[8].numpy()).astype(int)
    assert tuple(out[v, u]) == (0, 0, 255)  # bottom centre: red dot
    u, v = np.round(uv[0].numpy()).astype(int)
    assert tuple(out[v, u]) == CLASS_COLOURS["Car"]  # corner dot in the class colour


def test_draw_front_survives_boxes_behind_and_beside_the_camera():
    img = np.zeros((100, 300, 3), np.uint8)
    objs = [_car(z=0.5), _car(z=-10.0), _car(x=-30, z=2.0), _car(type="Pedestrian"),
            KittiObject("DontCare", -1, -1, -10, (5, 5, 50, 40), (-1, -1, -1), (-1000, -1000, -1000), -10)]
    out = draw_front(img, objs, P2, horizon=(0.01, 50.0), box2d=True, scores=True)
    assert out.shape == img.shape and out.any()
    assert draw_front(img, [], P2).max() == 0
    assert draw_front(img, None, P2).max() == 0


def test_draw_horizon_follows_the_line():
    img = np.zeros((100, 200, 3), np.uint8)
    draw_horizon(img, 0.1, 30.0, colour=(0, 255, 0), thickness=1, label=None)
    for u in (20, 100, 180):
        v = int(round(0.1 * u + 30))
        assert img[v - 1: v + 2, u, 1].max() > 100
    assert img[90:, :, 1].max() == 0


def test_draw_bev_places_boxes_in_metres():
    gt = objects_to_arrays([_car(x=0.0, z=40.0, ry=0.0)])
    dt = objects_to_arrays([_car(x=10.0, z=20.0)])
    bev = draw_bev(gt, dt, size=(401, 401), x_range=(-40, 40), z_range=(0, 80), p2=P2, image_width=1242)
    assert bev.shape == (401, 401, 3)
    # x = 0, z = 40 is the centre pixel; the heading tick starts there
    assert tuple(bev[200, 200]) == CLASS_COLOURS["Car"]
    # the detection at x = 10, z = 20 is outlined in the detection colour around (250, 300)
    patch = bev[290:311, 240:261].reshape(-1, 3)
    assert (np.abs(patch.astype(int) - (60, 60, 255)).sum(1) < 60).any()


def test_side_by_side_pads_to_the_tallest():
    a, b = np.zeros((10, 20, 3), np.uint8), np.full((30, 5), 7, np.uint8)
    out = side_by_side(a, b, gap=2)
    assert out.shape == (30, 27, 3) and (out[:, 22:] == 7).all() and (out[10:, :20] == 255).all()


def test_frame_view_size():
    img = np.zeros((96, 320, 3), np.uint8)
    assert frame_view(img, [_car()], P2).shape == (MIN_BEV_SIZE, 320 + 4 + MIN_BEV_SIZE, 3)
    assert frame_view(img, [_car()], P2, scale=2.0, dt=[_car(x=1.0)]).shape == (MIN_BEV_SIZE, 640 + 4 + MIN_BEV_SIZE, 3)


def test_show_on_the_real_fixtures(kitti_root: Path, tmp_path: Path):
    for fid, (w, _h) in (("000000", (1224, 370)), ("000002", (1242, 375))):
        out = tmp_path / f"{fid}.png"
        assert show_frame(kitti_root, fid, out) == (w + 4 + MIN_BEV_SIZE, MIN_BEV_SIZE)
        png = cv2.imread(str(out))
        assert png.shape == (MIN_BEV_SIZE, w + 4 + MIN_BEV_SIZE, 3)
        # the horizon of the planes file is drawn: yellow pixels near v = b (165-188 px, fixtures README)
        col = png[150:200, 300].astype(int)
        assert ((col[:, 0] < 90) & (col[:, 1] > 200) & (col[:, 2] > 200)).any()
    assert read_p2(kitti_root / "training" / "calib" / "000000.txt").shape == (3, 4)


def test_show_command_on_synthetic_frames(tmp_path: Path, capsys):
    generate_dataset(tmp_path / "ds", frames=1, seed=2, size=(320, 96))
    out = tmp_path / "view.png"
    assert main(["show", str(tmp_path / "ds"), "--id", "0", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    # 96-row images are shown 4x enlarged (384 rows) beside a 400 x 400 bird's-eye view
    assert cv2.imread(str(out)).shape == (MIN_BEV_SIZE, 1280 + 4 + MIN_BEV_SIZE, 3)


def test_show_names_the_missing_file(tmp_path: Path, kitti_root: Path, capsys):
    assert main(["show", str(kitti_root), "--id", "000009", "--out", str(tmp_path / "x.png")]) == 2
    assert "000009.png" in capsys.readouterr().err
    assert main(["show", str(tmp_path), "--id", "0", "--out", str(tmp_path / "x.png")]) == 2


def test_show_without_labels_or_planes(kitti_root: Path, tmp_path: Path):
    """A `testing/`-style frame (image and calib only) is drawn without boxes or horizon."""
    test = tmp_path / "testing"
    for sub, ext in (("image_2", "png"), ("calib", "txt")):
        (test / sub).mkdir(parents=True)
        (test / sub / f"000001.{ext}").write_bytes((kitti_root / "training" / sub / f"000001.{ext}").read_bytes())
    out = tmp_path / "t.png"
    assert show_frame(tmp_path, "1", out, split="testing") == (1242 + 4 + MIN_BEV_SIZE, MIN_BEV_SIZE)
    png = cv2.imread(str(out))
    col = png[150:200, 300].astype(int)
    assert not ((col[:, 0] < 90) & (col[:, 1] > 200) & (col[:, 2] > 200)).any()  # no horizon line


def test_heatmap_overlay_is_aligned_with_the_image():
    from monocd.viz import heatmap_to_image, overlay_heatmap

    heat = np.zeros((96, 320), np.float32)
    heat[50, 100] = 1.0  # output pixel (100, 50) = padded (400, 200) = image (381, 196) with pad (19, 4)
    up = heatmap_to_image(heat, (1242, 375), pad=(19, 4))
    assert up.shape == (375, 1242)
    assert np.unravel_index(np.argmax(up), up.shape) == (196, 381) and up.max() == 1.0
    img = np.full((375, 1242, 3), 100, np.uint8)
    out = overlay_heatmap(img, heat, pad=(19, 4))
    assert (out[0, 0] == 100).all() and not (out[196, 381] == 100).all()
