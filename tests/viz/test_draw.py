"""Drawing: boxes land where the geometry projects them, odd inputs do not break, `monocd show` writes PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from monocd.cli import main
from monocd.commands.show import show_frame
from monocd.data.kitti import KittiObject, objects_to_arrays, read_p2
from monocd.data.synthetic import generate_dataset
from monocd.geometry import Calibration, box_keypoints
from monocd.viz import CLASS_COLOURS, draw_bev, draw_front, draw_horizon, frame_view, side_by_side
from monocd.viz.common import DETECTION_COLOUR, HORIZON_COLOUR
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
    assert (np.abs(patch.astype(int) - DETECTION_COLOUR).sum(1) < 60).any()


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
        # the horizon of the planes file is drawn: cyan pixels near v = b (165-188 px, fixtures README)
        col = png[150:200, 300].astype(int)
        assert (np.abs(col - HORIZON_COLOUR).max(1) < 60).any()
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
    assert not (np.abs(col - HORIZON_COLOUR).max(1) < 60).any()  # no horizon line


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


# ---------------------------------------------------------------------------------------------------------
# what a reader needs: scales, titles, legends, distinct colours
@pytest.fixture()
def texts(monkeypatch):
    """Every ``cv2.putText`` call as ``(text, font scale)``."""
    drawn: list[tuple[str, float]] = []
    put = cv2.putText

    def record(img, text, org, font, scale, *args, **kw):
        drawn.append((text, float(scale)))
        return put(img, text, org, font, scale, *args, **kw)

    monkeypatch.setattr(cv2, "putText", record)
    return drawn


def _lab(bgr) -> np.ndarray:
    return cv2.cvtColor(np.array([[bgr]], np.float32) / 255, cv2.COLOR_BGR2Lab)[0, 0]


def test_every_colour_a_legend_can_show_is_distinct():
    """Class colours, the detection colour, the horizon and the unknown-type colour differ by >= 34 in CIELAB
    (the old Car amber and horizon yellow differed by 32 and looked alike as legend swatches; the closest
    pair now differs by 35)."""
    from monocd.viz.common import DEFAULT_COLOUR

    palette = {**CLASS_COLOURS, "detection": DETECTION_COLOUR, "horizon": HORIZON_COLOUR, "unknown": DEFAULT_COLOUR}
    names = list(palette)
    close = [(a, b, round(float(np.linalg.norm(_lab(palette[a]) - _lab(palette[b]))), 1))
             for i, a in enumerate(names) for b in names[i + 1:]
             if np.linalg.norm(_lab(palette[a]) - _lab(palette[b])) < 34]
    assert close == []


def test_bev_has_readable_distance_and_lateral_ticks(texts):
    draw_bev([_car(z=30.0)], size=(400, 400))
    labels = {t: sc for t, sc in texts}
    # distances every 10 m up the left edge (not 0 m and not the top edge's 80 m), lateral every 20 m
    assert {f"{z} m" for z in range(10, 80, 10)} <= set(labels) and "80 m" not in labels
    assert {"-40 m", "-20 m", "+20 m", "+40 m"} <= set(labels) and "+0 m" not in labels
    assert min(labels[t] for t in ("10 m", "+20 m")) >= 0.6  # the old ticks were 0.35: unreadable once scaled
    texts.clear()
    draw_bev([_car(z=30.0)], size=(800, 800))
    big = dict(texts)
    assert big["10 m"] == pytest.approx(2 * labels["10 m"], rel=0.05)  # sized to the panel


def test_bev_ticks_are_where_their_metres_are():
    """The "+20 m" label is centred on the x = 20 m grid line and the "40 m" one sits just above z = 40 m."""
    bev = draw_bev(None, size=(401, 401), x_range=(-40, 40), z_range=(0, 80))
    # dark label boxes (30, 30, 30) over the grid: the grid line x = +20 m (column 300) is covered near the
    # bottom by its label, and the line z = 40 m (row 200) is free just below the "40 m" label
    assert (bev[392, 300] != (70, 70, 70)).any() and (bev[150, 300] == (70, 70, 70)).all()
    assert (bev[200, 10] == (70, 70, 70)).all() and (bev[194, 10] != (70, 70, 70)).any()


def test_legend_entries_name_what_is_drawn():
    from monocd.viz.legend import legend_entries

    got = legend_entries(["Cyclist", "DontCare", "Car", "Car", "Gizmo"], detections=True, horizon="horizon (predicted)")
    assert got == [("Car", CLASS_COLOURS["Car"]), ("Cyclist", CLASS_COLOURS["Cyclist"]), ("Gizmo", (255, 0, 255)),
                   ("detection (any class)", DETECTION_COLOUR), ("horizon (predicted)", HORIZON_COLOUR)]
    assert legend_entries([]) == []


def test_show_has_a_titled_bev_with_scales_and_a_class_legend(kitti_root: Path, tmp_path: Path, texts):
    """Frame 000001 holds a Car, a Truck and a Cyclist (and DontCare boxes): each is in the legend, drawn in
    its class colour on the bird's-eye view, with the horizon of the planes file."""
    out = tmp_path / "v.png"
    show_frame(kitti_root, "000001", out)
    drawn = [t for t, _ in texts]
    for text in ("bird's-eye view", "Car", "Truck", "Cyclist", "horizon (planes file)", "10 m", "+20 m"):
        assert text in drawn, text
    assert "DontCare" not in drawn
    png = cv2.imread(str(out))
    bev = png[:, -MIN_BEV_SIZE:].reshape(-1, 3)
    legend = png[:110, -MIN_BEV_SIZE - 4 - 260: -MIN_BEV_SIZE - 4].reshape(-1, 3)  # the front view's top right
    for name in ("Car", "Truck", "Cyclist"):
        assert (bev == np.array(CLASS_COLOURS[name], np.uint8)).all(-1).sum() > 20, name
        assert (legend == np.array(CLASS_COLOURS[name], np.uint8)).all(-1).sum() > 20, name
    assert (legend == np.array(HORIZON_COLOUR, np.uint8)).all(-1).sum() > 20


def test_frame_view_draws_detections_in_the_detection_colour_with_class_and_score(texts):
    img = np.full((375, 1242, 3), 128, np.uint8)
    dt = [KittiObject("Pedestrian", 0.0, 0, 0.0, (0, 0, 10, 10), (1.7, 0.6, 0.8), (2.0, 1.6, 15.0), 0.0, 0.75)]
    view = frame_view(img, None, P2, dt=dt)
    drawn = [t for t, _ in texts]
    assert "Pedestrian 0.75" in drawn and "detection (any class)" in drawn and "Pedestrian" not in drawn
    front = view[:, :1242].reshape(-1, 3)
    assert (front == np.array(DETECTION_COLOUR, np.uint8)).all(-1).any()
    assert not (front == np.array(CLASS_COLOURS["Pedestrian"], np.uint8)).all(-1).any()


def test_colour_bar_runs_from_0_at_the_bottom_to_1_at_the_top(texts):
    from monocd.viz.heatmap import colour_bar

    bar = colour_bar(300, label="horizon heat")
    assert bar.shape[0] == 300 and bar.shape[1] >= 90
    column = bar[:, 16]  # inside the colour strip
    strip = column[column.astype(int).max(-1) - column.astype(int).min(-1) > 60]  # coloured rows, top first
    jet = cv2.applyColorMap(np.array([[255], [0]], np.uint8), cv2.COLORMAP_JET)[:, 0]
    assert (np.abs(strip[0].astype(int) - jet[0]).max() <= 3) and (np.abs(strip[-1].astype(int) - jet[1]).max() <= 3)
    assert {"0", "0.5", "1", "horizon heat"} <= {t for t, _ in texts}
