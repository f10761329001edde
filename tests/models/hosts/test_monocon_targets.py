"""MonoCon host targets: the heatmap Gaussians of :func:`draw_heatmaps` pixel by pixel against CenterNet's formula,
the ``mc_*`` rows of a hand-made object (2D centre, size, keypoint offsets, keypoint masks, angle bin), their
precision and device (the batched encoder runs wherever the Batch is: checked on PyTorch's ``meta`` device,
which needs no GPU), and the down ratio of the per-image and the in-loss encoders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monocd.models.hosts import monocon as mc
from tests.conftest import KITTI_FIXTURE
from tests.models.helpers import SCENE_BOXES, make_scene

META = torch.device("meta")
COMMON_KEYS = ("box2d", "mask", "pad", "image_size", "center", "keypoints", "offset_3d", "cls", "alpha")


def gaussian_by_hand(cx: int, cy: int, r: int, size: tuple[int, int]) -> np.ndarray:
    """CenterNet's Gaussian: ``exp(-(dx^2 + dy^2) / (2 sigma^2))``, ``sigma = (2 r + 1) / 6``, on ``|dx|, |dy| <= r``."""
    Ho, Wo = size
    sigma = (2 * r + 1) / 6
    g = np.zeros((Ho, Wo))
    for y in range(Ho):
        for x in range(Wo):
            if abs(x - cx) <= r and abs(y - cy) <= r:
                g[y, x] = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma * sigma))
    return g


# -- draw_heatmaps ------------------------------------------------------------------------------------------
def test_heatmap_gaussians_by_hand_max_merged_per_channel():
    size = (7, 9)
    centers = torch.tensor([[[4, 3], [6, 3], [1, 1], [2, 5]]])
    radius = torch.tensor([[2, 1, 1, 2]])
    channel = torch.tensor([[0, 0, 2, 1]])
    valid = torch.tensor([[True, True, True, False]])
    got = mc.draw_heatmaps(centers, radius, channel, valid, 3, size)
    assert got.shape == (1, 3, 7, 9) and got.dtype == torch.float32
    ch0 = np.maximum(gaussian_by_hand(4, 3, 2, size), gaussian_by_hand(6, 3, 1, size))
    np.testing.assert_allclose(got[0, 0].numpy(), ch0, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got[0, 2].numpy(), gaussian_by_hand(1, 1, 1, size), rtol=1e-6, atol=1e-7)
    assert not bool(got[0, 1].any())  # the invalid object draws nothing
    # the support's edge is drawn: r = 2, sigma = 5 / 6, exp(-4 / (2 sigma^2)) = exp(-2.88) at dx = 2 or dy = 2
    edge = math.exp(-4 / (2 * (5 / 6) ** 2))
    assert float(got[0, 0, 3, 2]) == pytest.approx(edge, rel=1e-6)
    assert float(got[0, 0, 1, 4]) == pytest.approx(edge, rel=1e-6)
    assert float(got[0, 0, 5, 4]) == pytest.approx(edge, rel=1e-6)
    assert float(got[0, 0, 0, 4]) == 0.0 and float(got[0, 0, 3, 1]) == 0.0  # outside the support
    # r = 1 (sigma = 1 / 2): exp(-2) one pixel up / down, exp(-4) on the diagonal
    assert float(got[0, 2, 0, 1]) == pytest.approx(math.exp(-2), rel=1e-6)
    assert float(got[0, 2, 2, 2]) == pytest.approx(math.exp(-4), rel=1e-6)


def test_heatmaps_without_objects_are_zero():
    got = mc.draw_heatmaps(torch.zeros(2, 0, 2, dtype=torch.long), torch.zeros(2, 0), torch.zeros(2, 0, dtype=torch.long),
                           torch.zeros(2, 0, dtype=torch.bool), 3, (4, 5))
    assert got.shape == (2, 3, 4, 5) and not bool(got.any())


def test_heatmaps_are_drawn_on_the_centres_device():
    got = mc.draw_heatmaps(torch.tensor([[[3, 4]]], device=META), torch.tensor([[2]], device=META),
                           torch.zeros(1, 1, dtype=torch.long, device=META),
                           torch.ones(1, 1, dtype=torch.bool, device=META), 2, (8, 9))
    assert got.device == META and got.shape == (1, 2, 8, 9)


# -- monocon_targets: a hand-made object ---------------------------------------------------------------------
PAD = (10, 9)  # a 60 x 30 image on an 80 x 48 canvas, down ratio 4: a 20 x 12 output map
OUT = (12, 20)
CORNERS = [(-7.0, 0.0), (2.5, 1.0), (-2.5, 1.5), (-2.0, -1.0), (-2.5, -2.5), (2.5, -2.0), (1.0, -2.0), (-1.0, 2.0)]


def hand_batch() -> dict[str, torch.Tensor]:
    """Two objects (class 0 and 1) and an empty slot holding junk; object 0's corner 0 leaves the image."""
    keypoints = torch.zeros(1, 3, 10, 2)
    keypoints[0, 0, :8] = torch.tensor(CORNERS)
    keypoints[0, 1, :8] = torch.tensor(CORNERS) * 0.5 + 3.0
    keypoints[0, 2] = 7.0
    return {
        "box2d": torch.tensor([[[15.0, 8.0, 31.0, 22.0], [34.0, 10.0, 42.0, 18.0], [1.0, 2.0, 30.0, 20.0]]]),
        "mask": torch.tensor([[True, True, False]]),
        "pad": torch.tensor([PAD]),
        "image_size": torch.tensor([[60, 30]]),
        "center": torch.tensor([[[9, 5], [12, 5], [3, 3]]]),
        "keypoints": keypoints,
        "offset_3d": torch.tensor([[[0.5, 0.25], [-0.75, 0.5], [1.0, 1.0]]]),
        "cls": torch.tensor([[0, 1, 1]]),
        "alpha": torch.tensor([[0.6, -3.0, 1.0]]),
    }


def test_targets_of_a_hand_made_object():
    t = mc.monocon_targets(hand_batch(), num_classes=2, out_size=OUT)
    # object 0: box (15, 8, 31, 22) + pad (10, 9) = (25, 17, 41, 31) -> / 4 = (6.25, 4.25, 10.25, 7.75)
    assert torch.allclose(t["mc_wh"][0, 0], torch.tensor([4.0, 3.5]))
    assert torch.allclose(t["mc_offset_2d"][0, 0], torch.tensor([0.25, 0.0]))  # centre (8.25, 6.0)
    assert int(t["mc_index"][0, 0]) == 6 * 20 + 8
    # the 9 keypoints: centre (9, 5) + corner offsets, then + offset_3d; relative to the integer peak (8, 6)
    kpts = torch.tensor([(9 + dx, 5 + dy) for dx, dy in CORNERS] + [(9.5, 5.25)])
    assert torch.allclose(t["mc_keypoints"][0, 0], kpts - torch.tensor([8.0, 6.0]))
    assert torch.allclose(t["mc_kpt_offset"][0, 0], kpts - kpts.floor())
    assert torch.equal(t["mc_kpt_index"][0, 0], (kpts[:, 1].floor() * 20 + kpts[:, 0].floor()).long())
    # inside the 60 x 30 image: out px * 4 - pad in [0, 60) x [0, 30); corner 0 is at x = 2 * 4 - 10 = -2
    inside = t["mc_kpt_inside"][0, 0]
    assert inside.tolist() == [False] + [True] * 8
    # object 1 (class 1): box (44, 19, 52, 27) / 4 = (11, 4.75, 13, 6.75); its keypoints all inside
    kpts1 = torch.tensor([(12 + 3 + dx / 2, 5 + 3 + dy / 2) for dx, dy in CORNERS] + [(11.25, 5.5)])
    assert torch.allclose(t["mc_keypoints"][0, 1], kpts1 - torch.tensor([12.0, 5.0]))
    assert bool(t["mc_kpt_inside"][0, 1].all())
    # keypoint heatmaps: each object's Gaussian at the floor of each keypoint inside (none for corner 0 of
    # object 0), max-merged; 2D-centre heatmaps: one channel per class
    r0 = int(mc.gaussian_radius(torch.tensor(3.5), torch.tensor(4.0)))
    r1 = int(mc.gaussian_radius(torch.tensor(2.0), torch.tensor(2.0)))
    assert (r0, r1) == (1, 0)  # floors of the case 3 roots: 1.54 for (h, w) = (3.5, 4), 0.83 for (2, 2)
    for k in range(9):
        expect = gaussian_by_hand(*(int(v) for v in kpts1[k].floor()), r1, OUT)
        if k > 0:
            expect = np.maximum(expect, gaussian_by_hand(*(int(v) for v in kpts[k].floor()), r0, OUT))
        np.testing.assert_allclose(t["mc_kpt_heatmap"][0, k].numpy(), expect, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(t["mc_heatmap"][0, 0].numpy(), gaussian_by_hand(8, 6, r0, OUT), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(t["mc_heatmap"][0, 1].numpy(), gaussian_by_hand(12, 5, r1, OUT), rtol=1e-6, atol=1e-7)
    # alpha 0.6 rad: bin 1 (centred at 30 deg), residual 0.6 - pi / 6; alpha -3.0: bin 6 (180 deg), -3 + pi
    assert t["mc_ori_bin"][0, :2].tolist() == [1, 6]
    assert torch.allclose(t["mc_ori_res"][0, :2], torch.tensor([0.6 - math.pi / 6, -3.0 + math.pi]), atol=1e-6)
    # the empty slot: zeros in every row, and no Gaussian of its own (class 1 holds only object 1's)
    for key in mc.TARGET_KEYS:
        if key not in ("mc_heatmap", "mc_kpt_heatmap"):
            assert not bool(t[key][0, 2].any()), key


def test_an_integer_mask_reads_as_the_boolean_mask():
    b = hand_batch()
    ref = mc.monocon_targets(b, num_classes=2, out_size=OUT)
    got = mc.monocon_targets({**b, "mask": b["mask"].long()}, num_classes=2, out_size=OUT)
    for key in mc.TARGET_KEYS:
        assert got[key].dtype == ref[key].dtype and torch.equal(got[key], ref[key]), key


def test_a_double_precision_batch_gives_the_same_float32_targets():
    b = hand_batch()
    ref = mc.monocon_targets(b, num_classes=2, out_size=OUT)
    b64 = {k: v.double() if k in ("box2d", "pad", "image_size", "keypoints", "offset_3d", "alpha") else v
           for k, v in b.items()}
    got = mc.monocon_targets(b64, num_classes=2, out_size=OUT)
    for key in mc.TARGET_KEYS:
        assert got[key].dtype == ref[key].dtype, key
        assert torch.equal(got[key], ref[key]), key


def test_targets_are_computed_on_the_device_of_box2d():
    # only box2d is on the device: every other key is moved there
    b = {**hand_batch()}
    b["box2d"] = b["box2d"].to(META)
    t = mc.monocon_targets(b, num_classes=2, out_size=OUT)
    assert {v.device for v in t.values()} == {META}
    assert t["mc_heatmap"].shape == (1, 2, *OUT) and t["mc_kpt_heatmap"].shape == (1, 9, *OUT)


def test_batch_targets_move_to_the_requested_device():
    scene = make_scene([SCENE_BOXES])
    out = scene["heatmap"].shape[-2:]
    computed = mc.batch_targets(scene, num_classes=1, out_size=out, down_ratio=4, device=META)
    assert set(computed) == set(mc.TARGET_KEYS) and {v.device for v in computed.values()} == {META}
    encoded = {**scene, **mc.monocon_targets(scene, num_classes=1, out_size=out)}
    given = mc.batch_targets(encoded, num_classes=1, out_size=out, down_ratio=4, device=META)
    assert set(given) == set(mc.TARGET_KEYS) and {v.device for v in given.values()} == {META}


def test_batch_targets_use_the_down_ratio():
    b = hand_batch()
    t = mc.batch_targets(b, num_classes=2, out_size=(24, 40), down_ratio=2, device=torch.device("cpu"))
    # object 0: (25, 17, 41, 31) / 2 = (12.5, 8.5, 20.5, 15.5): size (8, 7), centre (16.5, 12)
    assert torch.allclose(t["mc_wh"][0, 0], torch.tensor([8.0, 7.0]))
    assert torch.allclose(t["mc_offset_2d"][0, 0], torch.tensor([0.5, 0.0]))
    assert int(t["mc_index"][0, 0]) == 12 * 40 + 16
    ref = mc.monocon_targets(b, num_classes=2, out_size=(24, 40), down_ratio=2)
    for key in mc.TARGET_KEYS:
        assert torch.equal(t[key], ref[key]), key


# -- encode_targets (per image) -----------------------------------------------------------------------------
def test_per_image_encoder_uses_its_down_ratio():
    from monocd.data.kitti import objects_to_arrays, read_label, read_p2, read_plane
    from monocd.data.targets import FilterConfig

    base = KITTI_FIXTURE / "training"
    labels = objects_to_arrays(read_label(base / "label_2" / "000001.txt"))
    P2, plane = read_p2(base / "calib" / "000001.txt"), read_plane(base / "planes" / "000001.txt")
    out = mc.encode_targets(labels, P2, plane, (1242, 375), down_ratio=8, filters=FilterConfig.lenient(),
                            max_objects=6)
    m = int(out["mask"].sum())
    assert 1 <= m < 6
    assert out["mc_heatmap"].shape == out["heatmap"].shape == (1, 48, 160)
    box = (out["box2d"][:m] + np.tile(out["pad"], 2)) / 8  # out px at down ratio 8
    np.testing.assert_allclose(out["mc_wh"][:m], box[:, 2:] - box[:, :2], rtol=1e-5)
    ct = (box[:, :2] + box[:, 2:]) / 2
    np.testing.assert_allclose(out["mc_offset_2d"][:m], ct - np.floor(ct), atol=1e-5)
    np.testing.assert_array_equal(out["mc_index"][:m], np.floor(ct[:, 1]) * 160 + np.floor(ct[:, 0]))
    # the empty slots are padded with zeros, row by row
    for key in mc.TARGET_KEYS:
        if key not in ("mc_heatmap", "mc_kpt_heatmap"):
            assert out[key].shape[0] == 6 and not out[key][m:].any(), key


# -- gaussian_radius: the three CornerNet overlap cases ------------------------------------------------------
def cornernet_roots(h: float, w: float, o: float) -> tuple[float, float, float]:
    """The positive roots of the three overlap cases, ``(b + sqrt(b^2 - 4 a c)) / (2 a)``, written out."""
    r1 = ((h + w) + math.sqrt(max((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o), 0.0))) / 2
    r2 = (2 * (h + w) + math.sqrt(max(4 * (h + w) ** 2 - 16 * (1 - o) * w * h, 0.0))) / 8
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + math.sqrt(max(b3 * b3 - 4 * a3 * c3, 0.0))) / (2 * a3)
    return r1, r2, r3


def radius(h: float, w: float, o: float) -> float:
    return float(mc.gaussian_radius(torch.tensor(h), torch.tensor(w), o))


def test_gaussian_radius_of_a_square_is_the_case_3_root_at_monocons_overlap():
    # a square of side s: r1 = s (1 + sqrt(2 o / (1 + o))), r2 = s (1 + sqrt(o)) / 2, r3 = s (1 / sqrt(o) - 1) / 2;
    # at o = 0.3: 1.6794 s, 0.7739 s, 0.4129 s -> case 3; at o = 0.7: 1.9075 s, 0.9183 s, 0.0976 s
    for s in (0.25, 1.0, 4.0, 12.0):
        assert radius(s, s, 0.3) == pytest.approx(s * (1 / math.sqrt(0.3) - 1) / 2, rel=1e-5)
        assert radius(s, s, 0.7) == pytest.approx(s * (1 / math.sqrt(0.7) - 1) / 2, rel=1e-5)
    assert radius(4.0, 4.0, 0.3) == pytest.approx(1.651484, rel=1e-5)
    assert float(mc.gaussian_radius(torch.tensor(4.0), torch.tensor(4.0))) == pytest.approx(1.651484, rel=1e-5)


def test_gaussian_radius_of_a_square_is_the_case_2_root_at_a_low_overlap():
    # o = 0.1: r2 = s (1 + sqrt(0.1)) / 2 = 0.6581 s < r3 = s (1 / sqrt(0.1) - 1) / 2 = 1.0811 s
    for s in (0.5, 1.0, 4.0, 12.0):
        assert radius(s, s, 0.1) == pytest.approx(s * (1 + math.sqrt(0.1)) / 2, rel=1e-5)
    assert radius(4.0, 4.0, 0.1) == pytest.approx(2.632456, rel=1e-5)


def test_gaussian_radius_of_rectangles_is_the_smallest_root():
    for h, w in ((3.5, 4.0), (10.0, 20.0), (1.0, 6.0), (30.0, 2.0), (0.3, 0.2)):
        for o in (0.01, 0.1, 0.2, 0.3, 0.7):
            assert radius(h, w, o) == pytest.approx(min(cornernet_roots(h, w, o)), rel=1e-5), (h, w, o)
    # (h, w) = (10, 20): case 3 at o = 0.3, (-18 + sqrt(324 + 672)) / 2.4 = 5.6498; case 2 at o = 0.1,
    # (60 + sqrt(3600 - 2880)) / 8 = 10.8541
    assert radius(10.0, 20.0, 0.3) == pytest.approx((-18 + math.sqrt(996)) / 2.4, rel=1e-5)
    assert radius(10.0, 20.0, 0.1) == pytest.approx((60 + math.sqrt(720)) / 8, rel=1e-5)
    batched = mc.gaussian_radius(torch.tensor([[3.5, 10.0]]), torch.tensor([[4.0, 20.0]]))
    assert batched.shape == (1, 2)
    assert torch.allclose(batched, torch.tensor([[min(cornernet_roots(3.5, 4.0, 0.3)), 5.649778]]), rtol=1e-5)


def test_gaussian_radius_of_a_degenerate_box_is_zero():
    # h = 0 or w = 0: every c vanishes, r3 = (b3 + |b3|) / (2 a3) = 0 (b3 < 0)
    for h, w in ((0.0, 0.0), (0.0, 5.0), (5.0, 0.0)):
        for o in (0.1, 0.3, 0.7):
            assert radius(h, w, o) == 0.0, (h, w, o)


# -- _inside_image: the half-open image [0, W) x [0, H) ---------------------------------------------------------
def test_keypoints_inside_the_image_at_its_borders():
    size = torch.tensor([[[60.0, 30.0]]])  # [1, 1, 2] (W, H)
    pts = [(0.0, 0.0), (0.5, 0.5), (59.99, 29.99), (0.0, 29.0), (59.0, 0.0),  # inside
           (60.0, 10.0), (10.0, 30.0), (-0.01, 10.0), (10.0, -0.5)]  # on or past a border
    kp = torch.tensor(pts)[None]  # [1, 9, 2]
    assert mc._inside_image(kp, size).tolist() == [[True] * 5 + [False] * 4]
    # integer sizes read the same
    assert mc._inside_image(kp, size.long()).tolist() == [[True] * 5 + [False] * 4]


# -- monocon_targets at the borders of the output map -----------------------------------------------------------
def border_batch() -> dict[str, torch.Tensor]:
    """An 80 x 48 image (no pad), down ratio 4, a 20 x 12 map: object 0's centre past the bottom-right corner
    of the map, object 1's in its top-left pixel; some keypoints off the map."""
    keypoints = torch.zeros(1, 2, 10, 2)
    keypoints[0, 0, 0] = torch.tensor([2.5, 2.2])  # (21.5, 13.2)
    keypoints[0, 0, 1] = torch.tensor([-20.5, -13.0])  # (-1.5, -2.0)
    keypoints[0, 0, 2] = torch.tensor([-19.5, -10.75])  # (-0.5, 0.25)
    keypoints[0, 1, 0] = torch.tensor([0.5, 0.25])  # (0.5, 0.25)
    return {
        "box2d": torch.tensor([[[70.0, 40.0, 90.0, 56.0], [-6.0, -4.0, 10.0, 8.0]]]),
        "mask": torch.tensor([[True, True]]),
        "pad": torch.tensor([[0, 0]]),
        "image_size": torch.tensor([[80, 48]]),
        "center": torch.tensor([[[19, 11], [0, 0]]]),
        "keypoints": keypoints,
        "offset_3d": torch.tensor([[[0.25, 0.5], [0.75, 0.5]]]),
        "cls": torch.tensor([[0, 0]]),
        "alpha": torch.tensor([[0.0, 0.0]]),
    }


def test_target_peaks_are_clamped_to_the_map():
    t = mc.monocon_targets(border_batch(), num_classes=1, out_size=(12, 20))
    # object 0: box / 4 = (17.5, 10, 22.5, 14), centre (20, 12) -> peak clamped to (19, 11)
    assert torch.allclose(t["mc_offset_2d"][0, 0], torch.tensor([1.0, 1.0]))
    assert int(t["mc_index"][0, 0]) == 11 * 20 + 19
    # object 1: box / 4 = (-1.5, -1, 2.5, 2), centre (0.5, 0.5) -> peak (0, 0)
    assert torch.allclose(t["mc_offset_2d"][0, 1], torch.tensor([0.5, 0.5]))
    assert int(t["mc_index"][0, 1]) == 0
    assert float(t["mc_heatmap"][0, 0, 11, 19]) == 1.0 and float(t["mc_heatmap"][0, 0, 0, 0]) == 1.0
    # keypoints: (21.5, 13.2) -> (19, 11); (-1.5, -2) and (-0.5, 0.25) -> (0, 0); object 1's (0.5, 0.25) -> (0, 0)
    kp_int0 = [(19, 11), (0, 0), (0, 0)]
    assert t["mc_kpt_index"][0, 0, :3].tolist() == [y * 20 + x for x, y in kp_int0]
    assert torch.allclose(t["mc_kpt_offset"][0, 0, :3], torch.tensor([[2.5, 2.2], [-1.5, -2.0], [-0.5, 0.25]]))
    assert int(t["mc_kpt_index"][0, 1, 0]) == 0
    assert torch.allclose(t["mc_kpt_offset"][0, 1, 0], torch.tensor([0.5, 0.25]))
    # object 0's off-map keypoints are outside the image and draw no Gaussian
    assert t["mc_kpt_inside"][0, 0, :3].tolist() == [False, False, False]


def test_targets_use_the_given_min_overlap():
    # min_overlap 0.1: case 2 roots, floors 2 for (h, w) = (3.5, 4) (2.48) and 1 for (2, 2) (1.32); 0.3 gives 1, 0
    t = mc.monocon_targets(hand_batch(), num_classes=2, out_size=OUT, min_overlap=0.1)
    np.testing.assert_allclose(t["mc_heatmap"][0, 0].numpy(), gaussian_by_hand(8, 6, 2, OUT), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(t["mc_heatmap"][0, 1].numpy(), gaussian_by_hand(12, 5, 1, OUT), rtol=1e-6, atol=1e-7)
