"""MonoCon host: head shapes and init, the target encoder, every loss term against its formula computed by
hand here, decode of perfect outputs back to the ground truth, and that a few steps lower the loss."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.errors import MonocdError
from monocd.geometry import Calibration, box_center, box_corners, flat_plane
from monocd.models.complementary import ComplementaryBranch, complementary_depths_for, ground_height
from monocd.models.hosts import monocon as mc
from monocd.models.hosts.base import ComplementaryWeights as LossWeights
from monocd.models.hosts.base import LossOptions
from tests.models.helpers import SCENE_BOXES, SCENE_BOXES_2, make_scene

OUT = (96, 320)  # (Ho, Wo) of make_scene's 1280 x 384 canvas


@pytest.fixture(scope="module")
def scene():
    return make_scene([SCENE_BOXES, SCENE_BOXES_2])


def encode(batch: dict) -> dict:
    """The Batch plus MonoCon's targets under their names without the ``mc_`` prefix (test shorthand)."""
    t = mc.monocon_targets(batch, num_classes=1, out_size=OUT)
    short = {k[3:]: v for k, v in t.items()}
    short.update(mask=batch["mask"], dims=batch["dims"], depth=batch["depth"], batch=batch)
    short["keypoint_mask"] = batch["mask"][..., None].expand(*batch["mask"].shape, 9)
    return short


@pytest.fixture(scope="module")
def targets(scene):
    return encode(scene)


def losses(out, t, **kw):
    return mc.compute_losses(out, t["batch"], **kw)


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
    t = encode(scene)
    inside = t["kpt_inside"][0, 0]
    assert not bool(inside.all()) and bool(inside.any())
    assert bool(t["keypoint_mask"][0, 0].all())
    peaks = (t["kpt_heatmap"][0] >= 1).flatten(1).any(1)
    assert torch.equal(peaks, inside)


def test_empty_batch_encodes_and_gives_zero_regression_losses():
    scene = make_scene([[], []])
    t = encode(scene)
    assert float(t["heatmap"].sum()) == 0 and float(t["kpt_heatmap"].sum()) == 0
    out = {k: v.requires_grad_() for k, v in perfect_outputs(t).items()}
    terms = losses(out, t)
    for name in ("wh_loss", "offset_loss", "dims_loss", "keypoint_loss", "kpt_offset_loss", "alpha_cls_loss",
                 "alpha_reg_loss", "depth_loss"):
        assert float(terms[name].detach()) == 0.0, name
    assert float(terms["hm_loss"]) > 0  # negatives still count (no positive: divided by 1)
    sum(terms.values()).backward()


# -- losses -------------------------------------------------------------------------------------------------
def test_perfect_outputs_give_the_minimum(targets):
    terms = losses(perfect_outputs(targets), targets)
    assert list(terms) == list(mc.LOSS_NAMES[:10])  # without the complementary terms
    for name, value in terms.items():
        assert abs(float(value)) < 1e-4, (name, float(value))


def _random_outputs(t, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = perfect_outputs(t, log_sigma=0.3)
    return {k: v + 0.5 * torch.randn(v.shape, generator=g) for k, v in out.items()}


def test_every_loss_term_against_its_formula(targets):
    out = _random_outputs(targets)
    terms = losses(out, targets)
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
    losses(out, targets)["dims_loss"].backward()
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
    base = losses(out, targets, host_weights=mc.MonoConLossWeights(wh=1.0))
    default = losses(out, targets)
    assert float(default["wh_loss"]) == pytest.approx(0.1 * float(base["wh_loss"]), rel=1e-6)
    doubled = losses(out, targets, host_weights=mc.MonoConLossWeights(depth=2.0, kpt_hm=2.0))
    assert float(doubled["depth_loss"]) == pytest.approx(2 * float(default["depth_loss"]), rel=1e-6)
    assert float(doubled["kpt_hm_loss"]) == pytest.approx(2 * float(default["kpt_hm_loss"]), rel=1e-6)


def test_without_auxiliary_maps_the_auxiliary_terms_are_absent(targets):
    out = perfect_outputs(targets)
    del out["kpt_heatmap"], out["kpt_offset"]
    assert "kpt_hm_loss" not in losses(out, targets)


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
                      uncertainty_as_confidence=False)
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
    half = (kp[:, :4, 1] - kp[:, 4:8, 1]).mean(-1) / 2  # centre segment: through the 3D centre, mean edge height
    assert torch.allclose(seg[:, 4, 0], kp[:, 8, 1] + half) and torch.allclose(seg[:, 4, 1], kp[:, 8, 1] - half)
    assert torch.allclose(mc.ground_uv(kp), kp[:, :4].mean(-2))


# -- training -----------------------------------------------------------------------------------------------
def test_a_few_steps_on_synthetic_maps_lower_the_loss(targets):
    torch.manual_seed(0)
    head = mc.MonoConHead(8, 1, head_conv=8)
    feats = torch.randn(2, 8, *OUT)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(12):
        total = sum(losses(head(feats), targets).values())
        first = float(total) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(total) < 0.7 * first


# -- complementary depth ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flat_scene():
    return make_scene([SCENE_BOXES, SCENE_BOXES_2], planes=flat_plane(1.65, dtype=torch.float32))


def _with_comp(out: dict, t: dict, comp_log_sigma: float) -> dict:
    out = dict(out)
    B, _, Ho, Wo = out["heatmap"].shape
    out["comp_log_sigma"] = torch.full((B, 3, Ho, Wo), comp_log_sigma)
    out["horizon"] = torch.where(t["batch"]["horizon_heatmap"] >= 1, 15.0, -15.0)
    return out


def test_host_objects_contract_and_exact_complementary_depths_on_a_flat_road(flat_scene):
    t = encode(flat_scene)
    out = perfect_outputs(t, log_sigma=0.4)
    obj = mc.host_objects(out, index=t["index"], pad=flat_scene["pad"], image_size=flat_scene["image_size"])
    B, M = t["mask"].shape
    assert obj.depths.shape == (B, M, 1) and obj.log_sigmas.shape == (B, M, 1) and obj.height.shape == (B, M)
    assert obj.seg_v.shape == (B, M, 5, 2) and obj.ground_uv.shape == (B, M, 2) and obj.seg_valid.shape == (B, M, 3)
    assert obj.groups == ((4,), (0, 2), (1, 3)) and obj.num_comp == 3
    mask = t["mask"]
    assert torch.allclose(obj.depths[..., 0][mask], flat_scene["depth"][mask], rtol=1e-5)
    # the log std 0.4 of MonoCon's channel is reported as the Laplace scale b = std / sqrt 2
    assert torch.allclose(obj.log_sigmas[mask], torch.full_like(obj.log_sigmas[mask], 0.4 - 0.5 * math.log(2)))
    assert torch.allclose(obj.height[mask], flat_scene["dims"][..., 0][mask], atol=1e-6)
    assert bool(obj.seg_valid[mask].all())
    calib = Calibration(flat_scene["P2"][:, None])
    yg = ground_height(flat_scene["ground_plane"], calib, obj.ground_uv)
    assert torch.allclose(yg[mask], torch.full_like(yg[mask], 1.65), atol=1e-4)
    z = complementary_depths_for(obj, yg, calib)  # [B, M, 3]
    z_gt = flat_scene["depth"][mask]
    # Eq. 14 is exact for every group: the centre segment's midpoint is the 3D centre's row, and opposite
    # corners average to the box centre's depth
    assert torch.allclose(z[mask], z_gt[:, None].expand(-1, 3), rtol=1e-4)


def test_complementary_adds_only_its_two_terms(flat_scene):
    t = encode(flat_scene)
    out = _random_outputs(t, seed=5)
    plain = mc.compute_losses(out, flat_scene)
    out_c = _with_comp(out, t, 0.0)
    with_c = mc.compute_losses(out_c, flat_scene, complementary=True, comp_weights=LossWeights(), y_source="plane")
    assert list(with_c) == [*mc.LOSS_NAMES, "compensated_depth_loss", "horizon_hm_loss"]
    for name, value in plain.items():
        assert torch.equal(with_c[name], value), name
    # compensated depth loss by hand: |z_comp - z*| e^-u + u over valid groups, weight 0.1 (u = 0)
    obj = mc.host_objects(out, index=t["index"], pad=flat_scene["pad"])
    gt_kp = mc.out_to_img(torch.stack((t["index"] % OUT[1], t["index"] // OUT[1]), -1).float()[..., None, :]
                          + t["keypoints"], flat_scene["pad"][:, None, None, :].float(), 4)
    calib = Calibration(flat_scene["P2"][:, None])
    yg = ground_height(flat_scene["ground_plane"], calib, mc.ground_uv(gt_kp))
    z = complementary_depths_for(obj, yg, calib)
    ok = mc.group_valid(t["kpt_inside"]) & t["mask"][..., None]
    expect = 0.1 * (z - flat_scene["depth"][..., None]).abs()[ok].sum() / ok.sum()
    assert float(with_c["compensated_depth_loss"]) == pytest.approx(float(expect), rel=1e-5)
    assert float(with_c["horizon_hm_loss"]) < 1e-3  # perfect horizon logits


def test_decode_with_complementary_merges_four_depths(flat_scene):
    t = encode(flat_scene)
    base = perfect_outputs(t, log_sigma=0.0)
    kw = dict(P2=flat_scene["P2"], pad=flat_scene["pad"], image_size=flat_scene["image_size"], max_detections=10,
              y_source="plane", plane=flat_scene["ground_plane"])
    plain = mc.decode(base, **kw)
    assert plain["depths"].shape[-1] == 1 and bool(torch.isnan(plain["y_glo"]).all()) is False
    confident = mc.decode(_with_comp(base, t, -3.0), complementary=True, **kw)
    doubtful = mc.decode(_with_comp(base, t, 8.0), complementary=True, **kw)
    assert confident["depths"].shape[-1] == 4 and confident["sigmas"].shape[-1] == 4
    v = plain["valid"]
    assert torch.equal(confident["valid"] | ~v, torch.ones_like(v))
    # near-certain complementary depths dominate the merge; near-useless ones leave the direct depth
    z_c = confident["depths"][..., 1:][v]
    w = torch.tensor([math.exp(0.5 * math.log(2)), *(3 * [math.exp(3.0)])])  # 1 / sigma_b
    expect = (confident["depths"][v] * w).sum(-1) / w.sum()
    assert torch.allclose(confident["depth"][v], expect, rtol=1e-5)
    assert torch.allclose(doubtful["depth"][v], plain["depth"][v], rtol=1e-3)
    assert float((z_c[:, 1:] - plain["depth"][v][:, None]).abs().max()) < 0.02
    # only depth-derived fields change: 2D boxes, classes, peaks, dims and alpha stay
    for key in ("box2d", "cls", "peak", "dims", "alpha", "heat", "keypoints"):
        assert torch.equal(confident[key], plain[key]), key


def test_host_module_with_its_branch(flat_scene):
    branch = ComplementaryBranch(8, 8, "paper", own_stems=True, num_depths=3)
    host = mc.MonoConHost(in_channels=8, num_classes=1, head_conv=8, complementary=branch)
    out = host(torch.randn(2, 8, *OUT))
    assert out["horizon"].shape == (2, 1, *OUT) and out["comp_log_sigma"].shape == (2, 3, *OUT)
    assert "kpt_heatmap" in out
    with pytest.raises(Exception, match="3 complementary depths"):
        mc.MonoConHost(in_channels=8, complementary=ComplementaryBranch(8, 8, own_stems=True, num_depths=1))
    terms = host.losses(out, flat_scene, LossOptions(complementary=True, comp_weights=LossWeights()))
    sum(terms.values()).backward()
    assert all(p.grad is not None for p in host.parameters())


def test_per_image_encoder_equals_the_batched_one(kitti_root):
    import cv2

    from monocd.data.dataset import collate
    from monocd.data.kitti import objects_to_arrays, read_label, read_p2, read_plane
    from monocd.data.targets import FilterConfig

    base = kitti_root / "training"
    samples = []
    for frame in ("000000", "000001"):
        H, W = cv2.imread(str(base / "image_2" / f"{frame}.png"), cv2.IMREAD_UNCHANGED).shape[:2]
        labels = objects_to_arrays(read_label(base / "label_2" / f"{frame}.txt"))
        samples.append(mc.encode_targets(labels, read_p2(base / "calib" / f"{frame}.txt"),
                                         read_plane(base / "planes" / f"{frame}.txt"), (W, H),
                                         classes=("Car", "Pedestrian"), filters=FilterConfig.lenient()))
    batch = collate(samples)
    assert int(batch["mask"].sum()) >= 2
    Ho, Wo = batch["heatmap"].shape[-2:]
    again = mc.monocon_targets(batch, num_classes=2, out_size=(Ho, Wo))
    for key in mc.TARGET_KEYS:
        assert torch.allclose(batch[key].to(again[key].dtype), again[key], atol=1e-6), key
    assert float(batch["mc_heatmap"].max()) == 1.0


# -- end to end ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("complementary", [True, False])
def test_monocd_train_with_the_monocon_host(tmp_path, capsys, complementary):
    from monocd.cli import main
    from monocd.data.synthetic import generate_dataset
    from monocd.engine.checkpoint import load_checkpoint

    root = tmp_path / "data"
    generate_dataset(root, frames=4, seed=2, size=(256, 96), val_fraction=0.5)
    out = tmp_path / "run"
    assert main(["train", "configs/tiny_cpu.yaml", "--set", "model.host=monocon", "--set", f"data.root={root}",
                 "--set", "data.synthetic=false", "--set", f"model.complementary={str(complementary).lower()}",
                 "--set", "solver.lr_schedule=onecycle", "--set", "solver.grad_clip=35",
                 "--out", str(out), "--stop-at", "2"]) == 0
    state = load_checkpoint(out / "last.pth", map_location="cpu")["model"]
    assert any(k.startswith("heads.heads.kpt_heatmap.") for k in state)
    assert any(k.startswith("heads.complementary.") for k in state) == complementary
    capsys.readouterr()
    assert main(["eval", str(out / "config.yaml"), "--ckpt", str(out / "last.pth"), "--out", str(tmp_path / "ev"),
                 "--sampling", "recall"]) == 0
    printed = capsys.readouterr().out
    depth_line = next(line for line in printed.splitlines() if line.startswith("depth MAE"))
    assert "direct" in depth_line and ("comp_center" in depth_line) == complementary and "key_" not in depth_line
    from monocd.data.kitti import read_label

    for f in (tmp_path / "ev").glob("*.txt"):
        for obj in read_label(f):
            assert obj.type == "Car" and obj.score is not None and obj.dims[0] == obj.dims[0]


def test_ablation_switches_horizon_only_and_local_y(flat_scene):
    t = encode(flat_scene)
    out = _with_comp(_random_outputs(t, seed=7), t, 0.0)
    kw = dict(complementary=True, comp_weights=LossWeights())
    full = mc.compute_losses(out, flat_scene, y_source="plane", **kw)
    control = mc.compute_losses(out, flat_scene, horizon_only=True, **kw)
    assert "compensated_depth_loss" not in control and torch.equal(control["horizon_hm_loss"], full["horizon_hm_loss"])
    # "lo.": y from the host's bottom-corner mean at its direct depth: with an exact depth within the
    # perspective offset of that mean from the bottom centre's projection (< 4 cm here)
    perfect = _with_comp(perfect_outputs(t), t, 0.0)
    local = mc.compute_losses(perfect, flat_scene, y_source="local", **kw)
    assert 0 < float(local["compensated_depth_loss"]) < 0.03
    det = mc.decode(perfect, P2=flat_scene["P2"], pad=flat_scene["pad"], image_size=flat_scene["image_size"],
                    complementary=True, y_source="local")
    v = det["valid"]
    assert bool(v.any()) and torch.allclose(det["y_glo"][v], torch.full_like(det["y_glo"][v], 1.65), atol=0.04)
    assert bool(torch.isnan(det["ground_plane"]).all())


# -- small functions against their definitions -------------------------------------------------------------
def test_alpha_bins_at_the_wrap_and_at_the_edges():
    w = math.pi / 6
    # bin 0 is centred at 0, bin 11 at -30 deg
    idx, res = mc.alpha_to_bin(torch.tensor([0.0, 0.1, -w, -w + 0.05, math.pi - 0.01]))
    assert idx.tolist() == [0, 0, 11, 11, 6]
    assert torch.allclose(res, torch.tensor([0.0, 0.1, 0.0, 0.05, -0.01]), atol=1e-6)
    # just below -15 deg (one float32 step): the last bin, its residual at the bin's upper edge
    below = torch.nextafter(torch.tensor(-w / 2), torch.tensor(-1.0))
    idx, res = mc.alpha_to_bin(below[None])
    assert idx.tolist() == [11] and float(res[0]) == pytest.approx(w / 2, abs=1e-6)
    # a float32 alpha 3.5e-7 below the -105 deg edge lies in bin 8 (centre -120 deg), not in bin 9; the
    # rounded quotient (alpha + 15 deg) / 30 deg is 9.0 there, its floor division 8
    edge = torch.tensor([-1.8325960636138916])
    assert float(edge.double()[0]) < -7 * math.pi / 12
    idx, res = mc.alpha_to_bin(edge)
    assert idx.tolist() == [8] and float(res[0]) == pytest.approx(w / 2, abs=1e-5)


def test_alpha_bins_keep_float64_precision():
    alpha = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    w = math.pi / 6
    idx, res = mc.alpha_to_bin(alpha)
    k = [math.floor(((a + w / 2) % (2 * math.pi)) / w) for a in alpha.tolist()]
    assert idx.tolist() == k
    expect = [a - kk * w if a - kk * w > -math.pi else a - kk * w + 2 * math.pi for a, kk in zip(alpha.tolist(), k)]
    assert res.dtype == torch.float64
    assert torch.allclose(res, torch.tensor(expect, dtype=torch.float64), rtol=0, atol=1e-12)
    # back: the argmax bin's centre plus its residual, wrapped, in float64 too
    logits = torch.nn.functional.one_hot(idx, 12).double()
    back = mc.bin_to_alpha(logits, res[:, None].expand(-1, 12))
    assert back.dtype == torch.float64
    assert torch.allclose(back, alpha, rtol=0, atol=1e-12)


def test_group_validity_from_the_keypoints_inside():
    def inside(*ks):
        m = torch.zeros(9, dtype=torch.bool)
        m[list(ks)] = True
        return m

    cases = [  # (keypoints inside, (centre, edges 0-4 & 2-6, edges 1-5 & 3-7))
        ((), (False, False, False)),
        ((8,), (True, False, False)),
        ((0, 2), (False, True, False)),  # bottom ends of edges 0 and 2
        ((4, 6), (False, True, False)),  # top ends of edges 0 and 2
        ((0,), (False, False, False)),  # edge 2 missing
        ((2, 4), (False, True, False)),
        ((0, 3), (False, False, False)),  # edges 0 and 3: one of each group
        ((1, 3), (False, False, True)),
        ((5, 7, 8), (True, False, True)),
        ((1, 2), (False, False, False)),  # edges 1 and 2
        ((1,), (False, False, False)),
        ((3, 5), (False, False, True)),
        (tuple(range(9)), (True, True, True)),
    ]
    got = mc.group_valid(torch.stack([inside(*ks) for ks, _ in cases]))
    assert got.tolist() == [list(v) for _, v in cases]


def test_keypoints_out_for_one_image_without_a_batch_axis():
    center = torch.tensor([[10, 20], [30, 5]])
    kp = torch.arange(2 * 10 * 2, dtype=torch.float32).reshape(2, 10, 2)
    off = torch.tensor([[0.5, -0.25], [1.0, 2.0]])
    got = mc.keypoints_out(center, kp, off)  # [M, 9, 2]
    assert got.shape == (2, 9, 2)
    assert torch.equal(got[:, :8], center[:, None].float() + kp[:, :8])
    assert torch.equal(got[:, 8], center.float() + off)
    assert torch.equal(mc.keypoints_out(center[None], kp[None], off[None])[0], got)


P2_A = torch.tensor([[700.0, 0.0, 600.0, 45.0], [0.0, 710.0, 180.0, -0.3], [0.0, 0.0, 1.0, 0.005]],
                    dtype=torch.float64)
P2_B = torch.tensor([[720.0, 0.0, 610.0, -30.0], [0.0, 720.0, 175.0, 0.2], [0.0, 0.0, 1.0, -0.002]],
                    dtype=torch.float64)


def _project_by_hand(P: torch.Tensor, X: list[float]) -> tuple[float, float]:
    P = P.tolist()
    h = [*X, 1.0]
    u, v, w = (sum(P[r][c] * h[c] for c in range(4)) for r in range(3))
    return u / w, v / w


def _segments_by_hand(P, loc, dims, ry):
    """(bottom, top) rows of the 4 vertical edges and the centre segment, from the corner table of
    monocd.geometry.boxes and P2 written out."""
    x, y, z = loc
    h, w, l = dims
    c, s = math.cos(ry), math.sin(ry)
    rows = []
    for sx, sz in ((1, 1), (1, -1), (-1, -1), (-1, 1)):  # corners 0..3 (bottom), 4..7 the same at y - h
        ox, oz = sx * l / 2, sz * w / 2
        px, pz = x + c * ox + s * oz, z - s * ox + c * oz
        rows.append((_project_by_hand(P, [px, y, pz])[1], _project_by_hand(P, [px, y - h, pz])[1]))
    vc = _project_by_hand(P, [x, y - h / 2, z])[1]
    half = sum(b - t for b, t in rows) / 8
    return [*rows, (vc + half, vc - half)]


BOXES_SEG = [([2.0, 1.6, 12.0], [1.5, 1.7, 4.0], 0.4), ([-3.0, 1.7, 25.0], [1.4, 1.6, 3.8], -2.2),
             ([0.5, 1.5, 7.0], [1.7, 0.6, 0.8], 1.3)]


def test_box_segments_are_the_projected_edges_and_centre_by_hand():
    loc = torch.tensor([b[0] for b in BOXES_SEG], dtype=torch.float64)  # [3, 3]
    dims = torch.tensor([b[1] for b in BOXES_SEG], dtype=torch.float64)
    ry = torch.tensor([b[2] for b in BOXES_SEG], dtype=torch.float64)
    seg = mc.MonoConHost.box_segments(loc, dims, ry, Calibration(P2_A.expand(3, 3, 4)))  # one camera per box
    assert seg.shape == (3, 5, 2)
    for n, (lo, d, r) in enumerate(BOXES_SEG):
        assert torch.allclose(seg[n], torch.tensor(_segments_by_hand(P2_A, lo, d, r), dtype=torch.float64),
                              rtol=0, atol=1e-9)
    # a batch [B, M] of boxes, one camera per image broadcasting as [B, 1] (error_source_inputs) and as [B, M]
    Ps = torch.stack((P2_A, P2_B))
    seg2 = mc.MonoConHost.box_segments(loc.expand(2, 3, 3), dims.expand(2, 3, 3), ry.expand(2, 3),
                                       Calibration(Ps[:, None]))
    seg3 = mc.MonoConHost.box_segments(loc.expand(2, 3, 3), dims.expand(2, 3, 3), ry.expand(2, 3),
                                       Calibration(Ps[:, None].expand(2, 3, 3, 4)))
    assert seg2.shape == seg3.shape == (2, 3, 5, 2)
    assert torch.equal(seg2, seg3)
    for b, P in enumerate((P2_A, P2_B)):
        for n, (lo, d, r) in enumerate(BOXES_SEG):
            assert torch.allclose(seg2[b, n], torch.tensor(_segments_by_hand(P, lo, d, r), dtype=torch.float64),
                                  rtol=0, atol=1e-9)


# -- the host module ----------------------------------------------------------------------------------------
def test_host_defaults_are_the_released_widths():
    host = mc.MonoConHost()
    assert host.heads["heatmap"][0].in_channels == 64 and host.heads["heatmap"][0].out_channels == 64
    assert host.heads["heatmap"][-1].out_channels == 1 and host.dir_stem[0].out_channels == 64
    assert isinstance(host.heads["wh"][1], mc.AttentiveBatchNorm2d)


@pytest.mark.parametrize("options", [mc.MonoConOptions(norm="bn"), {"norm": "bn"}])
def test_host_widths_and_norm_options_reach_the_heads(options):
    host = mc.MonoConHost(in_channels=8, num_classes=3, head_conv=6, options=options)
    for name, head in host.heads.items():
        assert head[0].in_channels == 8 and head[0].out_channels == 6, name
        assert type(head[1]) is torch.nn.BatchNorm2d, name
    assert host.heads["heatmap"][-1].out_channels == 3
    assert type(host.dir_stem[1]) is torch.nn.BatchNorm2d and host.dir_stem[0].out_channels == 6
    assert isinstance(mc.MonoConHost(in_channels=8, head_conv=6).heads["wh"][1], mc.AttentiveBatchNorm2d)


def test_host_forward_honours_an_explicit_aux_flag():
    host = mc.MonoConHost(in_channels=4, head_conv=4)
    x = torch.randn(2, 4, 3, 5)
    host.train()
    assert "kpt_heatmap" in host(x) and "kpt_heatmap" not in host(x, aux=False)
    host.eval()
    assert "kpt_offset" not in host(x) and {"kpt_heatmap", "kpt_offset"} <= set(host(x, aux=True))


def test_object_index_without_mc_index_names_the_key():
    batch = {"center": torch.zeros(1, 2, 2, dtype=torch.long)}
    with pytest.raises(MonocdError) as err:
        mc.MonoConHost.object_index(batch, 10)
    assert str(err.value) == "the MonoCon host reads its objects at batch['mc_index'] (its encode_targets adds it)"
    idx = torch.tensor([[3, 7]])
    assert mc.MonoConHost.object_index({"mc_index": idx}, 10) is idx


# -- host_objects / decode options --------------------------------------------------------------------------
def test_host_objects_read_the_decode_options(scene, targets):
    from monocd.models.hosts.base import DecodeOptions

    out = perfect_outputs(targets)
    kw = dict(index=targets["index"], pad=scene["pad"], image_size=scene["image_size"])
    plain = mc.MonoConHost.host_objects(out, **kw)
    assert plain.seg_valid is not None
    mask = targets["mask"]
    assert torch.allclose(plain.depths[..., 0][mask], scene["depth"][mask], rtol=1e-5)
    near = mc.MonoConHost.host_objects(out, **kw, options=DecodeOptions(depth_range=(0.1, 20.0), down_ratio=2))
    assert torch.allclose(near.depths[..., 0][mask], scene["depth"][mask].clamp(max=20.0), rtol=1e-5)
    # keypoints in img px at down ratio 2: (peak + offsets) * 2 - pad
    Wo = OUT[1]
    peak = torch.stack((targets["index"] % Wo, targets["index"] // Wo), -1).float()
    kp = (peak[..., None, :] + targets["keypoints"]) * 2 - scene["pad"][:, None, None, :].float()
    assert torch.allclose(near.seg_v[..., 0, 0][mask], kp[..., 0, 1][mask], atol=1e-4)
    assert torch.allclose(near.ground_uv[mask], kp[..., :4, :].mean(-2)[mask], atol=1e-4)
    # without image_size there is no validity; a float64 pad leaves the record in the outputs' float32
    assert mc.MonoConHost.host_objects(out, index=targets["index"], pad=scene["pad"]).seg_valid is None
    f64 = mc.MonoConHost.host_objects(out, index=targets["index"], pad=scene["pad"].double())
    assert f64.seg_v.dtype == torch.float32 and f64.ground_uv.dtype == torch.float32
    assert torch.allclose(f64.seg_v, plain.seg_v)


def test_decode_reads_the_depth_range_and_keeps_bool_validity(scene, targets):
    out = perfect_outputs(targets, log_sigma=-1.0)
    kw = dict(P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], max_detections=10)
    full = mc.decode(out, **kw)
    near = mc.decode(out, **kw, depth_range=(0.1, 20.0))
    v = full["valid"]
    assert torch.equal(near["valid"], v)
    assert float(full["depth"][v].max()) > 35.0
    assert torch.allclose(near["depth"][v], full["depth"][v].clamp(max=20.0), rtol=1e-5)
    for det in (full, near, mc.decode(out, **kw, mask_invalid_groups=True)):
        assert det["branch_valid"].dtype == torch.bool and bool(det["branch_valid"].all())


def test_decoded_2d_boxes_are_clipped_to_the_image(scene, targets):
    out = perfect_outputs(targets, log_sigma=-1.0)
    Wo = OUT[1]
    b, m = 0, 0  # widen one box past both image borders, make another one taller than the image
    p = int(targets["index"][b, m])
    out["wh"][b, 0, p // Wo, p % Wo] = 2000.0 / 4
    p2 = int(targets["index"][b, 1])
    out["wh"][b, 1, p2 // Wo, p2 % Wo] = 1000.0 / 4
    det = mc.decode(out, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"].double(),
                    max_detections=10)
    W, H = (int(v) for v in scene["image_size"][b])
    peaks = det["peak"][b]

    def box_at(pix):
        k = int(((peaks[:, 1] * Wo + peaks[:, 0]) == pix).nonzero()[0, 0])
        assert bool(det["valid"][b, k])
        return det["box2d"][b, k]

    wide, tall = box_at(p), box_at(p2)
    gt = scene["box2d"][b]
    assert float(wide[0]) == 0.0 and float(wide[2]) == W - 1
    assert torch.allclose(wide[[1, 3]], gt[m, [1, 3]], atol=1e-3)
    assert float(tall[1]) == 0.0 and float(tall[3]) == H - 1
    assert torch.allclose(tall[[0, 2]], gt[1, [0, 2]], atol=1e-3)
    assert det["box2d"].dtype == torch.float32


# -- losses: options and the complementary terms ------------------------------------------------------------
def test_depth_loss_reads_the_depth_range(scene, targets):
    out = perfect_outputs(targets, log_sigma=0.0)
    near = losses(out, targets, depth_range=(0.1, 20.0))
    mask = targets["mask"]
    excess = (scene["depth"][mask] - 20.0).clamp(min=0)  # the clamped direct depth's error, s = 0
    assert float(excess.sum()) > 10
    assert float(near["depth_loss"]) == pytest.approx(math.sqrt(2) * float(excess.mean()), rel=1e-5)


def test_dimension_aware_l1_of_small_errors_and_small_targets():
    # a pedestrian-sized box (w, l < 1 m) and a car; errors of a few cm: sum |err| / d* < 1
    scene = make_scene([[(1.0, 9.0, 1.7, 0.6, 0.8, 0.3, 0), (-3.0, 14.0, 1.5, 1.6, 3.9, -0.5, 0)]])
    t = encode(scene)
    out = {k: v.clone() for k, v in perfect_outputs(t).items()}
    Wo = OUT[1]
    errs = torch.tensor([[0.01, -0.02, 0.03], [-0.015, 0.025, 0.01]])
    for m in range(2):
        p = int(t["index"][0, m])
        out["dims"][0, :, p // Wo, p % Wo] += errs[m]
    out["dims"].requires_grad_()
    loss = losses(out, t)["dims_loss"]
    assert float(loss.detach()) == pytest.approx(float(errs.abs().mean()), rel=1e-4)  # the plain L1 mean
    loss.backward()
    d = scene["dims"][0, :2]
    assert float((errs.abs() / d).sum()) < 1
    c = errs.abs().sum() / (errs.abs() / d).sum()
    for m in range(2):
        p = int(t["index"][0, m])
        grad = out["dims"].grad[0, :, p // Wo, p % Wo]
        assert torch.allclose(grad, c * torch.sign(errs[m]) / (d[m] * 6), rtol=1e-3), m


def _comp_loss_by_hand(scene: dict, t: dict, out: dict, u: float) -> float:
    """compensated_depth_loss from its definition: Eq. 14 depths of the predicted keypoints (read at the
    integer 2D centres), y_glo on the image's plane at the ground-truth bottom-corner mean, weight 0.1;
    valid groups ``|z - z*| e^-u + u`` averaged over them, invalid ones ``|z - z*| e^-u`` averaged over them."""
    Wo = OUT[1]
    obj = mc.host_objects(out, index=t["index"], pad=scene["pad"])
    ct = torch.stack((t["index"] % Wo, t["index"] // Wo), -1).float()
    gt_kp = (ct[..., None, :] + t["keypoints"]) * 4 - scene["pad"][:, None, None, :].float()
    calib = Calibration(scene["P2"][:, None])
    yg = ground_height(scene["ground_plane"], calib, gt_kp[..., :4, :].mean(-2))
    z = complementary_depths_for(obj, yg, calib)  # [B, M, 3]
    inside = t["kpt_inside"]
    edge = inside[..., :4] | inside[..., 4:8]
    ok = torch.stack((inside[..., 8], edge[..., 0] & edge[..., 2], edge[..., 1] & edge[..., 3]), -1)
    mask = t["mask"][..., None]
    err = (z - scene["depth"][..., None]).abs() * math.exp(-u)
    valid, invalid = ok & mask, ~ok & mask
    total = (err + u)[valid].sum() / valid.sum()
    if bool(invalid.any()):
        total = total + err[invalid].sum() / invalid.sum()
    return 0.1 * float(total)


def test_compensated_depth_loss_on_a_rolled_road_by_hand(scene, targets):
    out = _with_comp(_random_outputs(targets, seed=11), targets, 0.25)
    terms = mc.compute_losses(out, scene, complementary=True, comp_weights=LossWeights(), y_source="plane")
    assert bool(targets["kpt_inside"][targets["mask"]].all())
    expect = _comp_loss_by_hand(scene, targets, out, 0.25)
    assert float(terms["compensated_depth_loss"]) == pytest.approx(expect, rel=1e-6)


def test_compensated_depth_loss_with_groups_leaving_the_image_by_hand():
    scene = make_scene([[(-3.0, 4.0, 1.5, 1.6, 3.9, 0.2, 0), (2.0, 15.0, 1.5, 1.6, 3.9, 0.5, 0)]],
                       planes=flat_plane(1.65, dtype=torch.float32))
    t = encode(scene)
    ok = mc.group_valid(t["kpt_inside"])[0, :2]
    assert not bool(ok[0].all()) and bool(ok[1].all())  # the near car has a group off the image
    out = _with_comp(_random_outputs(t, seed=4), t, 0.3)
    terms = mc.compute_losses(out, scene, complementary=True, comp_weights=LossWeights(), y_source="plane")
    assert float(terms["compensated_depth_loss"]) == pytest.approx(_comp_loss_by_hand(scene, t, out, 0.3), rel=1e-6)


def test_local_ground_height_of_one_direct_depth_ignores_its_sigma(flat_scene):
    # y_source='local' merges the D = 1 direct depth alone: the merge is that depth for any representable
    # Laplace scale b = std / sqrt 2, here up to a log std of 88.6 (b = e^88.25 < float32 max = e^88.72)
    t = encode(flat_scene)
    kw = dict(complementary=True, comp_weights=LossWeights(), y_source="local")
    ref = mc.compute_losses(_with_comp(perfect_outputs(t, log_sigma=0.0), t, 0.2), flat_scene, **kw)
    for s in (-80.0, 88.6):
        far = mc.compute_losses(_with_comp(perfect_outputs(t, log_sigma=s), t, 0.2), flat_scene, **kw)
        assert torch.equal(far["compensated_depth_loss"], ref["compensated_depth_loss"]), s


def test_heatmap_and_bin_terms_at_moderate_logits(targets):
    # logits of +-1.5 (not the +-15 of perfect_outputs, whose focal / BCE terms are ~1e-7): each term is
    # far from 0, so its normaliser shows (6 peaks; 6 objects x 12 bins in 8 slots per image)
    g = torch.Generator().manual_seed(2)
    out = {k: v + 0.3 * torch.randn(v.shape, generator=g) for k, v in perfect_outputs(targets, scale=1.5).items()}
    terms = losses(out, targets)
    mask = targets["mask"]

    def focal(logits, tgt):
        p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
        pos = tgt == 1
        loss = -(torch.log(p) * (1 - p) ** 2)[pos].sum() - (torch.log(1 - p) * p ** 2 * (1 - tgt) ** 4)[~pos].sum()
        return float(loss) / int(pos.sum())

    assert int((targets["heatmap"] == 1).sum()) == 6 and mask.shape[1] != 12
    assert float(terms["hm_loss"]) == pytest.approx(focal(out["heatmap"], targets["heatmap"]), rel=1e-5)
    assert float(terms["kpt_hm_loss"]) == pytest.approx(focal(out["kpt_heatmap"], targets["kpt_heatmap"]), rel=1e-5)
    Wo = OUT[1]
    bce = 0.0
    for b, m in mask.nonzero().tolist():
        p = int(targets["index"][b, m])
        q = torch.sigmoid(out["ori_cls"][b, :, p // Wo, p % Wo])
        y = torch.nn.functional.one_hot(targets["ori_bin"][b, m], 12).float()
        bce -= float((y * torch.log(q) + (1 - y) * torch.log(1 - q)).sum())
    assert bce / (12 * int(mask.sum())) > 0.1
    assert float(terms["alpha_cls_loss"]) == pytest.approx(bce / (12 * int(mask.sum())), rel=1e-5)
