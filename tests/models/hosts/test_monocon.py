"""MonoCon host: head shapes and init, the target encoder, every loss term against its formula computed by
hand here, decode of perfect outputs back to the ground truth, and that a few steps lower the loss."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.geometry import Calibration, box_center, box_corners
from monocd.models.hosts import monocon as mc
from tests.models.helpers import SCENE_BOXES, SCENE_BOXES_2, make_scene

OUT = (96, 320)  # (Ho, Wo) of make_scene's 1280 x 384 canvas


@pytest.fixture(scope="module")
def scene():
    return make_scene([SCENE_BOXES, SCENE_BOXES_2])


@pytest.fixture(scope="module")
def targets(scene):
    return mc.encode_targets(scene, num_classes=1, out_size=OUT)


def perfect_outputs(t: dict, *, log_sigma: float = 0.0, scale: float = 15.0) -> dict[str, torch.Tensor]:
    """Raw maps that decode exactly to the targets ``t`` (values at each object's integer 2D centre)."""
    mask = t["mask"]
    B, M = mask.shape
    Ho, Wo = t["heatmap"].shape[-2:]
    bins = torch.nn.functional.one_hot(t["ori_bin"], mc.NUM_BINS).float()
    values = {
        "wh": t["wh"], "offset_2d": t["offset_2d"], "keypoints": t["keypoints"].reshape(B, M, 18),
        "dims": t["dims"], "depth": -torch.log(t["depth"].clamp(min=1e-3))[..., None],
        "depth_log_sigma": torch.full((B, M, 1), log_sigma),
        "ori_cls": scale * (2 * bins - 1), "ori_offset": t["ori_res"][..., None].expand(B, M, mc.NUM_BINS),
    }
    out = {"heatmap": torch.where(t["heatmap"] >= 1, scale, -scale),
           "kpt_heatmap": torch.where(t["kpt_heatmap"] >= 1, scale, -scale),
           "kpt_offset": torch.zeros(B, 2, Ho, Wo)}
    b_idx, m_idx = mask.nonzero(as_tuple=True)
    pix = t["index"][b_idx, m_idx]
    for key, val in values.items():
        maps = torch.zeros(B, val.shape[-1], Ho * Wo)
        maps[b_idx, :, pix] = val[b_idx, m_idx].float()
        out[key] = maps.reshape(B, -1, Ho, Wo)
    kb, km, kk = t["kpt_inside"].nonzero(as_tuple=True)
    flat = out["kpt_offset"].reshape(B, 2, -1)
    flat[kb, :, t["kpt_index"][kb, km, kk]] = t["kpt_offset"][kb, km, kk]
    return out


# -- network ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("norm", ["an", "bn"])
def test_head_shapes_init_and_aux_heads_only_in_training(norm):
    head = mc.MonoConHead(16, 3, head_conv=8, norm=norm)
    x = torch.randn(2, 16, 6, 10)
    out = head(x)
    expect = {"heatmap": 3, "wh": 2, "offset_2d": 2, "keypoints": 18, "kpt_heatmap": 9, "kpt_offset": 2, "dims": 3,
              "depth": 1, "depth_log_sigma": 1, "ori_cls": 12, "ori_offset": 12}
    assert {k: v.shape[1] for k, v in out.items()} == expect
    assert all(v.shape == (2, expect[k], 6, 10) for k, v in out.items())
    # heatmap priors 0.1; regression outputs start near 0 (N(0, 0.001) convs)
    assert torch.allclose(head.heads["heatmap"][-1].bias, torch.full((3,), math.log(0.1 / 0.9)))
    assert torch.allclose(head.heads["kpt_heatmap"][-1].bias, torch.full((9,), math.log(0.1 / 0.9)))
    assert float(out["dims"].detach().abs().max()) < 0.05
    head.eval()
    assert set(head(x)) == set(expect) - {"kpt_heatmap", "kpt_offset"}
    assert set(head(x, aux=True)) == set(expect)


def test_attentive_norm_matches_its_formula():
    torch.manual_seed(0)
    an = mc.AttentiveBatchNorm2d(4, 3).train()
    x = torch.randn(2, 4, 5, 6) * 2 + 1
    y = an(x)
    mean, var = x.mean((0, 2, 3), keepdim=True), x.var((0, 2, 3), unbiased=False, keepdim=True)
    xn = (x - mean) / torch.sqrt(var + an.eps)
    stat = x.mean((2, 3)) / torch.sqrt(x.var((2, 3)) + 1e-3)  # [B, C] per-image mean / std (unbiased var)
    t = stat @ an.attn_conv.weight[:, :, 0, 0].T  # [B, K]
    t = (t - t.mean(0)) / torch.sqrt(t.var(0, unbiased=False) + an.attn_bn.eps)  # BN over the batch
    a = torch.clamp(t + 3, 0, 6) / 6
    ref = (a @ an.mix_weight)[..., None, None] * xn + (a @ an.mix_bias)[..., None, None]
    assert torch.allclose(y, ref, atol=1e-5)


# -- targets ------------------------------------------------------------------------------------------------
def test_gaussian_radius_is_the_corrected_cornernet_root():
    h, w, o = 10.0, 20.0, 0.3
    r1 = ((h + w) + math.sqrt((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
    r2 = (2 * (h + w) + math.sqrt(4 * (h + w) ** 2 - 16 * (1 - o) * w * h)) / 8
    r3 = (-2 * o * (h + w) + math.sqrt(4 * o * o * (h + w) ** 2 - 16 * o * (o - 1) * w * h)) / (8 * o)
    got = float(mc.gaussian_radius(torch.tensor(h), torch.tensor(w)))
    assert got == pytest.approx(min(r1, r2, r3), rel=1e-6)


def test_encoded_targets_by_hand(scene, targets):
    b, m = 0, 1
    pad = scene["pad"][b].float()
    box = (scene["box2d"][b, m] + pad.repeat(2)) / 4
    ct = torch.stack(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2))
    ci = ct.floor()
    assert torch.equal(targets["offset_2d"][b, m], ct - ci)
    assert torch.allclose(targets["wh"][b, m], box[2:] - box[:2])
    assert int(targets["index"][b, m]) == int(ci[1]) * OUT[1] + int(ci[0])
    # 2D-centre Gaussian: 1 at the integer centre, exp(-1 / (2 sigma^2)) one pixel right
    r = int(mc.gaussian_radius(box[3] - box[1], box[2] - box[0]))
    assert r >= 1
    sigma = (2 * r + 1) / 6
    x, y = int(ci[0]), int(ci[1])
    assert float(targets["heatmap"][b, 0, y, x]) == 1.0
    assert float(targets["heatmap"][b, 0, y, x + 1]) == pytest.approx(math.exp(-1 / (2 * sigma ** 2)), rel=1e-5)
    # keypoints: projected corners and 3D centre, relative to the integer centre
    calib = Calibration(scene["P2"][b])
    loc, dims, ry = scene["location"][b, m], scene["dims"][b, m], scene["ry"][b, m]
    uv, _ = calib.project(box_corners(loc, dims, ry))  # [8, 2]
    c3d, _ = calib.project(box_center(loc, dims))
    kp = torch.cat((uv, c3d[None]), 0)
    kp_out = (kp + pad) / 4
    assert torch.allclose(targets["keypoints"][b, m], kp_out - ci, atol=1e-4)
    # auxiliary keypoint heatmaps peak at the floor of each keypoint, sub-pixel offsets the rest
    for k in range(9):
        kx, ky = (int(v) for v in kp_out[k].floor())
        assert float(targets["kpt_heatmap"][b, k, ky, kx]) == 1.0
    assert torch.allclose(targets["kpt_offset"][b, m], kp_out - kp_out.floor(), atol=1e-4)
    # alpha bins of 30 deg centred at 0, 30, ...: residual in [-15, 15) deg
    alpha = float(scene["alpha"][b, m])
    k = int(((alpha + math.pi / 12) % (2 * math.pi)) // (math.pi / 6))
    assert int(targets["ori_bin"][b, m]) == k
    res = (alpha - k * math.pi / 6 + math.pi) % (2 * math.pi) - math.pi
    assert float(targets["ori_res"][b, m]) == pytest.approx(res, abs=1e-5)


def test_keypoints_outside_the_image_get_no_heatmap_but_an_offset():
    scene = make_scene([[(-3.0, 4.0, 1.5, 1.6, 3.9, 0.2, 0)]])  # a near car: corners leave the image
    t = mc.encode_targets(scene, num_classes=1, out_size=OUT)
    inside = t["kpt_inside"][0, 0]
    assert not bool(inside.all()) and bool(inside.any())
    assert bool(t["keypoint_mask"][0, 0].all())
    peaks = (t["kpt_heatmap"][0] >= 1).flatten(1).any(1)
    assert torch.equal(peaks, inside)


def test_empty_batch_encodes_and_gives_zero_regression_losses():
    scene = make_scene([[], []])
    t = mc.encode_targets(scene, num_classes=1, out_size=OUT)
    assert float(t["heatmap"].sum()) == 0 and float(t["kpt_heatmap"].sum()) == 0
    out = {k: v.requires_grad_() for k, v in perfect_outputs(t).items()}
    terms = mc.compute_losses(out, t)
    for name in ("wh_loss", "offset_loss", "dims_loss", "keypoint_loss", "kpt_offset_loss", "alpha_cls_loss",
                 "alpha_reg_loss", "depth_loss"):
        assert float(terms[name]) == 0.0, name
    assert float(terms["hm_loss"]) > 0  # negatives still count (no positive: divided by 1)
    sum(terms.values()).backward()


# -- losses -------------------------------------------------------------------------------------------------
def test_perfect_outputs_give_the_minimum(targets):
    terms = mc.compute_losses(perfect_outputs(targets), targets)
    assert list(terms) == list(mc.LOSS_NAMES)
    for name, value in terms.items():
        assert abs(float(value)) < 1e-4, (name, float(value))


def _random_outputs(t, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = perfect_outputs(t, log_sigma=0.3)
    return {k: v + 0.5 * torch.randn(v.shape, generator=g) for k, v in out.items()}


def test_every_loss_term_against_its_formula(targets):
    out = _random_outputs(targets)
    terms = mc.compute_losses(out, targets)
    mask = targets["mask"]
    objs = [(b, m) for b in range(mask.shape[0]) for m in range(mask.shape[1]) if mask[b, m]]
    N = len(objs)
    Wo = OUT[1]

    def at(key, b, m, pix=None):
        p = int(targets["index"][b, m]) if pix is None else pix
        return out[key][b, :, p // Wo, p % Wo]

    def focal(logits, tgt):
        p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
        pos = tgt == 1
        loss = -(torch.log(p) * (1 - p) ** 2)[pos].sum() - (torch.log(1 - p) * p ** 2 * (1 - tgt) ** 4)[~pos].sum()
        return loss / max(1, int(pos.sum()))

    expect = {"hm_loss": focal(out["heatmap"], targets["heatmap"]),
              "kpt_hm_loss": focal(out["kpt_heatmap"], targets["kpt_heatmap"])}
    expect["wh_loss"] = 0.1 * sum((at("wh", b, m) - targets["wh"][b, m]).abs().sum() for b, m in objs) / (2 * N)
    expect["offset_loss"] = sum((at("offset_2d", b, m) - targets["offset_2d"][b, m]).abs().sum()
                                for b, m in objs) / (2 * N)
    # the dimension-aware L1 has the value of the plain L1 mean
    expect["dims_loss"] = sum((at("dims", b, m) - targets["dims"][b, m]).abs().sum() for b, m in objs) / (3 * N)
    expect["keypoint_loss"] = sum((at("keypoints", b, m).reshape(9, 2) - targets["keypoints"][b, m]).abs().sum()
                                  for b, m in objs) / (18 * N)
    sub, n_sub = 0.0, 0
    for b, m in objs:
        for k in range(9):
            if targets["kpt_inside"][b, m, k]:
                p = int(targets["kpt_index"][b, m, k])
                sub = sub + (at("kpt_offset", b, m, p) - targets["kpt_offset"][b, m, k]).abs().sum()
                n_sub += 2
    expect["kpt_offset_loss"] = sub / n_sub
    cls_sum, reg_sum, depth_sum = 0.0, 0.0, 0.0
    for b, m in objs:
        k = int(targets["ori_bin"][b, m])
        logit = at("ori_cls", b, m)
        y = torch.zeros(12)
        y[k] = 1
        p = torch.sigmoid(logit)
        cls_sum = cls_sum - (y * torch.log(p) + (1 - y) * torch.log(1 - p)).sum()
        reg_sum = reg_sum + (at("ori_offset", b, m)[k] - targets["ori_res"][b, m]).abs()
        z = 1 / torch.sigmoid(at("depth", b, m)[0]) - 1
        s = at("depth_log_sigma", b, m)[0]
        depth_sum = depth_sum + math.sqrt(2) * torch.exp(-s) * (z - targets["depth"][b, m]).abs() + s
    expect["alpha_cls_loss"] = cls_sum / (12 * N)
    expect["alpha_reg_loss"] = reg_sum / N
    expect["depth_loss"] = depth_sum / N
    assert set(expect) == set(terms)
    for name, value in expect.items():
        assert float(terms[name]) == pytest.approx(float(value), rel=1e-4, abs=1e-6), name


def test_dimension_aware_l1_scales_each_gradient_by_one_over_the_target(targets):
    out = {k: v.clone().requires_grad_(k == "dims") for k, v in _random_outputs(targets, seed=3).items()}
    mc.compute_losses(out, targets)["dims_loss"].backward()
    b, m = 0, 0
    p = int(targets["index"][b, m])
    grad = out["dims"].grad[b, :, p // OUT[1], p % OUT[1]]  # [3]
    err = out["dims"].detach()[b, :, p // OUT[1], p % OUT[1]] - targets["dims"][b, m]
    # d loss / d pred_j = c sign(err_j) / (d*_j 3N), the same c for every coordinate
    c = grad * targets["dims"][b, m] / torch.sign(err)
    assert torch.allclose(c, c[0].expand(3), rtol=1e-4)
    assert float(c[0]) > 0


def test_loss_weights_scale_their_terms(targets):
    out = _random_outputs(targets)
    base = mc.compute_losses(out, targets, weights=mc.MonoConLossWeights(wh=1.0))
    default = mc.compute_losses(out, targets)
    assert float(default["wh_loss"]) == pytest.approx(0.1 * float(base["wh_loss"]), rel=1e-6)
    doubled = mc.compute_losses(out, targets, weights=mc.MonoConLossWeights(depth=2.0, kpt_hm=2.0))
    assert float(doubled["depth_loss"]) == pytest.approx(2 * float(default["depth_loss"]), rel=1e-6)
    assert float(doubled["kpt_hm_loss"]) == pytest.approx(2 * float(default["kpt_hm_loss"]), rel=1e-6)


def test_without_auxiliary_maps_the_auxiliary_terms_are_absent(targets):
    out = perfect_outputs(targets)
    del out["kpt_heatmap"], out["kpt_offset"]
    assert "kpt_hm_loss" not in mc.compute_losses(out, targets)


# -- decode -------------------------------------------------------------------------------------------------
def test_perfect_outputs_decode_to_the_ground_truth(scene, targets):
    out = perfect_outputs(targets, log_sigma=-1.0)
    det = mc.decode(out, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], max_detections=10)
    for b in range(2):
        n = int(scene["mask"][b].sum())
        assert int(det["valid"][b].sum()) == n
        got = det["location"][b][det["valid"][b]]
        gt = scene["location"][b][: n]
        order = [int(torch.cdist(gt[i:i + 1], got).argmin()) for i in range(n)]
        sel = {k: det[k][b][det["valid"][b]][order] for k in ("location", "dims", "ry", "box2d", "depth", "score")}
        assert torch.allclose(sel["location"], gt, atol=2e-3)
        assert torch.allclose(sel["dims"], scene["dims"][b][:n], atol=1e-5)
        dry = (sel["ry"] - scene["ry"][b][:n] + math.pi) % (2 * math.pi) - math.pi
        assert float(dry.abs().max()) < 1e-4
        assert torch.allclose(sel["box2d"], scene["box2d"][b][:n], atol=1e-3)
        # score = heat * exp(-log sigma) (the release's depth confidence)
        assert torch.allclose(sel["score"], torch.sigmoid(torch.tensor(15.0)).clamp(max=1 - 1e-4) * math.e, rtol=1e-5)
    plain = mc.decode(out, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], max_detections=10,
                      depth_confidence=False)
    assert torch.equal(plain["score"], plain["heat"])


def test_decode_gives_valid_kitti_lines(scene, targets):
    from monocd.data.kitti import parse_label_line
    from monocd.models.decode import result_lines

    det = mc.decode(perfect_outputs(targets), P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"])
    lines = result_lines(det, 0, ("Car",))
    assert len(lines) == len(SCENE_BOXES)
    for line in lines:
        obj = parse_label_line(line)
        assert obj.type == "Car" and obj.score is not None


def test_segments_and_ground_point_from_the_corners():
    kp = torch.randn(2, 9, 2) * 50 + 300
    seg = mc.segments(kp)  # [2, 5, 2]
    for k in range(4):
        assert torch.equal(seg[:, k, 0], kp[:, k, 1]) and torch.equal(seg[:, k, 1], kp[:, k + 4, 1])
    assert torch.allclose(seg[:, 4, 0], kp[:, :4, 1].mean(-1)) and torch.allclose(seg[:, 4, 1], kp[:, 4:8, 1].mean(-1))
    assert torch.allclose(mc.ground_uv(kp), kp[:, :4].mean(-2))


# -- training -----------------------------------------------------------------------------------------------
def test_a_few_steps_on_synthetic_maps_lower_the_loss(targets):
    torch.manual_seed(0)
    head = mc.MonoConHead(8, 1, head_conv=8)
    feats = torch.randn(2, 8, *OUT)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(12):
        total = sum(mc.compute_losses(head(feats), targets).values())
        first = float(total) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(total) < 0.7 * first
