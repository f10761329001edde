"""``Predictor`` (monocd.engine.predictor) on its two paths against the decoder run by hand.

A KITTI frame (1242 x 375) does not fit a 256 x 96 canvas: the predictor resizes it to 256 x 77
(``sx = 256 / 1242``, ``sy = 77 / 375``, 0.4 % apart) and scales the calibration; a crop that fits is
padded. Each test rebuilds the network input, the calibration and the un-scaling of the boxes by hand
(formulas written out below) and runs the host's decoder on them: the predictor's objects must match
to float32 rounding, so a swapped ``sx`` / ``sy`` (about 2 px at u = 600) fails.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from monocd.data.dataset import normalize_and_pad
from monocd.data.kitti import read_p2
from monocd.data.targets import edge_indices
from monocd.engine import build
from monocd.engine.config import load_config
from monocd.engine.predictor import Predictor
from tests.conftest import KITTI_FIXTURE

CLASSES = ("Car", "Pedestrian", "Cyclist")
CANVAS = (256, 96)
OVERRIDES = ["model.backbone=test_resnet", "model.head_conv=8", "model.neck=plain", f"data.canvas=[{CANVAS[0]},{CANVAS[1]}]",
             "data.classes=[Car,Pedestrian,Cyclist]", "decode.max_detections=12", "decode.score_threshold=0.0",
             "decode.uncertainty_as_confidence=false"]
FRAME = KITTI_FIXTURE / "training"


@pytest.fixture(scope="module")
def predictor():
    cfg = load_config("configs/tiny_cpu.yaml", OVERRIDES)
    torch.manual_seed(0)
    model = build.build_model(cfg).eval()
    return Predictor(cfg, model)


@pytest.fixture(scope="module")
def frame():
    image = cv2.cvtColor(cv2.imread(str(FRAME / "image_2" / "000001.png")), cv2.COLOR_BGR2RGB)
    assert image.shape == (375, 1242, 3)
    return image, read_p2(FRAME / "calib" / "000001.txt")


def decode_by_hand(pred: Predictor, image: np.ndarray, P2: np.ndarray, pad: tuple[int, int]) -> dict:
    """The network on ``image`` placed at ``pad`` on the canvas, then the host's decoder with ``P2``."""
    h, w = image.shape[:2]
    out_size = (CANVAS[0] // 4, CANVAS[1] // 4)
    edges, edge_len = edge_indices((w, h), pad, 4, out_size)
    x = torch.from_numpy(normalize_and_pad(image, CANVAS, pad))[None]
    with torch.no_grad():
        maps = pred.model(x, torch.from_numpy(edges)[None], torch.tensor([edge_len]))
        return build.host_decode(pred.cfg)(maps, P2=torch.as_tensor(P2, dtype=torch.float32)[None],
                                           pad=torch.tensor([pad]), image_size=torch.tensor([[w, h]]), options=pred.options)


def by_score(det: dict) -> dict[str, np.ndarray]:
    keep = det["valid"][0]
    order = torch.argsort(det["score"][0][keep], descending=True)
    return {k: det[k][0][keep][order].double().numpy() for k in ("cls", "score", "box2d", "dims", "location", "ry")}


def assert_objects(objects, expect: dict[str, np.ndarray], box2d: np.ndarray) -> None:
    assert len(objects) == len(expect["score"]) > 0
    assert [o.type for o in objects] == [CLASSES[int(c)] for c in expect["cls"]]
    np.testing.assert_allclose([o.box2d for o in objects], box2d, rtol=0, atol=1e-3)
    np.testing.assert_allclose([o.location for o in objects], expect["location"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose([o.dims for o in objects], expect["dims"], rtol=1e-6)
    np.testing.assert_allclose([o.ry for o in objects], expect["ry"], atol=1e-6)
    np.testing.assert_allclose([o.score for o in objects], expect["score"], rtol=1e-6)


def test_resized_path_equals_decode_on_the_scaled_calibration(predictor, frame):
    """1242 x 375 -> 256 x 77 (scale min(256/1242, 96/375) = 256/1242; int(375 * 256/1242) = 77), centred at
    pad (0, (96 - 77) // 2) = (0, 9). With pixel centres at integers, u' = (u + 0.5) sx - 0.5, so the scaled
    P2 is  row0' = sx row0 + (sx/2 - 1/2) row2,  row1' = sy row1 + (sy/2 - 1/2) row2,  row2' = row2, and the
    boxes come back as u = (u' + 0.5) / sx - 0.5, v = (v' + 0.5) / sy - 0.5; 3D is unchanged."""
    image, P = frame
    sx, sy = 256 / 1242, 77 / 375
    small = cv2.resize(image, (256, 77), interpolation=cv2.INTER_AREA)
    Ps = P.copy()
    Ps[0] = sx * P[0] + (sx / 2 - 0.5) * P[2]
    Ps[1] = sy * P[1] + (sy / 2 - 0.5) * P[2]
    expect = by_score(decode_by_hand(predictor, small, Ps, (0, 9)))
    b = expect["box2d"]
    box2d = np.stack([(b[:, 0] + 0.5) / sx - 0.5, (b[:, 1] + 0.5) / sy - 0.5,
                      (b[:, 2] + 0.5) / sx - 0.5, (b[:, 3] + 0.5) / sy - 0.5], axis=1)
    assert box2d[:, 2].max() > 300  # boxes far enough right that sx and sy tell apart (> 1 px)
    result = predictor(image, P)
    assert result.fit == f"resized x{256 / 1242:.4f}"
    assert_objects(result.objects, expect, box2d)
    assert result.branch_depths.shape[0] == len(result.objects)


def test_resized_path_horizon_is_in_original_pixels(predictor, frame):
    """The horizon is returned in the original image's pixels: a point (u, k u + b) of it, taken to the
    scaled image (u' = (u + 0.5) sx - 0.5, v' = (v + 0.5) sy - 0.5), has a viewing ray K'^-1 (u', v', 1)
    parallel to the predicted ground plane (n . ray = 0: the vanishing line), K' the scaled P2's 3 x 3."""
    image, P = frame
    sx, sy = 256 / 1242, 77 / 375
    result = predictor(image, P)
    n = np.array(result.ground_plane[:3])
    Ps = P.copy()
    Ps[0] = sx * P[0] + (sx / 2 - 0.5) * P[2]
    Ps[1] = sy * P[1] + (sy / 2 - 0.5) * P[2]
    k, b = result.horizon_line
    for u in (100.0, 1100.0):
        v = k * u + b
        ray = np.linalg.solve(Ps[:, :3], [(u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5, 1.0])
        assert abs(n @ ray) < 1e-6 * np.linalg.norm(ray)


def test_padded_path_equals_decode_on_the_original_calibration(predictor, frame):
    """A 240 x 70 crop of the frame (top-left, so P2 is unchanged) fits the canvas: it is centred at pad
    ((256 - 240) // 2, (96 - 70) // 2) = (8, 13), decoded with P2 itself, and the boxes are not rescaled."""
    image, P = frame
    crop = np.ascontiguousarray(image[:70, 400:640])
    Pc = P.copy()
    Pc[0] = P[0] - 400 * P[2]  # u_crop = u - 400
    expect = by_score(decode_by_hand(predictor, crop, Pc, (8, 13)))
    result = predictor(crop, Pc)
    assert result.fit == "padded"
    assert_objects(result.objects, expect, expect["box2d"])


def test_camera_height_reaches_the_plane_and_the_depths(predictor, frame):
    """``camera_height`` (``predict --camera-height``) is the plane's d (paper Eq. 11: plane = (m F, -F,
    n F, camera height)), and the complementary depths change with it (kills ``Predictor.__init__``
    17 - 20)."""
    image, P = frame
    default = predictor(image, P)
    other = Predictor(predictor.cfg, predictor.model, camera_height=1.3)(image, P)
    assert default.ground_plane[3] == pytest.approx(predictor.cfg.decode.camera_height)
    assert other.ground_plane[3] == pytest.approx(1.3)
    np.testing.assert_allclose(other.ground_plane[:3], default.ground_plane[:3], rtol=1e-6)  # same horizon
    assert not np.allclose(other.branch_depths[:, 4:], default.branch_depths[:, 4:])  # the complementary ones
    np.testing.assert_allclose(other.branch_depths[:, :4], default.branch_depths[:, :4], rtol=1e-6)


def test_plane_source_falls_back_to_the_predicted_horizon(predictor, frame):
    """A single image has no ground-truth plane: a config decoding with ``y_source: plane`` predicts as
    with ``horizon`` (kills ``Predictor.__init__`` 23 - 30)."""
    image, P = frame
    cfg = load_config("configs/tiny_cpu.yaml", [*OVERRIDES, "decode.y_source=plane"])
    pred = Predictor(cfg, predictor.model)
    assert pred.options.y_source == "horizon"
    a, b = pred(image, P), predictor(image, P)
    assert a.ground_plane == pytest.approx(b.ground_plane)
    np.testing.assert_allclose([o.location for o in a.objects], [o.location for o in b.objects], rtol=1e-6)
    fixed = Predictor(load_config("configs/tiny_cpu.yaml", [*OVERRIDES, "decode.y_source=fixed"]), predictor.model)
    assert fixed.options.y_source == "fixed"  # other sources are kept
