"""The pictures of ``monocd predict``: no ground-truth legend, a class legend, one panel height, capped size."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from monocd.data.kitti import KittiObject
from monocd.engine.inference import BRANCHES_MONOCD
from monocd.engine.pictures import picture_scale, prediction_picture
from monocd.viz import class_colour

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


def test_no_ground_truth_legend_and_a_class_legend(texts):
    image = np.full((375, 1242, 3), 128, np.uint8)
    pic = prediction_picture(image, P2, [car(2, 20), car(-3, 30, "Pedestrian")], classes=("Car", "Pedestrian"),
                             plane=(0.0, -1.0, 0.0, 1.65), title="frame")
    assert not any("gt" in t for t in texts), texts
    assert "Car" in texts and "Pedestrian" in texts and "horizon (predicted)" in texts
    # the legend swatches are drawn in the class colours (top-right corner, on the bird's-eye view)
    corner = pic[:80, -200:].reshape(-1, 3)
    for name in ("Car", "Pedestrian"):
        assert (corner == np.array(class_colour(name), np.uint8)).all(-1).any(), name


@pytest.mark.parametrize("size", [(1242, 375), (100, 50), (640, 480)])
def test_every_panel_has_the_picture_height(size):
    W, H = size
    image = np.full((H, W, 3), 128, np.uint8)  # grey: neither the white background nor the dark BEV
    pic = prediction_picture(image, P2, [car(2, 20)], classes=("Car",), branch_depths=np.full((1, 7), 20.0),
                             branch_names=BRANCHES_MONOCD)
    assert pic.shape[0] == min(max(H, 400), 720)
    # a row near the bottom (above the BEVs' white camera dot) is white (the canvas) only in the 4-pixel
    # gaps between the 6 panels: front, BEV, z_soft, z_dir, z_key, z_comp all reach the bottom
    white = (pic[-6] == 255).all(-1)
    assert int(white.sum()) == 4 * 5
    # and so does the top row
    assert int((pic[0] == 255).all(-1).sum()) == 4 * 5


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
