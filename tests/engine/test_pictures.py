"""The pictures of ``monocd predict`` and of the demo: no ground-truth legend, one detection colour, every panel
titled, one panel height, capped size; the horizon heatmap's colour bar; the flip plot's titles and labels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from monocd.data.kitti import KittiObject
from monocd.engine.inference import BRANCHES_MONOCD
from monocd.engine.pictures import branch_panels, horizon_heatmap_picture, picture_scale, prediction_picture
from monocd.viz import class_colour, frame_view
from monocd.viz.common import DETECTION_COLOUR, HORIZON_COLOUR

P2 = np.array([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.003]])


def car(x: float, z: float, cls: str = "Car") -> KittiObject:
    return KittiObject(cls, 0.0, 0, 0.0, (500.0, 150.0, 600.0, 250.0), (1.5, 1.6, 3.9), (x, 1.6, z), 0.3, 0.8)


@pytest.fixture()
def texts(monkeypatch):
    drawn: list[str] = []
    put = cv2.putText

    def record(img, text, *args, **kw):
        drawn.append(text)
        return put(img, text, *args, **kw)

    monkeypatch.setattr(cv2, "putText", record)
    return drawn


def test_no_ground_truth_legend_and_one_detection_colour(texts):
    image = np.full((375, 1242, 3), 128, np.uint8)
    pic = prediction_picture(image, P2, [car(2, 20), car(-3, 30, "Pedestrian")], classes=("Car", "Pedestrian"),
                             plane=(0.0, -1.0, 0.0, 1.65), title="frame")
    assert not any("gt" in t or "ground truth" in t for t in texts), texts
    # the model's classes in the title, each detection's class beside it, the legend: detections and horizon
    assert "frame; model classes: Car, Pedestrian" in texts and "Car 0.80" in texts and "Pedestrian 0.80" in texts
    assert "detection (any class)" in texts and "horizon (predicted)" in texts and "bird's-eye view" in texts
    # every detection in the one detection colour (none in a class colour), front view and bird's-eye view
    for part in (pic[:, :1325], pic[:, -400:]):
        px = part.reshape(-1, 3)
        assert (px == np.array(DETECTION_COLOUR, np.uint8)).all(-1).sum() > 20
        assert not (px == np.array(class_colour("Car"), np.uint8)).all(-1).any()
    # the legend's swatches (top right of the front view, the sky): detection red and horizon cyan
    corner = pic[:80, 1325 - 260:1325].reshape(-1, 3)
    for colour in (DETECTION_COLOUR, HORIZON_COLOUR):
        assert (corner == np.array(colour, np.uint8)).all(-1).sum() > 20, colour


def test_every_bird_s_eye_panel_is_titled_and_the_first_carries_the_legend(texts):
    """predict --viz: front view + z_soft, z_dir, z_key, z_comp (no untitled copy of z_soft); the legend once."""
    image = np.full((375, 1242, 3), 128, np.uint8)
    prediction_picture(image, P2, [car(2, 20)], classes=("Car",), branch_depths=np.full((1, 7), 20.0),
                       branch_names=BRANCHES_MONOCD, plane=(0.0, -1.0, 0.0, 1.65))
    titles = [t for t in texts if t.startswith(("z_", "bird's-eye"))]
    assert titles == ["z_soft: combined depth", "z_dir: direct depth", "z_key: keypoint depth (mean of 3)",
                      "z_comp: complementary depth (mean of 3)"]
    assert texts.count("detection (any class)") == 1 and texts.count("horizon (predicted)") == 1
    assert texts.count("+20 m") == 4 and texts.count("10 m") == 4  # each panel's scales


def test_val_pictures_legend_the_ground_truth_classes_and_detections(texts):
    """The demo's val pictures (front view without its BEV, then the branch panels): ground truth in class
    colours (legend per class), detections in the detection colour as in predict pictures, every panel titled."""
    gt = [car(2, 20), car(-3, 30, "Cyclist")]
    image = np.full((375, 1242, 3), 128, np.uint8)
    view = frame_view(image, gt, P2, plane=(0.0, -1.0, 0.0, 1.65), dt=[car(2.5, 21)], bev=False, title="val 000001",
                      horizon_label="horizon (predicted)")
    legend = texts[texts.index("Car"):texts.index("horizon (predicted)") + 1]
    assert legend == ["Car", "Cyclist", "detection (any class)", "horizon (predicted)"]
    corner = view[:90, -260:].reshape(-1, 3)
    for colour in (class_colour("Car"), class_colour("Cyclist"), DETECTION_COLOUR, HORIZON_COLOUR):
        assert (corner == np.array(colour, np.uint8)).all(-1).sum() > 10, colour
    texts.clear()
    panels = branch_panels([car(2.5, 21)], np.full((1, 7), 21.0), BRANCHES_MONOCD, P2, 1242, gt=gt, side=300)
    assert panels.shape == (300, 4 * 300 + 3 * 4, 3)
    assert [t for t in texts if t.startswith("z_")] == [
        "z_soft: combined depth", "z_dir: direct depth", "z_key: keypoint depth (mean of 3)",
        "z_comp: complementary depth (mean of 3)"]
    for i in range(4):
        panel = panels[:, i * 304: i * 304 + 300].reshape(-1, 3)
        assert (panel == np.array(DETECTION_COLOUR, np.uint8)).all(-1).any(), i


def test_horizon_heatmap_picture_has_captions_and_a_colour_bar(texts):
    image = np.full((96, 256, 3), 90, np.uint8)
    heat = np.zeros((24, 64), np.float32)
    heat[10] = 1.0
    pic = horizon_heatmap_picture(image, heat, 0.5 * heat, pad=(0, 0), down_ratio=4, scale=3, frame="val 000004")
    assert "val 000004: horizon heatmap, ground truth" in texts and "val 000004: horizon heatmap, predicted (sigmoid)" in texts
    assert {"0", "0.5", "1", "horizon heat"} <= set(texts)
    panel_w = 256 * 3
    bar = pic[:, 2 * panel_w + 2 * 4:]
    assert 90 <= bar.shape[1] <= 140
    # the bar holds the colour map's both ends: dark red (value 1) and dark blue (value 0)
    px = bar.reshape(-1, 3).astype(int)
    jet = cv2.applyColorMap(np.array([[255], [0]], np.uint8), cv2.COLORMAP_JET)[:, 0].astype(int)
    for end in jet:
        assert (np.abs(px - end).max(-1) <= 3).any(), end


def _flip_result(branches=BRANCHES_MONOCD):
    from monocd.engine.analysis import FLIP_FRACTIONS, AnalysisResult

    ff = {n: {f: 20.0 + 30 * f + i for f in FLIP_FRACTIONS} for i, n in enumerate(branches[:4])}
    fc = {k: 20.0 + k for k in range(len(branches) + 1)}
    return AnalysisResult(depth={}, by_distance={}, robustness=None, flip_fraction=ff, flip_count=fc, ablations={},
                          ap={}, metric="Car/loose/bev/R40/moderate", branches=tuple(branches))


def test_flip_figure_has_titles_plain_labels_and_names_the_flipped_branches():
    import matplotlib.pyplot as plt

    from monocd.engine.analysis import flip_figure

    fig = flip_figure(_flip_result())
    try:
        lines, bars = fig.axes
        assert fig._suptitle is not None and "Flip experiment" in fig._suptitle.get_text()
        assert lines.get_title() == "One branch flipped" and "50%" in bars.get_title()
        for ax in (lines, bars):
            label = ax.get_ylabel()
            assert label == "Car bird's-eye-view AP (%), IoU 0.5, moderate", label  # not "Car loose bev R40"
        assert lines.get_xlabel() == "objects whose depth error is flipped (%)"
        # the lines' legend: plain branch names in distinct colours
        legend = lines.get_legend()
        assert [t.get_text() for t in legend.get_texts()] == [
            "direct depth", "keypoint depth, centre", "keypoint depth, corners 0+2", "keypoint depth, corners 1+3"]
        colours = [tuple(h.get_color()) if not isinstance(h.get_color(), str) else h.get_color()
                   for h in legend.legend_handles]
        assert len(set(colours)) == 4
        # each bar says which branch it adds: the first k of the model's branches in column order
        ticks = [t.get_text() for t in bars.get_xticklabels()]
        assert ticks == ["none", "1: + direct", "2: + keypoint centre", "3: + keypoint 0+2", "4: + keypoint 1+3",
                         "5: + compl. centre", "6: + compl. 0+2", "7: + compl. 1+3"]
        assert len(bars.patches) == 8
    finally:
        plt.close(fig)


def test_flip_figure_shows_other_hosts_branch_names_as_they_are():
    import matplotlib.pyplot as plt

    from monocd.engine.analysis import flip_figure

    fig = flip_figure(_flip_result(("direct", "geo_depth")))
    try:
        assert [t.get_text() for t in fig.axes[1].get_xticklabels()] == ["none", "1: + direct", "2: + geo_depth"]
    finally:
        plt.close(fig)


@pytest.mark.parametrize("size", [(1242, 375), (100, 50), (640, 480)])
def test_every_panel_has_the_picture_height(size):
    W, H = size
    image = np.full((H, W, 3), 128, np.uint8)  # grey: neither the white background nor the dark BEV
    pic = prediction_picture(image, P2, [car(2, 20)], classes=("Car",), branch_depths=np.full((1, 7), 20.0),
                             branch_names=BRANCHES_MONOCD)
    assert pic.shape[0] == min(max(H, 400), 720)
    # a row near the bottom (above the BEVs' white camera dot) is white (the canvas) only in the 4-pixel
    # gaps between the 5 panels: front, z_soft, z_dir, z_key, z_comp all reach the bottom
    white = (pic[-6] == 255).all(-1)
    assert int(white.sum()) == 4 * 4
    # and so does the top row
    assert int((pic[0] == 255).all(-1).sum()) == 4 * 4


@pytest.mark.parametrize("size, expect", [
    ((4000, 3000), (960, 720)),  # large: the height capped at 720
    ((100, 50), (800, 400)),  # tiny: enlarged to 400 rows
    ((1242, 375), (1325, 400)),
    ((8000, 600), (5333, 400)),  # a panorama: 1920 px wide would be 144 rows; kept at the 400-row minimum
])
def test_picture_size_is_capped(size, expect):
    W, H = size
    s = picture_scale(W, H)
    assert (round(W * s), round(H * s)) == expect
    if W * H <= 4000 * 3000:
        image = np.zeros((H, W, 3), np.uint8)
        pic = prediction_picture(image, P2, [], classes=("Car",))
        assert pic.shape[:2] == (expect[1], expect[0] + 4 + expect[1])
