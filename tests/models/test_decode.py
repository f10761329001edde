"""The decoder (monocd.models.decode, spec §6, DESIGN §3) against hand computations: peaks and classes,
threshold, 2D-box clamp, degenerate horizons, baseline, invalid-group masking, ablation switches and KITTI
result lines on hand-made scenes; then ``decode`` itself on one hand-made object (defaults, ranges, dtypes,
score switches, the horizon fit's options) and each helper in a section of its own."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.data.kitti import KittiObject, parse_label_line
from monocd.geometry import Calibration
from monocd.models.decode import (
    branch_depths,
    compensated_depths,
    decode,
    decode_alpha,
    decode_dims,
    extract_peaks,
    gather_at,
    heat_peaks,
    keypoint_group_visible,
    keypoint_segments,
    result_lines,
    to_kitti_objects,
)
from tests.models.helpers import (
    DIM_MEAN,
    KITTI_P2,
    SCENE_BOXES,
    eq14_by_hand,
    first_pair,
    line_through,
    make_scene,
    max_pair_score,
    targets_to_outputs,
)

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


# ------------------------------------------------------------------------------------------------------------
# decode: defaults, the threshold, classes at given indices, ranges, dtypes, the score switches and
# the horizon fit's method / seed / release mode, on one hand-made object
# ------------------------------------------------------------------------------------------------------------
# small_camera: fx = fy = 150, (cx, cy) = (78, 40), no translation, pad (2, 2), image 156 x 92; maps 24 x 40, r = 4
SMALL_FY, SMALL_CY = 150.0, 40.0
PEAK = (20, 12)  # (x, y) out px -> image px (20 * 4 - 2, 12 * 4 - 2) = (78, 46)
H_CAR = float(DIM_MEAN[0, 0])  # class 0 height 1.5261 (dims raw 0)
Z_DIR = 20.0  # direct depth exp(-raw) with raw = -log(20)
# keypoints: bottoms (0-3, 8) 2.5 out px below the peak, tops (4-7, 9) 2.5 above: rows 56 and 36 img px, 20 px tall
Z_KP = SMALL_FY * H_CAR / 20.0  # 11.44575, every group
V_BOTTOM = 46.0 + 10.0


def z_comp_eq14(y_glo: float) -> float:
    """Eq. 14 at the segments' midpoint row 46: z = fy (y_glo - H/2) / (46 - cy)."""
    return SMALL_FY * (y_glo - H_CAR / 2) / (46.0 - SMALL_CY)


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
    """Without max_detections, K = 50 (< C Ho Wo = 3 * 24 * 40 = 2880)."""
    d = dec(one_object())
    assert d["cls"].shape == (1, 50) and d["depths"].shape == (1, 50, 7)


def test_threshold_keeps_a_score_equal_to_it():
    """Logit 0 gives heat sigmoid(0) = 0.5 exactly; threshold 0.5 keeps it (heat >= threshold), the other peaks
    (heat clamped to 1e-4) are not valid."""
    d = dec(one_object(logit=0.0), score_threshold=0.5, max_detections=5)
    assert d["heat"][0, 0].item() == 0.5
    assert d["valid"][0].tolist() == [True, False, False, False, False]


def test_given_indices_read_their_classes():
    """At pix 12 * 40 + 20 = 500 with index_cls 2 the heat is class 2's sigmoid(2) (class 0 holds -1), cls is 2
    and dims are DIM_MEAN[2] (raw 0)."""
    out = one_object(logit=-1.0)
    out["heatmap"][0, 2, PEAK[1], PEAK[0]] = 2.0
    d = dec(out, indices=torch.tensor([[500]]), index_cls=torch.tensor([[2]]), y_source="fixed")
    assert d["cls"].tolist() == [[2]]
    torch.testing.assert_close(d["heat"], torch.tensor([[1 / (1 + math.exp(-2.0))]]))
    torch.testing.assert_close(d["dims"][0, 0], DIM_MEAN[2])


def test_depth_range_reaches_every_branch():
    """With depth_range (0.5, 10) every branch is clamped to 10: direct 20, keypoint fy H / 20 = 11.45,
    complementary (fixed y 1.65, Eq. 14) 150 (1.65 - H/2) / 6 = 22.17 (all inside the default (0.1, 100), so
    only the range passed in clamps them, the complementary ones included)."""
    out = one_object()
    # the unclamped values, by hand, with the default range
    d = dec(out, y_source="fixed", max_detections=1)
    expected = torch.tensor([Z_DIR] + [Z_KP] * 3 + [z_comp_eq14(1.65)] * 3)
    torch.testing.assert_close(d["depths"][0, 0], expected)
    d = dec(out, y_source="fixed", max_detections=1, depth_range=(0.5, 10.0))
    torch.testing.assert_close(d["depths"][0, 0], torch.full((7,), 10.0), rtol=0, atol=0)
    torch.testing.assert_close(d["depth"][0, 0], torch.tensor(10.0))


def test_y_range_reaches_the_plane_height():
    """The flat road y = 1.65 with y_range (-1, 1.2) gives y_glo 1.2 (default range:
    1.65), and the complementary depths follow it: 150 (1.2 - H/2) / 6."""
    d = dec(one_object(), y_source="fixed", max_detections=1, y_range=(-1.0, 1.2))
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(1.2))
    torch.testing.assert_close(d["depths"][0, 0, 4:], torch.full((3,), z_comp_eq14(1.2)))


def test_y_range_reaches_the_local_height():
    """``y_source="local"`` unprojects the bottom centre (78, 56) at the merged host depth
    (20 + 3 * 11.45) / 4 (equal sigmas): y = (56 - 40) z / 150 = 1.449, clamped by y_range (-1, 1) to 1."""
    z = (Z_DIR + 3 * Z_KP) / 4
    y_local = (V_BOTTOM - SMALL_CY) * z / SMALL_FY
    d = dec(one_object(), y_source="local", max_detections=1)
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(y_local))
    d = dec(one_object(), y_source="local", max_detections=1, y_range=(-1.0, 1.0))
    torch.testing.assert_close(d["y_glo"][0, 0], torch.tensor(1.0))


def test_baseline_without_plane_reports_nan_float32_lines_and_four_branches():
    """The baseline with y_source 'horizon' (no horizon head) gives horizon_line [B, 2] and ground_plane
    [B, 4] of NaN in float32, also when torch's default dtype is float64 (whose camera tensors, made under it,
    are float64 too); branch_valid lists 4 branches (direct, 3 keypoint), all True."""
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
    """P2, pad and image_size in float64 still decode in float32: keypoints (78, 56) / (78, 36) img px, location
    (0, 0.04 z + H/2, z) with z the mean of the 7 depths (equal sigmas), box
    (19 * 4 - 2, 11 * 4 - 2, 120 * 4 - 2, 112 * 4 - 2) clamped to (W - 1, H - 1) = (155, 91)."""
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
    torch.testing.assert_close(d["location"][0, 0], torch.tensor([0.0, (46.0 - SMALL_CY) * z / SMALL_FY + H_CAR / 2, z]))
    torch.testing.assert_close(d["box2d"][0, 0], torch.tensor([74.0, 42.0, 155.0, 91.0]))


def test_score_switch_and_sigma_lower_clamp():
    """Score = heat (1 - clamp(sigma, 0.01, 1)) or, with uncertainty_as_confidence=False, heat. All 7 sigmas
    0.5: score heat / 2, or heat when off; all 7 sigmas 0.001: sigma clamped to 0.01, score 0.99 heat."""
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
    """Every column's horizon logits are 10 at row 3 and 12 at row 7; both clamp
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
    """Columns 1..29 of the real image (pad 2, W 156: columns 1..39) have their horizon maximum at row 5,
    columns 30..39 at row 20. RANSAC keeps the 29 row-5 columns: k = 0, b_h = 4 * 5 - 2 = 18
    (least squares is pulled to a slope)."""
    out = one_object()
    out["horizon"][:] = -5.0
    out["horizon"][0, 0, 5, :30] = 5.0
    out["horizon"][0, 0, 20, 30:] = 5.0
    d = dec(out, horizon_fit="ransac", max_detections=1)
    torch.testing.assert_close(d["horizon_line"], torch.tensor([[0.0, 18.0]]), rtol=0, atol=1e-4)
    d = dec(out, horizon_fit="ls", max_detections=1)
    assert abs(float(d["horizon_line"][0, 0])) > 0.1


def test_ransac_seed_reaches_the_fit():
    """Three column maxima (0, 0), (1, 10), (2, 3) (out px; maps 12 x 3, pad 0, W 12: all 3 columns real), no
    three within 1 px of a line, so every hypothesis scores 2 and RANSAC returns the line through the first
    distinct drawn pair of torch.rand((1, 256, 2)) seeded with the seed: seed 0 (default) pair (1, 2): k = -7,
    b_h = 4 * 17 = 68; seed 3 pair (1, 0): k = 10, b_h = 0."""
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


# ------------------------------------------------------------------------------------------------------------
# gather_at
# ------------------------------------------------------------------------------------------------------------


def test_gather_at_clamps_indices_to_the_map():
    """Indices below 0 read cell 0, indices at or past H*W read the last cell H*W-1."""
    # feature [1, 2, 2, 3]: channel 0 holds flat index i at cell i, channel 1 holds 10 + i (H*W = 6)
    feature = torch.stack([torch.arange(6.0), 10 + torch.arange(6.0)]).reshape(1, 2, 2, 3)
    index = torch.tensor([[-1, 0, 1, 4, 5, 6, 100]])
    # clamp(index, 0, 5) = [0, 0, 1, 4, 5, 5, 5]
    expected = torch.tensor([[[0.0, 10.0], [0.0, 10.0], [1.0, 11.0], [4.0, 14.0], [5.0, 15.0],
                              [5.0, 15.0], [5.0, 15.0]]])
    torch.testing.assert_close(gather_at(feature, index), expected, rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------------------
# decode_dims, decode_alpha
# ------------------------------------------------------------------------------------------------------------


def test_decode_dims_clamps_class_and_keeps_raw_dtype():
    """dims = exp(raw) * dim_mean[clamp(cls, 0, C-1)], in raw's dtype."""
    dim_mean = torch.tensor([[1.5, 1.6, 3.9], [1.7, 0.6, 0.8]], dtype=torch.float64)  # C = 2
    raw = torch.tensor([[0.0, 0.0, 0.0], [math.log(2.0), 0.0, 0.0], [0.0, 0.0, math.log(0.5)]])
    cls = torch.tensor([-1, 1, 2])  # clamped: 0, 1, 1
    # row 0: exp(0) * mean[0] = (1.5, 1.6, 3.9); row 1: (2 * 1.7, 0.6, 0.8); row 2: (1.7, 0.6, 0.5 * 0.8)
    expected = torch.tensor([[1.5, 1.6, 3.9], [3.4, 0.6, 0.8], [1.7, 0.6, 0.4]])
    out = decode_dims(raw, cls, dim_mean)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, expected)


def test_decode_alpha_rows_and_float64_centres():
    """alpha = wrap(atan2(sin, cos) + centre[argmax(cls[2b+1] - cls[2b])]), exact in float64, shape [N]."""
    ori_cls = torch.zeros(2, 8, dtype=torch.float64)
    ori_offset = torch.zeros(2, 8, dtype=torch.float64)
    # row 0: bin 1 (cls[3] - cls[2] = 2 largest), its pair (sin, cos) = (0, 1): atan2 = 0, alpha = pi/2
    ori_cls[0, 3] = 2.0
    ori_offset[0, 2:4] = torch.tensor([0.0, 1.0])
    # row 1: bin 2 (cls[5] - cls[4] = 3), pair (1, 1): atan2 = pi/4, alpha = pi + pi/4 -> wrapped -3pi/4
    ori_cls[1, 5] = 3.0
    ori_offset[1, 4:6] = torch.tensor([1.0, 1.0])
    expected = torch.tensor([math.pi / 2, -3 * math.pi / 4], dtype=torch.float64)
    out = decode_alpha(ori_cls, ori_offset)
    assert out.shape == (2,)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------------------
# extract_peaks
# ------------------------------------------------------------------------------------------------------------


def test_extract_peaks_onnx_branch_top_k(monkeypatch):
    """Under ONNX export the top-K path gives the same (heat, cls, pix) as by hand."""
    from monocd.models import decode as decode_mod

    monkeypatch.setattr(decode_mod.torch.onnx, "is_in_onnx_export", lambda: True)
    logits = torch.full((1, 2, 3, 4), -10.0)
    logits[0, 0, 0, 0] = 3.0  # class 0, pix 0*4 + 0 = 0
    logits[0, 1, 2, 3] = 2.0  # class 1, pix 2*4 + 3 = 11
    heat, cls, pix = decode_mod.extract_peaks(logits, 2)
    # heat = sigmoid(3) = 0.952574, sigmoid(2) = 0.880797 (inside the clamp)
    torch.testing.assert_close(heat, torch.tensor([[1 / (1 + math.exp(-3)), 1 / (1 + math.exp(-2))]]))
    assert cls.tolist() == [[0, 1]]
    assert pix.tolist() == [[0, 11]]


def test_extract_peaks_ties_in_increasing_flat_index():
    """1024 equal isolated peaks (every 2nd row and column of 64 x 64) come out as pix = y*64 + x in order."""
    logits = torch.full((1, 1, 64, 64), -10.0)
    logits[0, 0, ::2, ::2] = 1.0
    heat, cls, pix = extract_peaks(logits, 1024)
    # expected order: y = 0, 2, .., 62 outer, x = 0, 2, .., 62 inner -> 0, 2, .., 62, 128, 130, ..
    expected = [y * 64 + x for y in range(0, 64, 2) for x in range(0, 64, 2)]
    assert pix[0].tolist() == expected
    assert cls.eq(0).all()
    torch.testing.assert_close(heat, torch.full((1, 1024), 1 / (1 + math.exp(-1.0))))


# ------------------------------------------------------------------------------------------------------------
# branch_depths, compensated_depths, keypoint_segments, _min_segment_height, on a KITTI P2 (float64):
# keypoint depth (Eq. 13) z = fy H / (v_b - v_t) - tz; complementary depth (Eq. 14, eq14) at the segment's
# midpoint row v_m = (v_b + v_t) / 2: z = (fy (y_glo - H/2) + ty - v_m tz) / (v_m - cy); the z_glo form at
# the bottom row v_b and height y_glo, the eq15 form at the top row v_t and height y_glo - H. MonoFlex's
# groups: centre segment (8, 9); corners (0, 4), (2, 6); corners (1, 5), (3, 7).
# ------------------------------------------------------------------------------------------------------------
KITTI_P2_64 = KITTI_P2.to(torch.float64)
FY, CY, TY, TZ = (float(KITTI_P2_64[1, 1]), float(KITTI_P2_64[1, 2]), float(KITTI_P2_64[1, 3]),
                  float(KITTI_P2_64[2, 3]))
#: (bottom, top) keypoint rows of each group's segments
GROUPS = (((8, 9),), ((0, 4), (2, 6)), ((1, 5), (3, 7)))

# two objects: 10 keypoint rows (bottoms 0-3 and 8, tops 4-7 and 9), 3D height H, ground height y_glo
KP_V = [[238.0, 240.0, 242.0, 236.0, 185.0, 186.0, 187.0, 188.0, 239.0, 186.5],
        [207.0, 206.0, 208.0, 207.5, 178.0, 179.0, 178.5, 179.5, 207.5, 178.75]]
HEIGHT = [1.5, 1.6]
Y_GLO = [1.65, 1.5]


def keypoint_depth(vb: float, vt: float, h: float, yg: float) -> float:
    return FY * h / (vb - vt) - TZ


eq14 = eq14_by_hand


def z_glo(vb: float, vt: float, h: float, yg: float) -> float:
    return (FY * yg + TY - vb * TZ) / (vb - CY)


def eq15(vb: float, vt: float, h: float, yg: float) -> float:
    return (FY * (yg - h) + TY - vt * TZ) / (vt - CY)


def grouped(fn, kp_v: list[float], h: float, yg: float) -> list[float]:
    """The mean of ``fn`` over each group's segments."""
    return [sum(fn(kp_v[b], kp_v[t], h, yg) for b, t in pairs) / len(pairs) for pairs in GROUPS]


def clamp(z: float, lo: float, hi: float) -> float:
    return min(max(z, lo), hi)


def tensors():
    return (torch.tensor(KP_V, dtype=torch.float64), torch.tensor(HEIGHT, dtype=torch.float64),
            torch.tensor(Y_GLO, dtype=torch.float64), Calibration(KITTI_P2_64))


def test_keypoint_segments_order_and_shape():
    """Segments ``[N, 5, 2]`` = (v_b, v_t) of (8, 9), (0, 4), (2, 6), (1, 5), (3, 7) for ``kp_v [N, 10]``
    (stacking on dim +2 would give ``[N, 2, 5]``)."""
    kp_v = torch.arange(20.0).reshape(2, 10)  # row n holds 10 n + i at keypoint i
    expected = torch.tensor([[[8.0, 9.0], [0.0, 4.0], [2.0, 6.0], [1.0, 5.0], [3.0, 7.0]]])
    expected = torch.cat((expected, expected + 10))
    seg = keypoint_segments(kp_v)
    assert seg.shape == (2, 5, 2)
    assert torch.equal(seg, expected)


@pytest.mark.parametrize("form, fn", [("eq14", eq14), ("z_glo", z_glo), ("eq15", eq15)])
def test_compensated_depths_forms_by_hand(form, fn):
    """Every argument and the form reach ``grouped_depths``: the 3 grouped complementary depths of each form, unclamped."""
    kp_v, h, yg, calib = tensors()
    out = compensated_depths(kp_v, h, yg, calib, form)
    expected = torch.tensor([grouped(fn, KP_V[n], HEIGHT[n], Y_GLO[n]) for n in range(2)], dtype=torch.float64)
    assert out.shape == (2, 3)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=0)


def test_compensated_depths_default_form_is_eq14_unclamped():
    """Without ``form`` the depths are Eq. 14's; a ground height of -1 m (above the camera) gives negative
    depths, returned unclamped."""
    kp_v, h, _, calib = tensors()
    yg = torch.tensor([1.65, -1.0], dtype=torch.float64)
    expected = torch.tensor([grouped(eq14, KP_V[0], 1.5, 1.65), grouped(eq14, KP_V[1], 1.6, -1.0)],
                            dtype=torch.float64)
    assert (expected[1] < 0).all()
    torch.testing.assert_close(compensated_depths(kp_v, h, yg, calib), expected, rtol=1e-12, atol=0)


def test_branch_depths_with_complementary_depths_by_hand():
    """The complementary part (default form Eq. 14): ``[N, 6]`` = 3 keypoint depths (Eq. 13), then 3 Eq. 14
    depths, each clamped to ``depth_range`` (here (0.1, 35): object 1's keypoint and Eq. 14 depths,
    38.7 .. 41.1 m, go to 35)."""
    kp_v, h, yg, calib = tensors()
    lo, hi = 0.1, 35.0
    out = branch_depths(kp_v, h, calib, y_ground=yg, depth_range=(lo, hi))
    expected = [[clamp(z, lo, hi) for z in grouped(keypoint_depth, KP_V[n], HEIGHT[n], Y_GLO[n])
                 + grouped(eq14, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    assert min(grouped(keypoint_depth, KP_V[1], 1.6, 1.5)) > hi  # the clamp applies
    assert out.shape == (2, 6)
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=0)
    # without a ground height: the 3 keypoint depths alone
    torch.testing.assert_close(branch_depths(kp_v, h, calib, y_ground=None, depth_range=(lo, hi)),
                               out[:, :3], rtol=0, atol=0)


def test_branch_depths_concatenates_on_the_last_dim_of_a_batch():
    """The decoder's ``[B, M, 10]`` rows give ``[B, M, 6]``, the hand-computed rows of the test above for B = 1."""
    kp_v, h, yg, calib = tensors()
    lo, hi = 0.1, 35.0
    out = branch_depths(kp_v[None], h[None], calib, y_ground=yg[None], depth_range=(lo, hi))
    expected = [[clamp(z, lo, hi) for z in grouped(keypoint_depth, KP_V[n], HEIGHT[n], Y_GLO[n])
                 + grouped(eq14, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    assert out.shape == (1, 2, 6)
    torch.testing.assert_close(out, torch.tensor([expected], dtype=torch.float64), rtol=1e-12, atol=0)

@pytest.mark.parametrize("form, fn", [("z_glo", z_glo), ("eq15", eq15)])
def test_branch_depths_passes_comp_form(form, fn):
    """``comp_form`` reaches the complementary depths."""
    kp_v, h, yg, calib = tensors()
    out = branch_depths(kp_v, h, calib, y_ground=yg, comp_form=form)
    expected = [[clamp(z, 0.1, 100.0) for z in grouped(fn, KP_V[n], HEIGHT[n], Y_GLO[n])] for n in range(2)]
    torch.testing.assert_close(out[:, 3:], torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=0)


def test_min_segment_height_raises_only_segments_below_one_thousandth_px():
    """A 0.5 px segment keeps its height (z = fy H / 0.5 - tz), a 0 px and a -2 px one are raised to 1e-3 px
    (z = fy H / 1e-3 - tz); depth range (0.1, 1e7)."""
    v = [100.0] * 10
    v[8], v[9] = 100.5, 100.0  # centre: 0.5 px
    v[0], v[4] = 100.0, 100.0  # corners 0/2: 0 px and 5 px
    v[2], v[6] = 105.0, 100.0
    v[1], v[5] = 98.0, 100.0  # corners 1/3: -2 px and 10 px
    v[3], v[7] = 110.0, 100.0
    H = 1.5
    z_small = FY * H / 1e-3 - TZ
    expected = [FY * H / 0.5 - TZ,
                (z_small + (FY * H / 5.0 - TZ)) / 2,
                (z_small + (FY * H / 10.0 - TZ)) / 2]
    out = branch_depths(torch.tensor([v], dtype=torch.float64), torch.tensor([H], dtype=torch.float64),
                        Calibration(KITTI_P2_64), y_ground=None, depth_range=(0.1, 1e7))
    torch.testing.assert_close(out, torch.tensor([expected], dtype=torch.float64), rtol=1e-9, atol=0)


# ------------------------------------------------------------------------------------------------------------
# keypoint_group_visible
# ------------------------------------------------------------------------------------------------------------
def _visible(points: list[tuple[float, float]], image_size: torch.Tensor, kp_dtype=torch.float32) -> torch.Tensor:
    """Visibility ``[N, 3]`` of rows whose centre bottom keypoint 8 is each point, its top 9 far off the image
    and every other keypoint at (3, 3), inside."""
    kp = torch.full((len(points), 10, 2), 3.0, dtype=kp_dtype)
    kp[:, 9] = -50.0
    kp[:, 8] = torch.tensor(points, dtype=kp_dtype)
    return keypoint_group_visible(kp, image_size)


def test_keypoint_group_visible_edges_are_inclusive():
    """W = 8, H = 6: a segment is visible when one end lies in [0, 7] x [0, 5] (edges included); the centre
    segment (8, 9) has only keypoint 8 to go by."""
    points = [(0.0, 3.0), (0.5, 3.0), (7.0, 3.0), (3.0, 0.0), (3.0, 5.0),  # inside (on or near an edge)
              (-0.5, 3.0), (7.5, 3.0), (8.0, 3.0), (3.0, -0.5), (3.0, 5.5), (3.0, 6.0)]  # outside
    centre = [True] * 5 + [False] * 6
    out = _visible(points, torch.tensor([8, 6]))
    assert out.dtype == torch.bool and out.shape == (11, 3)
    assert out[:, 0].tolist() == centre
    assert out[:, 1:].all()


def test_keypoint_group_visible_needs_every_segment_of_a_group():
    """A corner group is visible only when both its segments have an end on the image: segment (2, 6) of group 1
    entirely off the image hides group 1, segment (1, 5) half on it keeps group 2."""
    kp = torch.full((1, 10, 2), 3.0)
    kp[0, 2] = torch.tensor([-1.0, 3.0])
    kp[0, 6] = torch.tensor([3.0, 9.0])
    kp[0, 5] = torch.tensor([20.0, 3.0])
    assert keypoint_group_visible(kp, torch.tensor([[8, 6]])).tolist() == [[True, False, True]]


def test_keypoint_group_visible_bounds_in_the_keypoints_dtype():
    """W - 1 and H - 1 are computed in the keypoints' dtype. With a bfloat16 image size (512, 384), W - 1 = 511
    and H - 1 = 383 are exact in float32 (but round to 512 and 384 in bfloat16), so u = 511.5 and v = 383.5 are
    off the image, u = 511 and v = 383 on it."""
    size = torch.tensor([512.0, 384.0], dtype=torch.bfloat16)
    out = _visible([(511.5, 3.0), (3.0, 383.5), (511.0, 383.0)], size)
    assert out[:, 0].tolist() == [False, False, True]


# ------------------------------------------------------------------------------------------------------------
# heat_peaks at given indices
# ------------------------------------------------------------------------------------------------------------
def _heat_logits() -> torch.Tensor:
    """[1, 2, 2, 3] logits (C = 2, Ho = 2, Wo = 3): class c, pixel p holds 0.1 (6 c + p) - 0.5."""
    return (torch.arange(12.0) * 0.1 - 0.5).reshape(1, 2, 2, 3)


def _sigmoid_at(c: int, p: int) -> float:
    return 1 / (1 + math.exp(-(0.1 * (6 * c + p) - 0.5)))


@pytest.mark.parametrize("index_dtype", [torch.float32, torch.int32])
def test_heat_peaks_at_given_indices_clamps_pixels_and_classes(index_dtype):
    """The flat pixels are clamped to [0, Ho Wo - 1] = [0, 5] and the classes to [0, C - 1] = [0, 1], both as
    int64 (float or int32 inputs), and the heat read at class c, pixel p (sigmoid of 0.1 (6 c + p) - 0.5)."""
    indices = torch.tensor([[-1, 0, 1, 4, 5, 6, 100]], dtype=index_dtype)
    index_cls = torch.tensor([[1, -1, 0, 1, 2, 1, 0]], dtype=index_dtype)
    pix_exp = [0, 0, 1, 4, 5, 5, 5]
    cls_exp = [1, 0, 0, 1, 1, 1, 0]
    heat, cls, pix, peak = heat_peaks(_heat_logits(), 50, indices, index_cls)
    assert pix.dtype == torch.long and cls.dtype == torch.long
    assert pix.tolist() == [pix_exp] and cls.tolist() == [cls_exp]
    expected = torch.tensor([[_sigmoid_at(c, p) for c, p in zip(cls_exp, pix_exp)]])
    torch.testing.assert_close(heat, expected)
    # peak = (p mod Wo, p div Wo) output px
    assert peak.tolist() == [[[p % 3, p // 3] for p in pix_exp]]


def test_heat_peaks_at_given_indices_default_class_zero():
    """Without classes: class 0 everywhere, pixels clamped to [0, 5]."""
    indices = torch.tensor([[5.0, -3.0, 0.0, 4.0, 7.0]])
    heat, cls, pix, _ = heat_peaks(_heat_logits(), 50, indices)
    assert pix.dtype == torch.long and pix.tolist() == [[5, 0, 0, 4, 5]]
    assert cls.tolist() == [[0] * 5]
    torch.testing.assert_close(heat, torch.tensor([[_sigmoid_at(0, p) for p in (5, 0, 0, 4, 5)]]))


# ------------------------------------------------------------------------------------------------------------
# to_kitti_objects, result_lines
# ------------------------------------------------------------------------------------------------------------
def _decoded() -> dict[str, torch.Tensor]:
    """B = 2 images, K = 3 slots; image 0's valid slots 0 (score 0.25, Car) and 2 (score 0.75, Pedestrian),
    image 1's slots 0, 1 valid. Values exact in float32."""
    return {
        "valid": torch.tensor([[True, False, True], [True, True, False]]),
        "cls": torch.tensor([[0, 1, 1], [0, 0, 1]]),
        "score": torch.tensor([[0.25, 0.875, 0.75], [0.5, 0.625, 0.125]]),
        "alpha": torch.tensor([[0.5, 0.0, -1.25], [0.0, 0.0, 0.0]]),
        "box2d": torch.tensor([[[10.0, 20.0, 30.5, 40.0], [0.0, 0.0, 1.0, 1.0], [1.0, 2.0, 3.0, 4.0]],
                               [[5.0, 5.0, 6.0, 6.0], [7.0, 7.0, 8.0, 8.0], [0.0, 0.0, 1.0, 1.0]]]),
        "dims": torch.tensor([[[1.5, 1.625, 3.875], [1.0, 1.0, 1.0], [1.75, 0.625, 0.875]],
                              [[1.5, 1.5, 4.0], [1.5, 1.5, 4.0], [1.0, 1.0, 1.0]]]),
        "location": torch.tensor([[[1.0, 1.5, 20.0], [0.0, 0.0, 5.0], [-2.5, 1.75, 12.5]],
                                  [[0.0, 1.5, 10.0], [2.0, 1.5, 30.0], [0.0, 0.0, 5.0]]]),
        "ry": torch.tensor([[0.25, 0.0, -1.5], [0.0, 0.5, 0.0]]),
    }


def test_to_kitti_objects_in_decreasing_score_with_zero_truncation_and_occlusion():
    """Image 0's valid slots 2 (score 0.75) then 0 (0.25)."""
    objs = to_kitti_objects(_decoded(), 0, ("Car", "Pedestrian"))
    assert objs == [
        KittiObject(type="Pedestrian", truncated=0.0, occluded=0, alpha=-1.25, box2d=(1.0, 2.0, 3.0, 4.0),
                    dims=(1.75, 0.625, 0.875), location=(-2.5, 1.75, 12.5), ry=-1.5, score=0.75),
        KittiObject(type="Car", truncated=0.0, occluded=0, alpha=0.5, box2d=(10.0, 20.0, 30.5, 40.0),
                    dims=(1.5, 1.625, 3.875), location=(1.0, 1.5, 20.0), ry=0.25, score=0.25),
    ]


def test_result_lines_of_one_image():
    """The lines of image 0 only (its 2 valid objects, not image 1's), with the score as the 16th field."""
    lines = result_lines(_decoded(), 0, ("Car", "Pedestrian"))
    assert lines == [
        "Pedestrian 0.00 0 -1.25 1.00 2.00 3.00 4.00 1.75 0.62 0.88 -2.50 1.75 12.50 -1.50 0.7500",
        "Car 0.00 0 0.50 10.00 20.00 30.50 40.00 1.50 1.62 3.88 1.00 1.50 20.00 0.25 0.2500",
    ]
    assert result_lines(_decoded(), 1, ("Car",))[0].endswith(" 0.6250")
