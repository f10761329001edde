"""Hand-computed checks of :func:`monocd.models.decode.decode` itself (the survivors of its mutation run):
defaults, the threshold's equality, classes at given indices, the depth and y ranges reaching every branch,
the baseline's NaN plane, dtypes, the score switches and the horizon fit's method / seed / release mode."""

from __future__ import annotations

import math

import torch

from monocd.models.decode import decode
from tests.models.helpers import DIM_MEAN
from tests.models.test_decode import blank_outputs, small_camera
from tests.models.test_mutants_horizon_fit import first_pair, line_through, max_pair_score

# small_camera: fx = fy = 150, (cx, cy) = (78, 40), no translation, pad (2, 2), image 156 x 92; maps 24 x 40, r = 4
FY, CY = 150.0, 40.0
PEAK = (20, 12)  # (x, y) out px -> image px (20 * 4 - 2, 12 * 4 - 2) = (78, 46)
H_CAR = float(DIM_MEAN[0, 0])  # class 0 height 1.5261 (dims raw 0)
Z_DIR = 20.0  # direct depth exp(-raw) with raw = -log(20)
# keypoints: bottoms (0-3, 8) 2.5 out px below the peak, tops (4-7, 9) 2.5 above: rows 56 and 36 img px, 20 px tall
Z_KP = FY * H_CAR / 20.0  # 11.44575, every group
V_BOTTOM = 46.0 + 10.0


def z_comp_eq14(y_glo: float) -> float:
    """Eq. 14 at the segments' midpoint row 46: z = fy (y_glo - H/2) / (46 - cy)."""
    return FY * (y_glo - H_CAR / 2) / (46.0 - CY)


def one_object(B=1, C=3, logit=2.0, log_sigma=0.0, complementary=True):
    """Blank outputs with one object of class 0 at PEAK (image 0): direct depth 20, keypoints 20 px tall."""
    out = blank_outputs(B=B, C=C, complementary=complementary)
    x, y = PEAK
    out["heatmap"][0, 0, y, x] = logit
    out["depth"][0, 0, y, x] = -math.log(Z_DIR)
    kp = torch.zeros(10, 2)
    kp[[0, 1, 2, 3, 8], 1] = 2.5
    kp[[4, 5, 6, 7, 9], 1] = -2.5
    out["keypoints"][0, :, y, x] = kp.reshape(20)
    for key in ("depth_log_sigma", "keypoint_log_sigma", "comp_log_sigma"):
        if key in out:
            out[key][0, :, y, x] = log_sigma
    return out


def dec(out, cam=None, **kw):
    kw.setdefault("complementary", True)
    kw.setdefault("dim_mean", DIM_MEAN)
    return decode(out, **(cam or small_camera(out["heatmap"].shape[0])), **kw)


def test_default_max_detections_is_50():
    """kills x_decode__mutmut_2: without max_detections, K = 50 (< C Ho Wo = 3 * 24 * 40 = 2880)."""
    d = dec(one_object())
    assert d["cls"].shape == (1, 50) and d["depths"].shape == (1, 50, 7)


def test_threshold_keeps_a_score_equal_to_it():
    """kills x_decode__mutmut_61: logit 0 gives heat sigmoid(0) = 0.5 exactly; threshold 0.5 keeps it
    (heat >= threshold), the other peaks (heat clamped to 1e-4) are not valid."""
    d = dec(one_object(logit=0.0), score_threshold=0.5, max_detections=5)
    assert d["heat"][0, 0].item() == 0.5
    assert d["valid"][0].tolist() == [True, False, False, False, False]


def test_given_indices_read_their_classes():
    """kills x_decode__mutmut_51, 56: at pix 12 * 40 + 20 = 500 with index_cls 2 the heat is class 2's
    sigmoid(2) (class 0 holds -1), cls is 2 and dims are DIM_MEAN[2] (raw 0)."""
    out = one_object(logit=-1.0)
    out["heatmap"][0, 2, PEAK[1], PEAK[0]] = 2.0
    d = dec(out, indices=torch.tensor([[500]]), index_cls=torch.tensor([[2]]), y_source="fixed")
    assert d["cls"].tolist() == [[2]]
    torch.testing.assert_close(d["heat"], torch.tensor([[1 / (1 + math.exp(-2.0))]]))
    torch.testing.assert_close(d["dims"][0, 0], DIM_MEAN[2])


def test_depth_range_reaches_every_branch():
    """kills x_decode__mutmut_96, 144, 261, 266: with depth_range (0.5, 10) every branch is clamped to 10:
    direct 20, keypoint fy H / 20 = 11.45, complementary (fixed y 1.65, Eq. 14) 150 (1.65 - H/2) / 6 = 22.17
    (all inside the default (0.1, 100), which the mutants use; 261 leaves the complementary ones unclamped)."""
    out = one_object()
    # the unclamped values, by hand, with the default range
    d = dec(out, y_source="fixed", max_detections=1)
    expected = torch.tensor([Z_DIR] + [Z_KP] * 3 + [z_comp_eq14(1.65)] * 3)
    torch.testing.assert_close(d["depths"][0, 0], expected)
    d = dec(out, y_source="fixed", max_detections=1, depth_range=(0.5, 10.0))
    torch.testing.assert_close(d["depths"][0, 0], torch.full((7,), 10.0), rtol=0, atol=0)
    torch.testing.assert_close(d["depth"][0, 0], torch.tensor(10.0))


def test_y_range_reaches_the_plane_height():
    """kills x_decode__mutmut_216: the flat road y = 1.65 with y_range (-1, 1.2) gives y_glo 1.2 (default range:
    1.65), and the complementary depths follow it: 150 (1.2 - H/2) / 6."""
    d = dec(one_object(), y_source="fixed", max_detections=1, y_range=(-1.0, 1.2))
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(1.2))
    torch.testing.assert_close(d["depths"][0, 0, 4:], torch.full((3,), z_comp_eq14(1.2)))


def test_y_range_reaches_the_local_height():
    """kills x_decode__mutmut_225: y_source 'local' unprojects the bottom centre (78, 56) at the merged host depth
    (20 + 3 * 11.45) / 4 (equal sigmas): y = (56 - 40) z / 150 = 1.449, clamped by y_range (-1, 1) to 1."""
    z = (Z_DIR + 3 * Z_KP) / 4
    y_local = (V_BOTTOM - CY) * z / FY
    d = dec(one_object(), y_source="local", max_detections=1)
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(y_local))
    d = dec(one_object(), y_source="local", max_detections=1, y_range=(-1.0, 1.0))
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(1.0))


def test_baseline_without_plane_reports_nan_float32_lines_and_four_branches():
    """kills x_decode__mutmut_233, 237, 241, 242, 247, 251, 252, 272: the baseline with y_source 'horizon' (no
    horizon head) gives horizon_line [B, 2] and ground_plane [B, 4] of NaN in float32, also when torch's
    default dtype is float64 (whose camera tensors, made under it, are float64 too: also kills 19, 22, 24);
    branch_valid lists 4 branches (direct, 3 keypoint), all True."""
    out = one_object(B=2, complementary=False)
    old = torch.get_default_dtype()
    try:
        for default in (torch.float32, torch.float64):
            torch.set_default_dtype(default)
            d = dec(out, complementary=False, max_detections=5)
            assert d["horizon_line"].shape == (2, 2) and d["horizon_line"].dtype == torch.float32
            assert d["ground_plane"].shape == (2, 4) and d["ground_plane"].dtype == torch.float32
            assert torch.isnan(d["horizon_line"]).all() and torch.isnan(d["ground_plane"]).all()
            assert d["branch_valid"].shape == (2, 5, 4) and d["branch_valid"].all()
            torch.testing.assert_close(d["depths"][0, 0], torch.tensor([Z_DIR] + [Z_KP] * 3, dtype=torch.float32))
    finally:
        torch.set_default_dtype(old)


def test_float64_camera_inputs_give_float32_detections():
    """kills x_decode__mutmut_19, 22, 24, 27, 29, 405: P2, pad and image_size in float64 still decode in float32:
    keypoints (78, 56) / (78, 36) img px, location (0, 0.04 z + H/2, z) with z the mean of the 7 depths
    (equal sigmas), box (19 * 4 - 2, 11 * 4 - 2, 120 * 4 - 2, 112 * 4 - 2) clamped to (W - 1, H - 1) = (155, 91)."""
    out = one_object()
    out["box2d"][0, :, PEAK[1], PEAK[0]] = torch.tensor([1.0, 1.0, 100.0, 100.0])
    cam = {k: v.to(torch.float64) for k, v in small_camera(1).items()}
    d = dec(out, cam, y_source="fixed", max_detections=1)
    for key, value in d.items():
        if value.is_floating_point():
            assert value.dtype == torch.float32, key
    kp = d["keypoints"][0, 0]
    torch.testing.assert_close(kp[8], torch.tensor([78.0, 56.0]))
    torch.testing.assert_close(kp[9], torch.tensor([78.0, 36.0]))
    z = (Z_DIR + 3 * Z_KP + 3 * z_comp_eq14(1.65)) / 7
    torch.testing.assert_close(d["location"][0, 0], torch.tensor([0.0, (46.0 - CY) * z / FY + H_CAR / 2, z]))
    torch.testing.assert_close(d["box2d"][0, 0], torch.tensor([74.0, 42.0, 155.0, 91.0]))


def test_score_switch_and_sigma_lower_clamp():
    """kills x_decode__mutmut_303, 307: score = heat (1 - clamp(sigma, 0.01, 1)) or, with
    uncertainty_as_confidence=False, heat. All 7 sigmas 0.5: score heat / 2, or heat when off; all 7 sigmas
    0.001: sigma clamped to 0.01, score 0.99 heat."""
    heat = 1 / (1 + math.exp(-2.0))
    out = one_object(log_sigma=math.log(0.5))
    d = dec(out, y_source="fixed", max_detections=1)
    torch.testing.assert_close(d["score"][0, 0], torch.tensor(heat * 0.5))
    d = dec(out, y_source="fixed", max_detections=1, uncertainty_as_confidence=False)
    torch.testing.assert_close(d["score"][0, 0], torch.tensor(heat))
    d = dec(one_object(log_sigma=math.log(0.001)), y_source="fixed", max_detections=1)
    torch.testing.assert_close(d["sigma"][0, 0], torch.tensor(0.001))
    torch.testing.assert_close(d["score"][0, 0], torch.tensor(heat * 0.99))


def test_released_semantics_fit_the_clamped_horizon():
    """kills x_decode__mutmut_191, 202: every column's horizon logits are 10 at row 3 and 12 at row 7; both clamp
    to 1 - 1e-4, so the release's fit takes the first, row 3: the line v_out = 3, b_h = 4 * 3 - pad_y = 10
    (the exact fit on the logits takes row 7: 26)."""
    out = one_object()
    out["horizon"][:] = -5.0
    out["horizon"][0, 0, 3, :] = 10.0
    out["horizon"][0, 0, 7, :] = 12.0
    d = dec(out, released_semantics=True, max_detections=1)
    torch.testing.assert_close(d["horizon_line"], torch.tensor([[0.0, 10.0]]), rtol=0, atol=1e-5)
    d = dec(out, max_detections=1)
    torch.testing.assert_close(d["horizon_line"], torch.tensor([[0.0, 26.0]]), rtol=0, atol=1e-5)


def test_horizon_fit_method_reaches_the_fit():
    """kills x_decode__mutmut_200: columns 1..29 of the real image (pad 2, W 156: columns 1..39) have their
    horizon maximum at row 5, columns 30..39 at row 20. RANSAC keeps the 29 row-5 columns: k = 0,
    b_h = 4 * 5 - 2 = 18 (least squares is pulled to a slope)."""
    out = one_object()
    out["horizon"][:] = -5.0
    out["horizon"][0, 0, 5, :30] = 5.0
    out["horizon"][0, 0, 20, 30:] = 5.0
    d = dec(out, horizon_fit="ransac", max_detections=1)
    torch.testing.assert_close(d["horizon_line"], torch.tensor([[0.0, 18.0]]), rtol=0, atol=1e-4)
    d = dec(out, horizon_fit="ls", max_detections=1)
    assert abs(float(d["horizon_line"][0, 0])) > 0.1


def test_ransac_seed_reaches_the_fit():
    """kills x_decode__mutmut_7, 201: three column maxima (0, 0), (1, 10), (2, 3) (out px; maps 12 x 3, pad 0,
    W 12: all 3 columns real), no three within 1 px of a line, so every hypothesis scores 2 and RANSAC returns
    the line through the first distinct drawn pair of torch.rand((1, 256, 2)) seeded with the seed: seed 0
    (default) pair (1, 2): k = -7, b_h = 4 * 17 = 68; seed 3 pair (1, 0): k = 10, b_h = 0."""
    out = blank_outputs(B=1, C=1, Ho=12, Wo=3)
    out["horizon"][:] = -5.0
    rows = torch.tensor([0.0, 10.0, 3.0])
    for col, row in enumerate(rows.long().tolist()):
        out["horizon"][0, 0, row, col] = 5.0
    cam = {"P2": torch.tensor([[[50.0, 0, 6.0, 0], [0, 50.0, 24.0, 0], [0, 0, 1, 0]]]),
           "pad": torch.tensor([[0, 0]]), "image_size": torch.tensor([[12, 48]])}
    u, w = torch.arange(3.0), torch.ones(3)
    assert max_pair_score(u, rows, w, 1.0) == 2
    for seed, pair, line in ((None, (1, 2), (-7.0, 68.0)), (3, (1, 0), (10.0, 0.0))):
        kw = {} if seed is None else {"ransac_seed": seed}
        assert first_pair(w, 1, 0, 256, seed or 0) == pair
        k, b_out = line_through(u, rows, *pair)
        assert (k, 4 * b_out) == line
        d = dec(out, cam, horizon_fit="ransac", max_detections=1, **kw)
        torch.testing.assert_close(d["horizon_line"], torch.tensor([line]), rtol=0, atol=1e-4)
