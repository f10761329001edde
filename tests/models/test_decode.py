"""Decoder behaviours (spec §6, DESIGN §3): peaks and classes, threshold, 2D-box clamp, horizon fits,
degenerate horizons, baseline, invalid-group masking, ablation switches and KITTI result lines."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.data.kitti import parse_label_line
from monocd.models.decode import decode, result_lines, to_kitti_objects
from monocd.models.horizon_fit import fit_horizon, fit_line_ransac, fit_line_tls, valid_columns
from tests.models.helpers import DIM_MEAN, SCENE_BOXES, make_scene, targets_to_outputs

MEAN = DIM_MEAN[:1]


@pytest.fixture(scope="module")
def scene():
    return make_scene([SCENE_BOXES])


def run(batch, out, **kw):
    kw.setdefault("complementary", True)
    kw.setdefault("dim_mean", MEAN)
    return decode(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], **kw)


def blank_outputs(B=2, C=3, Ho=24, Wo=40, complementary=True):
    ch = {"heatmap": C, "box2d": 4, "offset_3d": 2, "keypoints": 20, "keypoint_log_sigma": 3, "dims": 3,
          "ori_cls": 8, "ori_offset": 8, "depth": 1, "depth_log_sigma": 1}
    if complementary:
        ch.update(horizon=1, comp_log_sigma=3)
    out = {k: torch.zeros(B, c, Ho, Wo) for k, c in ch.items()}
    out["heatmap"] -= 10
    return out


def small_camera(B=2):
    P2 = torch.tensor([[150.0, 0, 78.0, 0], [0, 150.0, 40.0, 0], [0, 0, 1, 0]]).expand(B, 3, 4)
    return {"P2": P2, "pad": torch.tensor([[2, 2]]).expand(B, 2), "image_size": torch.tensor([[156, 92]]).expand(B, 2)}


def test_peaks_classes_and_threshold():
    out = blank_outputs()
    heat = out["heatmap"]
    heat[0, 2, 20, 37] = 5.0  # class 2, bottom right
    heat[0, 0, 3, 7] = 3.0
    heat[0, 1, 23, 1] = -1.5  # sigmoid 0.18 < 0.2: decoded but not valid (x = 0 would be the padding)
    heat[1, 1, 10, 10] = 4.0
    heat[1, 1, 10, 11] = 3.9  # a neighbour of a stronger peak is suppressed by the 3x3 max-pool
    cam = small_camera()
    dec = decode(out, **cam, dim_mean=DIM_MEAN, complementary=True, max_detections=5)
    assert dec["cls"].shape == (2, 5)
    assert dec["cls"][0, :3].tolist() == [2, 0, 1]
    assert dec["peak"][0, :3].tolist() == [[37.0, 20.0], [7.0, 3.0], [1.0, 23.0]]
    assert dec["valid"][0].tolist() == [True, True, False, False, False]
    assert dec["valid"][1].tolist() == [True, False, False, False, False]
    assert dec["peak"][1, 0].tolist() == [10.0, 10.0]
    torch.testing.assert_close(dec["heat"][0, 0], torch.sigmoid(torch.tensor(5.0)))
    for key, value in dec.items():
        assert torch.isfinite(value.float()).all(), key


def test_box2d_is_clamped_to_the_real_image():
    out = blank_outputs(B=1)
    out["heatmap"][0, 0, 12, 20] = 5.0
    out["box2d"][0, :, 12, 20] = torch.tensor([100.0, 100.0, 100.0, 100.0])
    cam = small_camera(1)
    dec = decode(out, **cam, dim_mean=DIM_MEAN, complementary=True)
    assert dec["box2d"][0, 0].tolist() == [0.0, 0.0, 155.0, 91.0]  # (W - 1, H - 1), not the 160 x 96 canvas


def test_score_uses_the_combined_sigma(scene):
    out = targets_to_outputs(scene, dim_mean=MEAN, log_sigma=math.log(0.5))
    dec = run(scene, out)
    v = dec["valid"][0]
    torch.testing.assert_close(dec["sigma"][0][v], torch.full((4,), 0.5))
    torch.testing.assert_close(dec["score"][0][v], dec["heat"][0][v] * 0.5)
    out = targets_to_outputs(scene, dim_mean=MEAN, log_sigma=1.0)  # sigma e > 1: score 0, still listed
    dec = run(scene, out)
    assert (dec["score"][0][dec["valid"][0]] == 0).all()


def test_tls_recovers_lines_and_handles_vertical_and_degenerate_points():
    u = torch.arange(0.0, 50.0).expand(3, 50)
    v = torch.stack((0.1 * u[0] + 7.0, -0.3 * u[0] + 40.0, torch.full((50,), 3.0)))
    k, b = fit_line_tls(u, v, torch.ones(3, 50))
    torch.testing.assert_close(k, torch.tensor([0.1, -0.3, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([7.0, 40.0, 3.0]), atol=1e-4, rtol=0)
    # every point in one column (vertical) and a single point: finite
    k, b = fit_line_tls(torch.full((2, 50), 10.0), torch.stack((torch.arange(50.0), torch.zeros(50))),
                        torch.stack((torch.ones(50), torch.nn.functional.one_hot(torch.tensor(3), 50).float())))
    assert torch.isfinite(k).all() and torch.isfinite(b).all()


def test_ransac_ignores_outlier_columns_and_repeats():
    g = torch.Generator().manual_seed(0)
    u = torch.arange(0.0, 80.0).expand(2, 80).clone()
    v = 0.05 * u + 20.0
    v[:, 10:30] = 70.0 + torch.rand(2, 20, generator=g)  # a quarter of the columns see clutter
    w = torch.ones(2, 80)
    k_ls, b_ls = fit_line_tls(u, v, w)
    k_r, b_r = fit_line_ransac(u, v, w, seed=3)
    assert (k_ls - 0.05).abs().max() > 0.1  # least squares is pulled away
    torch.testing.assert_close(k_r, torch.full((2,), 0.05), atol=1e-5, rtol=0)
    torch.testing.assert_close(b_r, torch.full((2,), 20.0), atol=1e-4, rtol=0)
    k_again, _ = fit_line_ransac(u, v, w, seed=3)
    assert torch.equal(k_r, k_again)


def test_horizon_fit_uses_only_unpadded_columns():
    pad = torch.tensor([[8, 0]])
    size = torch.tensor([[100, 64]])
    cols = valid_columns(pad, size, 40, 4)
    assert cols[0].nonzero()[[0, -1], 0].tolist() == [2, 26]  # ceil(8/4) .. (8 + 99)//4
    hz = torch.full((1, 1, 16, 40), -5.0)
    hz[0, 0, 5, :] = 5.0  # the line v_out = 5
    hz[0, 0, 15, :2] = 9.0  # padded columns hold garbage
    hz[0, 0, 0, 27:] = 9.0
    k, b_h = fit_horizon(hz, pad=pad, image_size=size, down_ratio=4)
    torch.testing.assert_close(k, torch.zeros(1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b_h, torch.tensor([20.0]), atol=1e-4, rtol=0)  # 4 * 5 - pad_y


@pytest.mark.parametrize("kind", ["absent", "vertical", "noise"])
@pytest.mark.parametrize("method", ["ls", "ransac"])
def test_degenerate_horizon_heatmaps_give_finite_detections(scene, kind, method):
    out = targets_to_outputs(scene, dim_mean=MEAN)
    hz = torch.full_like(out["horizon"], -4.6)
    if kind == "vertical":
        hz[..., :, 150] = 3.0
        hz[..., :, 151] = 2.0
    elif kind == "noise":
        hz = torch.randn(hz.shape, generator=torch.Generator().manual_seed(0))
    out["horizon"] = hz
    dec = run(scene, out, horizon_fit=method)
    assert int(dec["valid"].sum()) == 4
    for key, value in dec.items():
        assert torch.isfinite(value).all(), (kind, key)
    assert ((dec["y_glo"] >= -2.14) & (dec["y_glo"] <= 4.09)).all()


def test_baseline_has_four_depths_and_no_plane(scene):
    out = targets_to_outputs(scene, dim_mean=MEAN, complementary=False)
    dec = run(scene, out, complementary=False)
    v = dec["valid"][0]
    assert dec["depths"].shape[-1] == 4 and dec["sigmas"].shape[-1] == 4
    torch.testing.assert_close(dec["depth"][0][v].sort().values, scene["depth"][0][:4].sort().values,
                               rtol=1e-5, atol=1e-5)
    assert torch.isnan(dec["y_glo"]).all() and torch.isnan(dec["ground_plane"]).all()
    # with a given plane the baseline still reports y_glo (analysis of the baseline)
    dec = run(scene, out, complementary=False, y_source="plane", plane=scene["ground_plane"])
    order = dec["depth"][0][v].argsort()
    torch.testing.assert_close(dec["y_glo"][0][v][order], scene["location"][0, scene["depth"][0][:4].argsort(), 1],
                               atol=1e-3, rtol=0)


def test_fixed_plane_gives_camera_height(scene):
    dec = run(scene, targets_to_outputs(scene, dim_mean=MEAN), y_source="fixed", camera_height=1.7)
    torch.testing.assert_close(dec["y_glo"], torch.full_like(dec["y_glo"], 1.7), atol=1e-4, rtol=0)
    torch.testing.assert_close(dec["ground_plane"][0], torch.tensor([0.0, -1.0, 0.0, 1.7]))


def test_mask_invalid_groups(scene):
    out = targets_to_outputs(scene, dim_mean=MEAN)
    # object 0: push corners 0 and 4 (depth group "corner_02") far left of the image, with a wrong height
    x, y = scene["center"][0, 0].tolist()
    kp = out["keypoints"][0, :, y, x].reshape(10, 2)
    kp[0, 0] = kp[4, 0] = -200.0
    kp[4, 1] -= 20.0
    out["keypoints"][0, :, y, x] = kp.reshape(20)
    plain = run(scene, out, y_source="plane", plane=scene["ground_plane"])
    masked = run(scene, out, y_source="plane", plane=scene["ground_plane"], mask_invalid_groups=True)
    j = int(((plain["peak"][0] == scene["center"][0, 0].float()).all(-1)).nonzero()[0, 0])
    z = scene["depth"][0, 0]
    assert masked["branch_valid"][0, j].tolist() == [True, True, False, True, True, False, True]
    assert abs(float(plain["depth"][0, j] - z)) > 0.05
    torch.testing.assert_close(masked["depth"][0, j], z, rtol=1e-4, atol=1e-4)
    assert plain["branch_valid"].all()


def test_kitti_objects_and_result_lines(scene):
    dec = run(scene, targets_to_outputs(scene, dim_mean=MEAN), y_source="plane", plane=scene["ground_plane"])
    objs = to_kitti_objects(dec, 0, ("Car",))
    assert len(objs) == 4
    assert [o.score for o in objs] == sorted([o.score for o in objs], reverse=True)
    lines = result_lines(dec, 0, ("Car",))
    parsed = [parse_label_line(line, require_score=True) for line in lines]
    by_z = sorted(parsed, key=lambda o: o.location[2])
    gt = sorted(range(4), key=lambda m: float(scene["location"][0, m, 2]))
    for o, m in zip(by_z, gt):
        assert o.type == "Car"
        assert max(abs(a - b) for a, b in zip(o.location, scene["location"][0, m].tolist())) < 0.01
        assert max(abs(a - b) for a, b in zip(o.dims, scene["dims"][0, m].tolist())) < 0.01
    with pytest.raises(ValueError, match="class index"):
        to_kitti_objects(dec, 0, ())


def test_decode_keeps_the_outputs_device_and_needs_no_grad(scene):
    out = {k: v.requires_grad_(True) for k, v in targets_to_outputs(scene, dim_mean=MEAN).items()}
    with torch.no_grad():
        dec = run(scene, out)
    assert all(v.device == out["heatmap"].device for v in dec.values())


def test_decode_at_given_indices(scene):
    # the analysis decodes at the ground-truth centres; the padded slots are decoded too (caller masks them)
    out = targets_to_outputs(scene, dim_mean=MEAN)
    idx = scene["center"][..., 1] * 320 + scene["center"][..., 0]  # [B, M]
    dec = run(scene, out, indices=idx, index_cls=scene["cls"], y_source="plane", plane=scene["ground_plane"])
    m = scene["mask"][0]
    assert torch.equal(dec["valid"], scene["mask"]) and dec["depths"].shape == (1, 8, 7)  # threshold still applies
    torch.testing.assert_close(dec["location"][0][m], scene["location"][0][m], atol=2e-3, rtol=0)
    torch.testing.assert_close(dec["peak"][0][m], scene["center"][0][m].float())
    torch.testing.assert_close(dec["depths"][0][m], scene["depth"][0][m, None].expand(-1, 7), rtol=1e-4, atol=1e-4)
