"""The MonoDLE host: heads, targets, every loss term against a hand computation, decode, training, the
complementary branch on and off."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.models.hosts.base import LossOptions
from monocd.models.hosts.monodle import (
    HEATMAP_BIAS,
    LOSS_NAMES,
    MonoDLEHead,
    MonoDLELossWeights,
    decode_monodle,
    heading_from_bins,
    heading_to_bin,
    monodle_losses,
    monodle_targets,
)
from tests.models.helpers import DIM_MEAN, SCENE_BOXES, SCENE_BOXES_2, make_scene

MEAN = DIM_MEAN[:1]
SMALL = dict(image_size=(250, 90), canvas=(256, 96))  # a tiny canvas: output map 64 x 24
SMALL_BOXES = [[(-1.0, 14.0, 1.5, 1.6, 3.9, 0.3, 0), (2.0, 22.0, 1.4, 1.7, 4.2, -2.0, 0)],
               [(0.5, 9.0, 1.55, 1.65, 3.7, 1.3, 0)]]


def small_scene(**kw) -> dict:
    from tests.models.helpers import KITTI_P2

    P2 = KITTI_P2.clone()
    P2[0, 0] = P2[1, 1] = 180.0  # a camera that fits 9..25 m cars into 250 x 90 px
    P2[0, 2], P2[1, 2] = 125.0, 40.0
    return make_scene(SMALL_BOXES, P2=P2, **SMALL, **kw)


def perfect_outputs(batch: dict, *, size_residual: bool = False, log_sigma: float = -1.0,
                    logit: float = 15.0) -> dict[str, torch.Tensor]:
    """The raw MonoDLE output that decodes exactly to the batch's ground truth (written from the formulas of
    the module docstring, independently of the code under test)."""
    heat = batch["heatmap"].float()
    B, C, Ho, Wo = heat.shape
    mask = batch["mask"]
    pad = batch["pad"].float()[:, None, :]
    box = batch["box2d"].float()
    lo, hi = (box[..., :2] + pad) / 4, (box[..., 2:] + pad) / 4
    ctr = batch["center"].float()
    alpha = batch["alpha"].float()
    k = torch.floor(torch.remainder(alpha + math.pi / 12, 2 * math.pi) / (math.pi / 6)).long() % 12
    res = torch.remainder(alpha - k * math.pi / 6 + math.pi, 2 * math.pi) - math.pi
    heading = torch.full((B, mask.shape[1], 24), -logit)
    heading[..., 12:] = 0.0
    heading.scatter_(-1, k[..., None], logit)
    heading.scatter_(-1, 12 + k[..., None], res[..., None])
    dims = batch["dims"].float()
    values = {
        "offset_2d": (lo + hi) / 2 - ctr, "size_2d": hi - lo,
        "depth": torch.stack((-torch.log(batch["depth"].float().clamp(min=1e-3)),
                              torch.full_like(alpha, log_sigma)), -1),
        "offset_3d": batch["offset_3d"].float(),
        "size_3d": dims - MEAN[batch["cls"].long()] if size_residual else dims,
        "heading": heading,
    }
    out = {"heatmap": torch.where(heat >= 1, torch.tensor(logit), torch.tensor(-logit))}
    b, m = mask.nonzero(as_tuple=True)
    xs, ys = batch["center"][b, m].long().unbind(-1)
    for key, val in values.items():
        maps = torch.zeros(B, val.shape[-1], Ho, Wo)
        maps[b, :, ys, xs] = val[b, m].float()
        out[key] = maps
    return out


def random_outputs(batch: dict, seed: int = 0, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    B, C, Ho, Wo = batch["heatmap"].shape
    ch = {"heatmap": C, "offset_2d": 2, "size_2d": 2, "depth": 2, "offset_3d": 2, "size_3d": 3, "heading": 24}
    return {k: scale * torch.randn(B, c, Ho, Wo, generator=g) for k, c in ch.items()}


# ---------------------------------------------------------------------------------------------------------
def test_head_channels_and_init():
    head = MonoDLEHead(64, num_classes=3, head_conv=8)
    out = head(torch.randn(2, 64, 6, 10))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "heatmap": (2, 3, 6, 10), "offset_2d": (2, 2, 6, 10), "size_2d": (2, 2, 6, 10), "depth": (2, 2, 6, 10),
        "offset_3d": (2, 2, 6, 10), "size_3d": (2, 3, 6, 10), "heading": (2, 24, 6, 10)}
    assert torch.all(head.outputs["heatmap"].bias == HEATMAP_BIAS) and HEATMAP_BIAS == -2.19
    for key in ("offset_2d", "depth", "heading"):
        assert torch.all(head.outputs[key].bias == 0) and head.outputs[key].weight.std() < 0.003
    # the fused stem equals seven separate "3x3 conv + ReLU + 1x1" heads on slices of its parameters
    x = torch.randn(1, 64, 5, 7)
    for i, key in enumerate(head.channels):
        s = slice(i * 8, (i + 1) * 8)
        y = torch.nn.functional.conv2d(x, head.stem.weight[s], head.stem.bias[s], padding=1).relu()
        assert torch.allclose(head(x)[key], head.outputs[key](y), atol=1e-6)


@pytest.mark.parametrize("deg", [0.0, 14.9, 15.1, 29.0, 179.0, -179.0, -15.1, 345.0, -90.0, 90.0, 180.0])
def test_heading_bins_round_trip(deg):
    alpha = torch.tensor([math.radians(deg)], dtype=torch.float64)
    b, r = heading_to_bin(alpha)
    k = round(deg / 30) % 12  # the nearest multiple of 30 deg
    assert int(b) == k
    assert float(r) == pytest.approx(math.radians(deg - 30 * round(deg / 30)), abs=1e-9)
    logits = torch.full((1, 24), -3.0, dtype=torch.float64)
    logits[0, b] = 4.0
    logits[0, 12 + b] = r
    back = heading_from_bins(logits)
    assert math.isclose(math.cos(float(back) - alpha.item()), 1.0, abs_tol=1e-12)
    assert -math.pi <= float(back) < math.pi


def test_targets_from_the_batch():
    batch = small_scene()
    t = monodle_targets(batch, dim_mean=MEAN, size_residual=True)
    b, m = 0, 1
    x1, y1, x2, y2 = batch["box2d"][b, m].tolist()
    px, py = batch["pad"][b].tolist()
    cx, cy = batch["center"][b, m].tolist()
    assert t["offset_2d"][b, m].tolist() == pytest.approx([((x1 + x2) / 2 + px) / 4 - cx, ((y1 + y2) / 2 + py) / 4 - cy], abs=1e-5)
    assert t["size_2d"][b, m].tolist() == pytest.approx([(x2 - x1) / 4, (y2 - y1) / 4], abs=1e-5)
    assert t["size_3d"][b, m].tolist() == pytest.approx((batch["dims"][b, m] - MEAN[0]).tolist())
    assert torch.equal(monodle_targets(batch, dim_mean=MEAN, size_residual=False)["size_3d"], batch["dims"])
    assert torch.equal(t["mask_3d"], batch["mask"]) and torch.equal(t["mask_2d"], batch["mask"])
    flagged = dict(batch, crop_scale_aug=torch.tensor([True, False]))
    t2 = monodle_targets(flagged, dim_mean=MEAN, size_residual=True)
    assert not t2["mask_3d"][0].any() and torch.equal(t2["mask_3d"][1], batch["mask"][1])
    assert torch.equal(t2["mask_2d"], batch["mask"])


# ---------------------------------------------------------------------------------------------------------
def hand_losses(out: dict, batch: dict, *, size_residual: bool, w: MonoDLELossWeights) -> dict[str, float]:
    """Every MonoDLE term, object by object in plain Python from the formulas (module docstring)."""
    heat_t = batch["heatmap"]
    p = torch.sigmoid(out["heatmap"].double()).clamp(1e-4, 1 - 1e-4)
    pos = heat_t >= 1
    focal = torch.where(pos, (1 - p) ** 2 * torch.log(p), (1 - heat_t.double()) ** 4 * p ** 2 * torch.log(1 - p))
    hm = -focal.sum().item() / max(1, int(pos.sum()))
    terms = {k: 0.0 for k in ("off2d", "size2d", "off3d", "depth", "head")}
    size_err, size_scaled = [], []
    n = 0
    for b in range(batch["mask"].shape[0]):
        for m in range(batch["mask"].shape[1]):
            if not batch["mask"][b, m]:
                continue
            n += 1
            x, y = batch["center"][b, m].tolist()
            o = {k: v[b, :, y, x].double() for k, v in out.items()}
            px, py = batch["pad"][b].tolist()
            x1, y1, x2, y2 = batch["box2d"][b, m].tolist()
            c2d = [((x1 + x2) / 2 + px) / 4 - x, ((y1 + y2) / 2 + py) / 4 - y]
            wh = [(x2 - x1) / 4, (y2 - y1) / 4]
            terms["off2d"] += sum(abs(o["offset_2d"][i].item() - c2d[i]) for i in range(2)) / 2
            terms["size2d"] += sum(abs(o["size_2d"][i].item() - wh[i]) for i in range(2)) / 2
            terms["off3d"] += sum(abs(o["offset_3d"][i].item() - batch["offset_3d"][b, m, i].item())
                                  for i in range(2)) / 2
            z = 1 / torch.sigmoid(o["depth"][0]).item() - 1
            c = o["depth"][1].item()
            terms["depth"] += math.sqrt(2) * math.exp(-c) * abs(z - batch["depth"][b, m].item()) + c
            dims = batch["dims"][b, m].tolist()
            for i in range(3):
                target = dims[i] - (MEAN[0, i].item() if size_residual else 0.0)
                e = abs(o["size_3d"][i].item() - target)
                size_err.append(e)
                size_scaled.append(e / dims[i])
            a = batch["alpha"][b, m].item() % (2 * math.pi)
            k = int(((a + math.pi / 12) % (2 * math.pi)) // (math.pi / 6))
            res = (a + math.pi / 12) % (2 * math.pi) - (k * math.pi / 6 + math.pi / 12)
            logits = o["heading"][:12]
            ce = torch.logsumexp(logits, 0).item() - logits[k].item()
            terms["head"] += ce + abs(o["heading"][12 + k].item() - res)
    n = max(n, 1)
    comp = sum(size_err) / sum(size_scaled)
    return {
        "hm_loss": w.hm * hm, "offset2d_loss": w.offset2d * terms["off2d"] / n,
        "size2d_loss": w.size2d * terms["size2d"] / n, "offset3d_loss": w.offset3d * terms["off3d"] / n,
        "depth_loss": w.depth * terms["depth"] / n,
        "size3d_loss": w.size3d * comp * sum(size_scaled) / len(size_scaled),
        "heading_loss": w.heading * terms["head"] / n,
    }


@pytest.mark.parametrize("size_residual", [False, True])
def test_every_loss_term_against_the_hand_computation(size_residual):
    batch = small_scene()
    out = random_outputs(batch, seed=3)
    w = MonoDLELossWeights(hm=1.3, offset2d=0.7, size2d=1.1, offset3d=0.9, depth=1.7, size3d=0.6, heading=1.2)
    got = monodle_losses(out, batch, dim_mean=MEAN, size_residual=size_residual, host_weights=w)
    assert tuple(got) == LOSS_NAMES
    expect = hand_losses(out, batch, size_residual=size_residual, w=w)
    for name in LOSS_NAMES:
        assert got[name].item() == pytest.approx(expect[name], rel=1e-5), name
    # the dimension-aware term's value is the plain L1 mean; only its gradient is re-weighted by 1 / D*
    plain = monodle_losses(out, batch, dim_mean=MEAN, size_residual=size_residual)["size3d_loss"]
    mask = batch["mask"]
    b, m = mask.nonzero(as_tuple=True)
    xs, ys = batch["center"][b, m].unbind(-1)
    tgt = batch["dims"][b, m] - (MEAN[0] if size_residual else 0)
    assert plain.item() == pytest.approx((out["size_3d"][b, :, ys, xs] - tgt).abs().mean().item(), rel=1e-5)


def assert_dimension_aware_gradient(batch: dict) -> torch.Tensor:
    """The size loss's gradient at the objects equals ``comp * sign(err) / D* / n`` by hand, with the
    compensation ``comp = sum |err| / sum (|err| / D*)`` held constant; returns the true sizes ``[N, 3]``."""
    out = random_outputs(batch, seed=1)
    out["size_3d"].requires_grad_(True)
    monodle_losses(out, batch, dim_mean=MEAN)["size3d_loss"].backward()
    b, m = batch["mask"].nonzero(as_tuple=True)
    xs, ys = batch["center"][b, m].unbind(-1)
    g = out["size_3d"].grad[b, :, ys, xs]  # [N, 3]
    err = out["size_3d"].detach()[b, :, ys, xs] - batch["dims"][b, m]
    dims = batch["dims"][b, m]
    comp = err.abs().sum() / (err.abs() / dims).sum()
    assert torch.allclose(g, comp * torch.sign(err) / dims / err.numel(), atol=1e-7)
    return dims


def test_dimension_aware_gradient_is_inverse_to_the_dimension():
    assert_dimension_aware_gradient(small_scene())


def test_perfect_outputs_give_the_minimum_and_empty_batches_are_finite():
    batch = small_scene()
    out = perfect_outputs(batch, log_sigma=-1.0)
    got = monodle_losses(out, batch, dim_mean=MEAN)
    for name in ("offset2d_loss", "size2d_loss", "offset3d_loss", "size3d_loss"):
        assert got[name].item() == pytest.approx(0.0, abs=1e-5), name
    assert got["depth_loss"].item() == pytest.approx(-1.0, abs=1e-4)  # |d - d*| = 0 leaves + c
    assert got["heading_loss"].item() < 1e-4 and got["hm_loss"].item() < 1e-3
    empty = make_scene([[], []], **SMALL)
    out = random_outputs(empty, seed=0)
    for v in out.values():
        v.requires_grad_(True)
    loss = monodle_losses(out, empty, dim_mean=MEAN)
    assert all(torch.isfinite(v) for v in loss.values())
    assert all(loss[k].item() == 0.0 for k in LOSS_NAMES[1:]) and loss["hm_loss"].item() > 0
    sum(loss.values()).backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values())


def test_three_d_terms_skip_crop_scale_augmented_images():
    batch = small_scene()
    out = random_outputs(batch, seed=2)
    flagged = dict(batch, crop_scale_aug=torch.tensor([True, False]))
    got = monodle_losses(out, flagged, dim_mean=MEAN)
    only_1 = dict(batch, mask=batch["mask"] & torch.tensor([[False], [True]]))
    ref = monodle_losses(out, only_1, dim_mean=MEAN)
    full = monodle_losses(out, batch, dim_mean=MEAN)
    for name in ("offset3d_loss", "depth_loss", "size3d_loss"):
        assert got[name].item() == pytest.approx(ref[name].item(), rel=1e-6)
    for name in ("offset2d_loss", "size2d_loss", "heading_loss", "hm_loss"):
        assert got[name].item() == pytest.approx(full[name].item(), rel=1e-6)


def test_loss_of_the_big_scene():
    batch = make_scene([SCENE_BOXES, SCENE_BOXES_2])
    out = random_outputs(batch, seed=5, scale=0.5)
    got = monodle_losses(out, batch, dim_mean=MEAN)
    expect = hand_losses(out, batch, size_residual=False, w=MonoDLELossWeights())
    for name in LOSS_NAMES:
        assert got[name].item() == pytest.approx(expect[name], rel=1e-5), name


# ---------------------------------------------------------------------------------------------------------
def _match(det: dict, batch: dict, b: int) -> list[tuple[int, int]]:
    """(detection index, object slot) pairs of image b matched by their peak pixel."""
    pairs = []
    for m in batch["mask"][b].nonzero()[:, 0].tolist():
        hit = (det["peak"][b] == batch["center"][b, m].float()).all(-1) & det["valid"][b]
        assert hit.sum() == 1
        pairs.append((int(hit.nonzero()[0, 0]), m))
    return pairs


@pytest.mark.parametrize("size_residual", [False, True])
def test_decode_of_perfect_outputs_gives_the_ground_truth(size_residual):
    batch = small_scene()
    out = perfect_outputs(batch, size_residual=size_residual, log_sigma=-0.5)
    det = decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                         size_residual=size_residual, max_detections=10)
    assert int(det["valid"].sum()) == int(batch["mask"].sum())
    assert det["depths"].shape == (2, 10, 1) and det["keypoints"].shape == (2, 10, 0, 2)
    for b in range(2):
        for k, m in _match(det, batch, b):
            assert torch.allclose(det["location"][b, k], batch["location"][b, m], atol=2e-3)
            assert torch.allclose(det["dims"][b, k], batch["dims"][b, m], atol=1e-5)
            assert math.cos(det["ry"][b, k] - batch["ry"][b, m]) == pytest.approx(1.0, abs=1e-8)
            assert torch.allclose(det["box2d"][b, k], batch["box2d"][b, m], atol=1e-3)
            # the release's confidence: heat * exp(-c), c = -0.5; sigma is the Laplace scale e^c / sqrt(2)
            assert det["score"][b, k].item() == pytest.approx(det["heat"][b, k].item() * math.exp(0.5), rel=1e-5)
            assert det["sigma"][b, k].item() == pytest.approx(math.exp(-0.5) / math.sqrt(2), rel=1e-6)
            assert det["depth"][b, k].item() == pytest.approx(batch["depth"][b, m].item(), rel=1e-5)


def test_host_objects_read_y_glo_at_the_bottom_centre():
    """ground_uv is the bottom-face centre; with the true plane, y_glo there is the box's own y, and Eq. 14 at
    the projected 3D centre gives back the true depth."""
    from monocd.geometry import Calibration
    from monocd.models.complementary import complementary_depths_for, ground_height
    from monocd.models.hosts.monodle import MonoDLEHost

    batch = small_scene()
    out = perfect_outputs(batch)
    b, m = batch["mask"].nonzero(as_tuple=True)
    Wo = out["heatmap"].shape[-1]
    index = batch["center"][..., 1] * Wo + batch["center"][..., 0]  # [B, M]
    obj = MonoDLEHost.host_objects_kw(out, index=index, cls_index=batch["cls"], pad=batch["pad"], dim_mean=MEAN,
                                      P2=batch["P2"], image_size=batch["image_size"])
    assert obj.seg_v.shape == (2, 8, 1, 2) and obj.groups == ((0,),) and obj.depths.shape == (2, 8, 1)
    calib = Calibration(batch["P2"][:, None])
    uv, _ = calib.project(batch["location"])  # [B, M, 2] true bottom centres
    assert torch.allclose(obj.ground_uv[b, m], uv[b, m], atol=2e-3)
    centre_uv, _ = calib.project(batch["location"] - torch.stack(
        (torch.zeros_like(batch["depth"]), batch["dims"][..., 0] / 2, torch.zeros_like(batch["depth"])), -1))
    assert torch.allclose(obj.seg_v[b, m, 0, 0], centre_uv[b, m, 1], atol=1e-3)
    assert torch.equal(obj.seg_v[..., 0], obj.seg_v[..., 1])
    yg = ground_height(batch["ground_plane"], calib, obj.ground_uv)
    assert torch.allclose(yg[b, m], batch["location"][b, m, 1], atol=1e-3)
    z = complementary_depths_for(obj, yg, calib)[..., 0]
    assert torch.allclose(z[b, m], batch["depth"][b, m], rtol=1e-3)
    # the log sigmas of the record are the Laplace scale: c - log sqrt(2)
    assert torch.allclose(obj.log_sigmas[b, m, 0], torch.full_like(z[b, m], -1.0 - 0.5 * math.log(2)))


def test_threshold_is_on_the_heatmap_score():
    batch = small_scene()
    out = perfect_outputs(batch, log_sigma=3.0)  # exp(-3) = 0.05: every score below 0.2, every heat above
    det = decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN)
    assert int(det["valid"].sum()) == int(batch["mask"].sum())
    assert (det["score"][det["valid"]] < 0.06).all()


def test_decode_gives_valid_kitti_lines():
    from monocd.data.kitti import parse_label_line
    from monocd.models.decode import result_lines

    batch = small_scene()
    det = decode_monodle(perfect_outputs(batch), P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"],
                         dim_mean=MEAN)
    for b in range(2):
        lines = result_lines(det, b, ["Car"])
        assert len(lines) == int(batch["mask"][b].sum())
        objs = [parse_label_line(line, require_score=True) for line in lines]
        for m in batch["mask"][b].nonzero()[:, 0].tolist():
            loc = batch["location"][b, m].tolist()
            hit = [o for o in objs if max(abs(a - c) for a, c in zip(o.location, loc)) < 0.01]
            assert len(hit) == 1
            assert hit[0].dims == pytest.approx(tuple(batch["dims"][b, m].tolist()), abs=0.006)
            assert 0 <= hit[0].box2d[0] <= hit[0].box2d[2] <= 249 and hit[0].score > 0


# ---------------------------------------------------------------------------------------------------------
# the host in the network, and the complementary branch
# ---------------------------------------------------------------------------------------------------------
def tiny_net(complementary: bool, seed: int = 0):
    from monocd.models.detector import MonoCD

    torch.manual_seed(seed)
    return MonoCD(host="monodle", complementary=complementary, backbone="resnet18", neck="plain", head_conv=8)


def with_branch_outputs(out: dict, seed: int = 7) -> dict:
    g = torch.Generator().manual_seed(seed)
    B, _, Ho, Wo = out["heatmap"].shape
    return dict(out, horizon=torch.randn(B, 1, Ho, Wo, generator=g), comp_log_sigma=torch.randn(B, 1, Ho, Wo, generator=g))


def test_network_outputs_and_the_host_contract():
    from monocd.models.hosts import HOSTS, Host, MonoDLEHost

    assert HOSTS["monodle"] is MonoDLEHost
    on, off = tiny_net(True).eval(), tiny_net(False).eval()
    assert isinstance(on.host, Host) and on.host.name == "monodle" and MonoDLEHost.num_comp_depths == 1
    x = torch.randn(2, 3, 96, 256)
    with torch.no_grad():
        out_on, out_off = on(x), off(x)
    heads = {"heatmap": 1, "offset_2d": 2, "size_2d": 2, "depth": 2, "offset_3d": 2, "size_3d": 3, "heading": 24}
    assert {k: v.shape[1] for k, v in out_off.items()} == heads
    assert {k: v.shape[1] for k, v in out_on.items()} == {**heads, "horizon": 1, "comp_log_sigma": 1}
    assert all(v.shape[2:] == (24, 64) for v in out_on.values())
    # the branch adds parameters under heads.complementary only; MonoDLE's own outputs do not change
    result = on.load_state_dict(off.state_dict(), strict=False)
    assert not result.unexpected_keys and result.missing_keys
    assert all(k.startswith("heads.complementary.") for k in result.missing_keys)
    with torch.no_grad():
        again = on(x)
    for k in heads:
        assert torch.equal(again[k], out_off[k]), k


def test_complementary_on_off_changes_only_what_it_should():
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=4, scale=0.5))
    kw = dict(dim_mean=MEAN, y_source="fixed")
    off = monodle_losses(out, batch, complementary=False, **kw)
    on = monodle_losses(out, batch, complementary=True, **kw)
    assert tuple(on) == LOSS_NAMES + ("compensated_depth_loss", "horizon_hm_loss") and tuple(off) == LOSS_NAMES
    for name in LOSS_NAMES:
        assert torch.equal(on[name], off[name]), name
    dk = dict(P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN, y_source="fixed")
    d_off = decode_monodle(out, complementary=False, score_threshold=0.0, **dk)
    d_on = decode_monodle(out, complementary=True, score_threshold=0.0, **dk)
    for key in ("valid", "cls", "heat", "box2d", "dims", "alpha", "peak", "y_glo", "keypoints"):
        assert torch.equal(d_on[key], d_off[key]), key
    assert d_off["depths"].shape[-1] == 1 and d_on["depths"].shape[-1] == 2
    assert torch.equal(d_on["depths"][..., 0], d_off["depth"]) and torch.equal(d_on["sigmas"][..., :1], d_off["sigmas"])
    assert not torch.allclose(d_on["depth"], d_off["depth"])
    # the location moves along the viewing ray of the same projected centre: same image point, new depth
    from monocd.geometry import Calibration

    calib = Calibration(batch["P2"][:, None])
    up = torch.stack((torch.zeros_like(d_on["depth"]), d_on["dims"][..., 0] / 2, torch.zeros_like(d_on["depth"])), -1)
    uv_on, _ = calib.project(d_on["location"] - up)
    uv_off, _ = calib.project(d_off["location"] - up)
    assert torch.allclose(uv_on, uv_off, atol=1e-2)


def test_complementary_terms_against_the_hand_computation():
    from monocd.models.hosts.base import ComplementaryWeights as LossWeights

    batch = small_scene()
    batch["trunc"] = batch["trunc"].clone()
    batch["trunc"][0, 1] = True  # its complementary depth only pushes its sigma up
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.5), seed=9)
    weights = LossWeights(compensated_depth=0.3, horizon_hm=0.7)
    got = monodle_losses(out, batch, dim_mean=MEAN, complementary=True, y_source="fixed", comp_weights=weights)
    fy, cy, ty, tz = (batch["P2"][0, 1, 1].item(), batch["P2"][0, 1, 2].item(), batch["P2"][0, 1, 3].item(),
                      batch["P2"][0, 2, 3].item())
    good, bad, n_good, n_bad = 0.0, 0.0, 0, 0
    for b, m in batch["mask"].nonzero().tolist():
        x, y = batch["center"][b, m].tolist()
        v = (y + out["offset_3d"][b, 1, y, x].item()) * 4 - batch["pad"][b, 1].item()  # 3D-centre row, img px
        H = max(out["size_3d"][b, 0, y, x].item(), 0.01)
        z = (fy * (1.65 - H / 2) + ty - v * tz) / (v - cy)  # Eq. 14 with y_glo = 1.65 (the flat road)
        z = min(max(z, 0.1), 100.0)
        u = out["comp_log_sigma"][b, 0, y, x].item()
        e = abs(z - batch["depth"][b, m].item()) * math.exp(-u)
        if batch["trunc"][b, m]:
            bad, n_bad = bad + e, n_bad + 1
        else:
            good, n_good = good + e + u, n_good + 1
    assert n_bad == 1 and n_good == 2
    assert got["compensated_depth_loss"].item() == pytest.approx(0.3 * (good / n_good + bad / n_bad), rel=1e-5)
    p = torch.sigmoid(out["horizon"].double()).clamp(1e-4, 1 - 1e-4)
    t = batch["horizon_heatmap"].double()
    pos = t >= 1
    focal = torch.where(pos, (1 - p) ** 2 * torch.log(p), (1 - t) ** 4 * p ** 2 * torch.log(1 - p))
    assert got["horizon_hm_loss"].item() == pytest.approx(0.7 * -focal.sum().item() / int(pos.sum()), rel=1e-5)


@pytest.mark.parametrize("comp_gradient", [True, False])
def test_complementary_gradient_reaches_offset_and_height_unless_ablated(comp_gradient):
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.5), seed=9)
    out["size_3d"] = (out["size_3d"].abs() + 1.0).requires_grad_(True)  # heights above the clamp
    out["offset_3d"].requires_grad_(True)
    out["comp_log_sigma"].requires_grad_(True)
    loss = monodle_losses(out, batch, dim_mean=MEAN, complementary=True, y_source="fixed",
                          comp_gradient=comp_gradient)["compensated_depth_loss"]
    loss.backward()
    assert out["comp_log_sigma"].grad.abs().sum() > 0
    for key in ("size_3d", "offset_3d"):
        grad = out[key].grad
        assert (grad is not None and bool(grad.abs().sum() > 0)) == comp_gradient, key


def test_merge_and_score_by_hand():
    batch = small_scene()
    out = with_branch_outputs(perfect_outputs(batch, log_sigma=0.3))
    det = decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                         complementary=True, y_source="fixed")
    for b in range(2):
        for k, m in _match(det, batch, b):
            z_d, z_c = det["depths"][b, k].tolist()
            assert z_d == pytest.approx(batch["depth"][b, m].item(), rel=1e-5)
            x, y = batch["center"][b, m].tolist()
            b_d, b_c = math.exp(0.3) / math.sqrt(2), math.exp(out["comp_log_sigma"][b, 0, y, x].item())
            assert det["sigmas"][b, k].tolist() == pytest.approx([b_d, b_c], rel=1e-5)
            z = (z_d / b_d + z_c / b_c) / (1 / b_d + 1 / b_c)
            sigma = 2 / (1 / b_d + 1 / b_c)
            assert det["depth"][b, k].item() == pytest.approx(z, rel=1e-5)
            assert det["score"][b, k].item() == pytest.approx(det["heat"][b, k].item() / (math.sqrt(2) * sigma),
                                                              rel=1e-5)
    with pytest.raises(Exception, match="comp_form"):
        decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                       complementary=True, comp_form="z_glo")


def test_a_few_training_steps_lower_the_loss():
    batch = small_scene()
    net = tiny_net(True, seed=1).train()
    image = torch.randn(2, 3, 96, 256, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    history = []
    for _ in range(5):
        losses = net.host.losses(net(image), batch, LossOptions(dim_mean=MEAN, complementary=True))
        total = sum(losses.values())
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(total.item())
    assert sum(history[-2:]) < 0.9 * sum(history[:2])


def test_train_and_eval_commands_run_end_to_end(tmp_path):
    """``monocd train configs/tiny_cpu.yaml --set model.host=monodle`` for 2 iterations, then ``monocd eval``."""
    from monocd.cli import main
    from monocd.data.kitti import read_label
    from monocd.data.synthetic import generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, frames=6, seed=2, size=(256, 96), val_fraction=0.34)
    common = ["--set", "model.host=monodle", "--set", f"data.root={root}", "--set", "data.synthetic=false"]
    assert main(["train", "configs/tiny_cpu.yaml", *common, "--out", str(tmp_path / "run"), "--stop-at", "2"]) == 0
    ckpt = tmp_path / "run" / "last.pth"
    out = tmp_path / "results"
    assert main(["eval", "configs/tiny_cpu.yaml", "--ckpt", str(ckpt), *common, "--set", "decode.score_threshold=0",
                 "--set", "eval.sampling=recall", "--out", str(out)]) == 0
    files = sorted(out.glob("*.txt"))
    assert [f.stem for f in files] == sorted((root / "ImageSets" / "val.txt").read_text().split())
    objs = [o for f in files for o in read_label(f, require_score=True)]
    assert objs and all(o.type == "Car" and o.dims[0] > 0 for o in objs)


# ---------------------------------------------------------------------------------------------------------
# the ablation and release switches
# ---------------------------------------------------------------------------------------------------------
def test_local_y_gives_back_the_direct_depth():
    """y_source='local' ("lo."): y is the host's own bottom centre at its own depth. MonoDLE has one depth, so
    Eq. 14 at the 3D centre with that y returns exactly the direct depth: no new information (a property of
    a host without keypoints, unlike MonoFlex whose local y comes from 4 merged branches)."""
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.3), seed=9)
    out["size_3d"] = out["size_3d"].abs() + 1.0
    out["depth"][:, 0] = out["depth"][:, 0] - 2.5  # depths around e^2.5 = 12 m: y stays inside y_range
    det = decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                         complementary=True, y_source="local", score_threshold=0.0)
    assert torch.isnan(det["ground_plane"]).all()
    inside = (det["y_glo"] > -2.1) & (det["y_glo"] < 4.0)
    assert inside.sum() > 10
    assert torch.allclose(det["depths"][..., 1][inside], det["depths"][..., 0][inside], rtol=1e-4)
    got = monodle_losses(out, batch, dim_mean=MEAN, complementary=True, y_source="local")
    b, m = batch["mask"].nonzero(as_tuple=True)
    xs, ys = batch["center"][b, m].unbind(-1)
    z = torch.exp(-out["depth"][b, 0, ys, xs])
    u = out["comp_log_sigma"][b, 0, ys, xs]
    expect = 0.1 * ((z - batch["depth"][b, m]).abs() * torch.exp(-u) + u).mean()  # all groups valid here
    assert got["compensated_depth_loss"].item() == pytest.approx(expect.item(), rel=1e-4)


def test_horizon_only_control_and_comp_loss_sum():
    from monocd.models.hosts.base import ComplementaryWeights as LossWeights

    net = tiny_net(True)
    from monocd.models.detector import MonoCD

    ctrl = MonoCD(host="monodle", complementary=True, horizon_only=True, backbone="resnet18", neck="plain",
                  head_conv=8).eval()
    with torch.no_grad():
        keys = set(ctrl(torch.randn(1, 3, 96, 256)))
    assert "horizon" in keys and "comp_log_sigma" not in keys
    assert sum(p.numel() for p in ctrl.parameters()) < sum(p.numel() for p in net.parameters())
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=3, scale=0.5))
    only = monodle_losses(out, batch, dim_mean=MEAN, complementary=True, horizon_only=True)
    assert tuple(only) == LOSS_NAMES + ("horizon_hm_loss",)
    # the released sum over invalid groups: two truncated objects, their term summed instead of averaged
    batch["trunc"] = batch["trunc"].clone()
    batch["trunc"][0, :2] = True
    w = LossWeights(compensated_depth=1.0)
    kw = dict(dim_mean=MEAN, complementary=True, y_source="fixed", comp_weights=w)
    mean = monodle_losses(out, batch, **kw)["compensated_depth_loss"]
    summed = monodle_losses(out, batch, comp_loss_sum=True, **kw)["compensated_depth_loss"]
    valid_only = monodle_losses(out, dict(batch, mask=batch["mask"] & ~batch["trunc"]), **kw)["compensated_depth_loss"]
    bad_mean = mean - valid_only
    assert summed.item() == pytest.approx(valid_only.item() + 2 * bad_mean.item(), rel=1e-5)
    assert bad_mean.item() > 0


def test_monocd_release_switches_are_refused():
    from monocd.errors import MonocdError

    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch))
    with pytest.raises(MonocdError, match="y_glo_doubled_center"):
        monodle_losses(out, batch, dim_mean=MEAN, complementary=True, y_glo_doubled_center=True)
    with pytest.raises(MonocdError, match="released_semantics"):
        decode_monodle(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                       released_semantics=True)


@pytest.mark.parametrize("switch", ["model.horizon_only=true", "model.y_source=plane"])
def test_switches_train_through_the_engine(tmp_path, switch):
    from monocd.engine.config import load_config
    from monocd.engine.trainer import train

    cfg = load_config("configs/tiny_cpu.yaml", [
        "model.host=monodle", f"data.root={tmp_path / 'data'}", "data.synthetic_frames=6", "solver.epochs=1",
        "eval.interval=0", switch])
    res = train(cfg, tmp_path / "run", progress=False, log=lambda s: None, device="cpu", stop_at=2)
    assert res.iterations == 2 and all(math.isfinite(v) for v in res.loss_history)
    assert ("compensated_depth_loss" in res.last_losses) == (switch != "model.horizon_only=true")
    assert "horizon_hm_loss" in res.last_losses


def test_decoded_2d_box_is_clamped_to_the_image():
    # 2D boxes far larger than the 250 x 90 image: every side lands on the image border (0 .. W - 1, 0 .. H - 1);
    # a box inside keeps its hand value (centre -+ size * down_ratio / 2)
    batch = small_scene()
    out = perfect_outputs(batch, log_sigma=-0.5)
    big = dict(out, size_2d=torch.full_like(out["size_2d"], 1000.0))
    det = decode_monodle(big, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                         max_detections=10)
    v = det["valid"]
    assert int(v.sum()) == int(batch["mask"].sum())
    torch.testing.assert_close(det["box2d"][v], torch.tensor([0.0, 0.0, 249.0, 89.0]).expand(int(v.sum()), 4))
    small = dict(out, size_2d=torch.full_like(out["size_2d"], 2.0))
    det = decode_monodle(small, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=MEAN,
                         max_detections=10)
    for b in range(2):
        for k, m in _match(det, batch, b):
            c = (batch["box2d"][b, m, :2] + batch["box2d"][b, m, 2:]).float() / 2  # the perfect centre, img px
            want = torch.cat((c - 4.0, c + 4.0))  # size 2 out px * down ratio 4 / 2 on each side
            torch.testing.assert_close(det["box2d"][b, k], want, atol=1e-3, rtol=0)


def test_host_objects_honour_the_depth_range_and_size_residual():
    from monocd.models.hosts.base import DecodeOptions
    from monocd.models.hosts.monodle import MonoDLEHost, MonoDLEOptions

    batch = small_scene()
    out = random_outputs(batch, seed=2, scale=0.5)
    Wo = out["heatmap"].shape[-1]
    out["depth"][:, 0] = -math.log(50.0)  # exp(-raw) = 50 m everywhere
    index = torch.tensor([[3 * Wo + 5, 10 * Wo + 20], [7 * Wo + 40, 15 * Wo + 9]])
    classes = torch.zeros(2, 2, dtype=torch.long)
    kw = dict(index=index, classes=classes, pad=batch["pad"], P2=batch["P2"], image_size=batch["image_size"])
    near = MonoDLEHost.host_objects(out, options=DecodeOptions(dim_mean=MEAN, depth_range=(0.1, 20.0)), **kw)
    torch.testing.assert_close(near.depths[..., 0], torch.full((2, 2), 20.0))  # 50 m clamped to the range end
    res = MonoDLEHost.host_objects(out, options=DecodeOptions(dim_mean=MEAN, host_options=MonoDLEOptions(
        size_residual=True)), **kw)
    for b in range(2):
        for n in range(2):
            y, x = divmod(int(index[b, n]), Wo)
            raw_h = float(out["size_3d"][b, 0, y, x])
            assert raw_h + float(MEAN[0, 0]) > 0.01  # above MIN_DIM: the height is the mean plus the residual
            assert float(res.height[b, n]) == pytest.approx(raw_h + float(MEAN[0, 0]), rel=1e-6)
    assert float(res.depths[0, 0, 0]) == pytest.approx(50.0, rel=1e-6)
    # a float64 calibration / pad leave the record in the outputs' float32
    kw64 = dict(kw, pad=batch["pad"].double(), P2=batch["P2"].double())
    base = MonoDLEHost.host_objects(out, options=DecodeOptions(dim_mean=MEAN), **kw)
    as64 = MonoDLEHost.host_objects(out, options=DecodeOptions(dim_mean=MEAN), **kw64)
    for name in ("depths", "height", "seg_v", "ground_uv"):
        assert getattr(as64, name).dtype == torch.float32, name
        torch.testing.assert_close(getattr(as64, name), getattr(base, name), msg=name)


def test_loss_targets_are_the_2d_box_at_the_losses_down_ratio():
    from monocd.models.hosts.monodle import MonoDLEHost

    batch = small_scene()
    out = random_outputs(batch)
    m = batch["mask"].bool()
    pad = batch["pad"].float()[:, None, :]
    box = batch["box2d"].float()
    for dr in (4, 2):
        t = MonoDLEHost.prepare_targets(out, batch, LossOptions(dim_mean=MEAN, down_ratio=dr))
        lo, hi = (box[..., :2] + pad) / dr, (box[..., 2:] + pad) / dr  # out px at that down ratio, by hand
        torch.testing.assert_close(t["size_2d"][m], (hi - lo)[m])


def test_training_record_honours_depth_range_size_residual_and_the_3d_mask():
    from monocd.models.hosts.base import LossContext
    from monocd.models.hosts.monodle import MonoDLEHost, MonoDLEOptions

    batch = dict(small_scene(), crop_scale_aug=torch.tensor([False, True]))  # image 1: no 3D supervision
    m = batch["mask"].bool()
    Wo = batch["heatmap"].shape[-1]
    index = batch["center"][..., 1].long() * Wo + batch["center"][..., 0].long()

    def record(out, **opts):
        o = LossOptions(dim_mean=MEAN, **opts)
        ctx = LossContext(outputs=out, batch=batch, options=o, targets=MonoDLEHost.prepare_targets(out, batch, o),
                          index=index, mask=m)
        return MonoDLEHost.target_objects(ctx).objects

    out = random_outputs(batch, seed=4, scale=0.5)
    out["depth"][:, 0] = -math.log(50.0)  # exp(-raw) = 50 m
    rec = record(out, depth_range=(0.1, 20.0), host_options=MonoDLEOptions(size_residual=True))
    torch.testing.assert_close(rec.depths[..., 0][m], torch.full((int(m.sum()),), 20.0))
    xs, ys = batch["center"][..., 0].long(), batch["center"][..., 1].long()
    for b, k in m.nonzero().tolist():
        raw_h = float(out["size_3d"][b, 0, ys[b, k], xs[b, k]])
        assert float(rec.height[b, k]) == pytest.approx(raw_h + float(MEAN[0, 0]), rel=1e-6)
    # gradients reach the depth, size and 3D-offset maps only from the images with 3D supervision
    raw = random_outputs(batch, seed=4, scale=0.5)
    raw["size_3d"] = raw["size_3d"].abs() + 1.0  # sizes above MIN_DIM: the clamp passes their gradient
    out = {k: v.clone().requires_grad_(True) for k, v in raw.items()}
    rec = record(out)
    (rec.depths.sum() + rec.log_sigmas.sum() + rec.height.sum() + rec.seg_v.sum()).backward()
    for key in ("depth", "size_3d", "offset_3d"):
        g = out[key].grad
        assert float(g[0].abs().sum()) > 0 and float(g[1].abs().sum()) == 0, key
    # the record holds c - log sqrt(2) (the Laplace scale's log); y_glo is read at the bottom keypoint at the
    # losses' down ratio
    for b, k in m.nonzero().tolist():
        c = float(out["depth"][b, 1, ys[b, k], xs[b, k]].detach())
        assert float(rec.log_sigmas[b, k, 0].detach()) == pytest.approx(c - 0.5 * math.log(2.0), rel=1e-6, abs=1e-6)
    o = LossOptions(dim_mean=MEAN, down_ratio=2)
    ctx = LossContext(outputs=out, batch=batch, options=o, targets=MonoDLEHost.prepare_targets(out, batch, o),
                      index=index, mask=m)
    want = (batch["center"].float() + batch["keypoints"][..., 8, :].float()) * 2 - batch["pad"].float()[:, None, :]
    torch.testing.assert_close(MonoDLEHost.target_objects(ctx).ground_uv[m], want[m])


def test_dimension_aware_gradient_for_sizes_under_a_metre():
    # a pedestrian-sized box (w 0.6, l 0.8 m): the 1 / D* weights use the true sizes, not a floor at 1 m
    from tests.models.helpers import KITTI_P2

    P2 = KITTI_P2.clone()
    P2[0, 0] = P2[1, 1] = 180.0
    P2[0, 2], P2[1, 2] = 125.0, 40.0
    batch = make_scene([[(-1.0, 12.0, 1.75, 0.6, 0.8, 0.3, 0)], [(1.0, 10.0, 1.7, 0.5, 0.9, -1.0, 0)]], P2=P2, **SMALL)
    dims = assert_dimension_aware_gradient(batch)
    assert float(dims.min()) < 1.0


def test_dimension_aware_value_is_the_plain_l1_mean_for_small_errors():
    # errors of a few centimetres (sum |s - s*| / D* well under 1): the compensation still makes the value the
    # plain L1 mean over the objects' 3 channels
    batch = small_scene()
    out = perfect_outputs(batch)
    g = torch.Generator().manual_seed(0)
    out["size_3d"] = out["size_3d"] + 0.02 * torch.randn(out["size_3d"].shape, generator=g)
    got = monodle_losses(out, batch, dim_mean=MEAN)["size3d_loss"]
    b, m = batch["mask"].nonzero(as_tuple=True)
    xs, ys = batch["center"][b, m].unbind(-1)
    err = (out["size_3d"][b, :, ys, xs] - batch["dims"][b, m]).abs()
    assert float((err / batch["dims"][b, m]).sum()) < 1.0
    assert got.item() == pytest.approx(err.mean().item(), rel=1e-5)


def test_targets_are_float32_whatever_the_batch_dtype():
    batch = small_scene()
    as64 = {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in batch.items()}
    as64["pad"] = batch["pad"].double()
    ref = monodle_targets(batch, dim_mean=MEAN, size_residual=False)
    got = monodle_targets(as64, dim_mean=MEAN, size_residual=False)
    for key, value in ref.items():
        assert got[key].dtype == value.dtype, key
        if value.is_floating_point():
            assert value.dtype == torch.float32, key
            torch.testing.assert_close(got[key], value, msg=key)
    # the residual targets too, with a float64 class-mean table
    ref = monodle_targets(batch, dim_mean=MEAN, size_residual=True)["size_3d"]
    got = monodle_targets(as64, dim_mean=MEAN.double(), size_residual=True)["size_3d"]
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref)


def test_residual_size_targets_use_the_clamped_class_mean():
    batch = small_scene()
    m = batch["mask"].bool()
    cls = batch["cls"].clone()
    cls[m] = torch.tensor([0, 2, 1])  # three classes in the used slots
    batch = dict(batch, cls=cls)
    dims = batch["dims"].float()
    t = monodle_targets(batch, dim_mean=DIM_MEAN, size_residual=True)  # a 3-row table: each its own row
    torch.testing.assert_close(t["size_3d"][m], (dims - DIM_MEAN[cls.clamp(0, 2)])[m])
    t = monodle_targets(batch, dim_mean=DIM_MEAN[:1], size_residual=True)  # 1 row: every id clamps to it
    torch.testing.assert_close(t["size_3d"][m], (dims - DIM_MEAN[0])[m])


def test_crop_scale_flags_of_any_dtype_mask_the_3d_targets():
    batch = small_scene()
    m = batch["mask"].bool()
    for flags in (torch.tensor([False, True]), torch.tensor([0, 1]), torch.tensor([0.0, 1.0])):
        t = monodle_targets(dict(batch, crop_scale_aug=flags), dim_mean=MEAN, size_residual=False)
        assert torch.equal(t["mask_3d"], m & torch.tensor([True, False])[:, None]), flags.dtype
        assert torch.equal(t["mask_2d"], m)


def test_decoded_sizes_add_the_clamped_class_mean_in_the_sizes_dtype():
    from monocd.models.hosts.monodle import decode_dims

    # five classes (more rows than the 3 sizes, so the table's row count is the one that clamps)
    table = torch.tensor([[1.5, 1.6, 3.9], [1.8, 0.6, 0.8], [1.7, 0.6, 1.8], [3.2, 2.6, 11.0], [2.1, 1.9, 5.0]],
                         dtype=torch.float64)
    cls = torch.tensor([-1, 0, 1, 3, 4, 7])  # -1 and 7 clamp to the first and the last row
    raw = torch.tensor([[0.1, -0.1, 0.2], [0.0, 0.0, 0.0], [-0.3, 0.1, 0.5], [0.2, 0.2, -1.0],
                        [-0.1, 0.0, 0.3], [-10.0, 0.4, 0.0]])
    by_hand = torch.tensor([[1.6, 1.5, 4.1], [1.5, 1.6, 3.9], [1.5, 0.7, 1.3], [3.4, 2.8, 10.0],
                            [2.0, 1.9, 5.3], [0.01, 2.3, 5.0]])  # row 0 (-1), 0, 1, 3, 4, 4 (7); 2.1 - 10 -> 0.01
    got = decode_dims(raw, cls, table, size_residual=True)
    assert got.dtype == torch.float32  # the sizes' dtype, not the float64 table's
    torch.testing.assert_close(got, by_hand)
    # without the residual: the raw sizes themselves, >= 0.01 m
    torch.testing.assert_close(decode_dims(raw, cls, table, size_residual=False), raw.clamp(min=0.01))


def test_head_defaults_are_the_releases_and_the_init_per_stem_slice():
    head = MonoDLEHead()  # the 64-channel neck, 3 classes, head width 256
    assert head.stem.in_channels == 64 and head.stem.out_channels == 7 * 256 and head.head_conv == 256
    assert head.outputs["heatmap"].out_channels == 3 and head.outputs["heatmap"].in_channels == 256
    torch.manual_seed(0)
    hc = 64
    head = MonoDLEHead(64, num_classes=3, head_conv=hc)
    w, b = head.stem.weight.detach(), head.stem.bias.detach()  # [7 hc, 64, 3, 3], [7 hc]
    bound = 1 / math.sqrt(64 * 9)  # PyTorch's default conv init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), weight and bias
    for i, key in enumerate(head.channels):
        ws, bs = w[i * hc:(i + 1) * hc], b[i * hc:(i + 1) * hc]
        if key == "heatmap":  # the heatmap's 3x3 conv keeps the default (std bound / sqrt(3) = 0.024)
            assert ws.abs().max() <= bound and abs(ws.std().item() - bound / math.sqrt(3)) < 1e-3, key
            assert bs.abs().max() <= bound and bs.abs().min() > 0, key
            out = head.outputs[key]
            assert torch.all(out.bias == HEATMAP_BIAS)
            assert out.weight.abs().max() <= 1 / math.sqrt(hc) and out.weight.std() > 0.03  # the default too
            continue
        # every other 3x3 conv: N(0, 0.001) weights (36864 draws: mean within 5e-5, std within 5 %), zero bias
        assert abs(ws.mean().item()) < 5e-5 and abs(ws.std().item() - 0.001) < 5e-5, key
        assert torch.all(bs == 0), key
        out = head.outputs[key]
        assert abs(out.weight.std().item() - 0.001) < 3e-4 and torch.all(out.bias == 0), key


def test_host_defaults_head_width_and_refusals():
    from monocd.errors import MonocdError
    from monocd.models.complementary import ComplementaryBranch
    from monocd.models.hosts.monodle import MonoDLEHost

    host = MonoDLEHost()  # 64 neck channels, Car only, head width 256
    assert host.stem.in_channels == 64 and host.stem.out_channels == 7 * 256 and host.head_conv == 256
    assert host.outputs["heatmap"].out_channels == 1 and host.outputs["size_3d"].in_channels == 256
    small = MonoDLEHost(in_channels=6, num_classes=2, head_conv=8)
    assert small.stem.in_channels == 6 and small.stem.out_channels == 56 and small.head_conv == 8
    assert small.outputs["heatmap"].out_channels == 2 and small.outputs["heading"].in_channels == 8
    with pytest.raises(MonocdError, match="the monodle host has no option bogus"):
        MonoDLEHost(in_channels=6, head_conv=8, options={"bogus": True})
    with pytest.raises(MonocdError, match="the monodle host carries 1 complementary depths"):
        MonoDLEHost(in_channels=6, head_conv=8, complementary=ComplementaryBranch(6, 8, own_stems=True, num_depths=3))


def test_heading_bins_of_float32_angles_at_the_bin_edges_are_the_float64_floor():
    """The bin is floor(((alpha + 15 deg) mod 360 deg) / 30 deg): float32 angles a few ulps either side of every
    edge get the bin of the same angle in float64 (a true division then truncation rounds -1.8325960636 rad,
    3 ulps below the -105 deg edge, up into bin 9), and one ulp below -15 deg, where the float32 remainder rounds
    up to 2 pi exactly, stays in bin 11 (not 12) with its residual +15 deg."""
    from monocd.models.hosts.monodle import HEADING_BIN_WIDTH

    edges = torch.tensor([(k + 0.5) * HEADING_BIN_WIDTH - 2 * math.pi for k in range(12)], dtype=torch.float32)
    lo, hi = edges.clone(), edges.clone()
    for _ in range(4):  # 4 ulps off the edge: float32 rounding of alpha + 15 deg cannot cross it
        lo, hi = torch.nextafter(lo, lo - 1), torch.nextafter(hi, hi + 1)
    probes = torch.cat([lo, hi, torch.tensor([-1.8325960636])])
    b32, _ = heading_to_bin(probes)
    shifted64 = torch.remainder(probes.double() + HEADING_BIN_WIDTH / 2, 2 * math.pi)
    want = torch.floor(shifted64 / HEADING_BIN_WIDTH).long() % 12
    assert torch.equal(b32, want)
    assert int(heading_to_bin(torch.tensor([-1.8325960636]))[0]) == 8  # 3.5e-7 rad below -105 deg
    below = torch.nextafter(torch.tensor(-HEADING_BIN_WIDTH / 2, dtype=torch.float32), torch.tensor(-1.0))
    b, r = heading_to_bin(below[None])
    assert int(b) == 11
    assert float(r) == pytest.approx(HEADING_BIN_WIDTH / 2, abs=1e-6)


def test_decode_records_stay_float32_for_float64_image_sizes_and_a_float64_default_dtype():
    """The 2D box's clip limits come from ``image_size`` of any dtype, and the (empty) keypoints take the box's
    dtype, not the default one: under float64 image sizes or a float64 default dtype every decoded float field
    is float32 with the values of the float32 run."""
    batch = small_scene()
    out = perfect_outputs(batch, log_sigma=-0.5)
    big = dict(out, size_2d=torch.full_like(out["size_2d"], 1000.0))  # every box reaches the limits
    kw = dict(P2=batch["P2"], pad=batch["pad"], dim_mean=MEAN, max_detections=10)
    ref = decode_monodle(big, image_size=batch["image_size"], **kw)
    as64 = decode_monodle(big, image_size=batch["image_size"].double(), **kw)
    assert as64["box2d"].dtype == torch.float32
    torch.testing.assert_close(as64["box2d"], ref["box2d"])
    old = torch.get_default_dtype()
    try:
        torch.set_default_dtype(torch.float64)
        d64 = decode_monodle(big, image_size=batch["image_size"], **kw)
    finally:
        torch.set_default_dtype(old)
    for name, v in ref.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            assert d64[name].dtype == v.dtype, name
    assert d64["keypoints"].dtype == torch.float32 and d64["keypoints"].shape[-2] == 0
