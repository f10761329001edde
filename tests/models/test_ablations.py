"""Paper ablations (y sources, complementary forms, horizon-only control) and the released switches
(training bugs 1 and 2, the released decode) against hand computations of the spec's formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monocd.models.decode import decode
from monocd.models.detector import MonoCD
from monocd.models.horizon_fit import fit_horizon
from monocd.models.losses import LossWeights, compute_losses, training_y_glo
from tests.models.helpers import (
    DIM_MEAN,
    SCENE_BOXES,
    SCENE_BOXES_2,
    make_scene,
    targets_to_outputs,
    tilted_plane,
)

MEAN = DIM_MEAN[:1]
DEPTH_PAIRS = (((8, 9),), ((0, 4), (2, 6)), ((1, 5), (3, 7)))


@pytest.fixture(scope="module")
def scene():
    return make_scene([SCENE_BOXES, SCENE_BOXES_2], planes=[tilted_plane(), tilted_plane(-0.01, 0.02)])


def noisy(outputs: dict, scale: float = 0.2, seed: int = 0, keys=None) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {k: v + scale * torch.randn(v.shape, generator=g) if keys is None or k in keys else v
            for k, v in outputs.items()}


def ray_plane_y(P2: np.ndarray, plane: np.ndarray, u: float, v: float) -> float:
    """y of the point seen at pixel (u, v) on the plane, by solving P2 [X; 1] = s (u, v, 1), n.X + d = 0."""
    A = np.zeros((4, 4))
    rhs = np.zeros(4)
    A[:3, :3] = P2[:, :3]
    A[:3, 3] = -np.array([u, v, 1.0])
    rhs[:3] = -P2[:, 3]
    A[3, :3] = plane[:3]
    rhs[3] = -plane[3]
    return float(np.linalg.solve(A, rhs)[1])


# -- released training behaviours ------------------------------------------------------------------------------
def test_y_glo_doubled_center_is_the_release_pixel(scene):
    out = targets_to_outputs(scene, dim_mean=MEAN)
    fixed = training_y_glo(out, scene, y_source="plane")
    doubled = training_y_glo(out, scene, y_source="plane", doubled_center=True)
    P2s, planes = scene["P2"].double().numpy(), scene["ground_plane"].double().numpy()
    pad = scene["pad"].double().numpy()
    for b, m in zip(*np.nonzero(scene["mask"].numpy()), strict=True):
        c = scene["center"][b, m].double().numpy()
        kp8 = scene["keypoints"][b, m, 8].double().numpy()
        u, v = (c + kp8) * 4 - pad[b]  # paper: the bottom centre
        assert float(fixed[b, m]) == pytest.approx(min(max(ray_plane_y(P2s[b], planes[b], u, v), -2.14), 4.09),
                                                   abs=2e-5)
        u2, v2 = (2 * c + kp8) * 4 - pad[b]  # spec §5.8 bug 1: the centre added twice
        y2 = min(max(ray_plane_y(P2s[b], planes[b], u2, v2), -2.14), 4.09)
        assert float(doubled[b, m]) == pytest.approx(y2, abs=2e-5)
    assert not torch.allclose(fixed[scene["mask"]], doubled[scene["mask"]])


def _hand_comp_loss(out, batch, invalid, *, summed: bool) -> float:
    """compensated_depth_loss of spec §5.8 by hand (numpy), with y_glo on the given plane at the GT bottom."""
    P2s, planes = batch["P2"].double().numpy(), batch["ground_plane"].double().numpy()
    pad = batch["pad"].double().numpy()
    Wo = out["heatmap"].shape[-1]
    good_sum, bad_sum, n_good, n_bad = 0.0, 0.0, 0, 0
    for b, m in zip(*np.nonzero(batch["mask"].numpy()), strict=True):
        c = batch["center"][b, m].double().numpy()
        pix = int(c[1]) * Wo + int(c[0])
        read = {k: v[b].reshape(v.shape[1], -1)[:, pix].double().numpy() for k, v in out.items()}
        H = math.exp(read["dims"][0]) * float(MEAN[0, 0])
        kp = read["keypoints"].reshape(10, 2)
        rows = (c[1] + kp[:, 1]) * 4 - pad[b, 1]
        u8, v8 = (c + batch["keypoints"][b, m, 8].double().numpy()) * 4 - pad[b]
        y = min(max(ray_plane_y(P2s[b], planes[b], u8, v8), -2.14), 4.09)
        P = P2s[b]
        z_gt = float(batch["depth"][b, m])
        for g, pairs in enumerate(DEPTH_PAIRS):
            zs = []
            for bot, top in pairs:
                vm = (rows[bot] + rows[top]) / 2  # Eq. 14 with the release's P2[1,3], P2[2,3] terms (spec §6.4)
                zs.append(((y - H / 2) * P[1, 1] + P[1, 3] - vm * P[2, 3]) / (vm - P[1, 2]))
            z = min(max(float(np.mean(zs)), 0.1), 100.0)
            u = min(max(float(read["comp_log_sigma"][g]), -10.0), 10.0)
            if invalid[b, m, g]:
                bad_sum += abs(z - z_gt) * math.exp(-u)
                n_bad += 1
            else:
                good_sum += abs(z - z_gt) * math.exp(-u) + u
                n_good += 1
    return 0.1 * (good_sum / max(n_good, 1) + (bad_sum if summed else bad_sum / max(n_bad, 1)))


@pytest.mark.parametrize("summed", [False, True])
def test_comp_loss_sum_is_the_release_formula(scene, summed):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN), keys=("keypoints", "dims", "comp_log_sigma"))
    batch = dict(scene)
    invalid = torch.zeros_like(scene["depth_valid"])
    invalid[0, 0, 1] = invalid[0, 1, 2] = invalid[1, 0, 0] = True  # three invalid groups
    batch["depth_valid"] = scene["depth_valid"] & ~invalid
    terms = compute_losses(out, batch, weights=LossWeights(), dim_mean=MEAN, complementary=True,
                           y_source="plane", comp_loss_sum=summed)
    expected = _hand_comp_loss(out, batch, (~batch["depth_valid"]).numpy(), summed=summed)
    assert float(terms["compensated_depth_loss"]) == pytest.approx(expected, rel=1e-4)


# -- released decode ----------------------------------------------------------------------------------------
def test_released_decode_formulas_by_hand(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN), keys=("keypoints", "dims", "offset_3d"), scale=0.3)
    kw = dict(P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], dim_mean=MEAN,
              complementary=True, score_threshold=0.0, max_detections=6)
    ours = decode(out, **kw)
    rel = decode(out, **kw, released_semantics=True)
    torch.testing.assert_close(rel["peak"], ours["peak"])
    torch.testing.assert_close(rel["keypoints"], ours["keypoints"])
    P2s, pad = scene["P2"].double().numpy(), scene["pad"].double().numpy()
    for b in range(2):
        P = P2s[b]
        fu, fv, cu, cv = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
        a, bb, c, d = rel["ground_plane"][b].double().numpy()
        for k in range(6):
            H = float(rel["dims"][b, k, 0])
            kp = rel["keypoints"][b, k].double().numpy()  # img px
            # Appendix B step 8: z = fu H / (relu(v_b - v_t) + 1e-3), corner groups averaged, clamped
            for g, pairs in enumerate(DEPTH_PAIRS):
                z = np.mean([fu * H / (max(kp[bot, 1] - kp[top, 1], 0.0) + 1e-3) for bot, top in pairs])
                assert float(rel["depths"][b, k, 1 + g]) == pytest.approx(min(max(z, 0.1), 100.0), rel=1e-5)
            # spec §6.3: n = (fv/fu)(U - cu)/(V - cv), m = fv/(V - cv), y = -d / (a n + c m + b)
            U, V = kp[8]
            n, m = (fv / fu) * (U - cu) / (V - cv), fv / (V - cv)
            y = min(max(-d / (a * n + c * m + bb), -2.14), 4.09)
            assert float(rel["y_glo"][b, k]) == pytest.approx(y, abs=1e-4)
            # spec §6.6: x = (u - cu) z / fu + b_x, y = (v - cv) z / fv + b_y, b_* = -P2[*, 3] / f_*
            z = float(rel["depth"][b, k])
            uc, vc = ((rel["peak"][b, k] + out["offset_3d"][b, :, int(rel["peak"][b, k, 1]),
                                                              int(rel["peak"][b, k, 0])]) * 4).double().numpy() - pad[b]
            loc = rel["location"][b, k].double().numpy()
            assert loc[0] == pytest.approx((uc - cu) * z / fu - P[0, 3] / fu, abs=1e-4)
            assert loc[1] == pytest.approx((vc - cv) * z / fv - P[1, 3] / fv + H / 2, abs=1e-4)
            assert loc[2] == pytest.approx(z, abs=1e-5)
    # 2D boxes: (peak -+ relu(ltrb)) * 4 - pad, clamped to the padded canvas [0, 4 Wo - 1] x [0, 4 Ho - 1]
    Ho, Wo = out["heatmap"].shape[-2:]
    for b in range(2):
        for k in range(6):
            x, y = (int(v) for v in rel["peak"][b, k])
            ltrb = out["box2d"][b, :, y, x].clamp(min=0).double().numpy()
            box = np.array([x - ltrb[0], y - ltrb[1], x + ltrb[2], y + ltrb[3]]) * 4 - np.tile(pad[b], 2)
            box = np.minimum(np.maximum(box, 0), [4 * Wo - 1, 4 * Ho - 1] * 2)
            np.testing.assert_allclose(rel["box2d"][b, k].double().numpy(), box, atol=1e-4)
    wide = {**out, "box2d": out["box2d"] + 500.0}  # every box runs off the image
    r_wide, o_wide = decode(wide, **kw, released_semantics=True), decode(wide, **kw)
    assert float(r_wide["box2d"][..., 2].max()) == 4 * Wo - 1 and float(r_wide["box2d"][..., 3].max()) == 4 * Ho - 1
    assert float(o_wide["box2d"][..., 2].max()) == float(scene["image_size"][0, 0] - 1)
    # the exact geometry differs (P2's translation, the keypoint-depth guard), if only by a little
    assert not torch.allclose(rel["location"], ours["location"], atol=1e-6, rtol=0)


def test_released_horizon_fit_ties_and_columns():
    Ho, Wo, pad_x, pad_y = 24, 80, 6, 4
    W = 4 * Wo - 2 * pad_x  # columns 2 .. 78 on the image; the release uses 2 .. 77
    logits = torch.full((1, 1, Ho, Wo), -10.0)
    logits[..., 10, :] = 12.0  # saturated: clamped probability 1 - 1e-4
    logits[..., 13, :] = 20.0  # also saturated: ties with row 10 in probability, wins in logits
    logits[..., 78] = -10.0
    logits[..., 2, 78] = 30.0  # an outlier in the last on-image column, which the release drops
    pad = torch.tensor([[pad_x, pad_y]])
    size = torch.tensor([[W, 100]])
    k_rel, b_rel = fit_horizon(logits, pad=pad, image_size=size, released=True)
    # release: every used column's first saturated row is 10 -> v_out = 10 -> b_h = 4 * 10 + k pad_x - pad_y
    assert float(k_rel) == pytest.approx(0.0, abs=1e-6)
    assert float(b_rel) == pytest.approx(4 * 10 - pad_y, abs=1e-4)
    k, b = fit_horizon(logits, pad=pad, image_size=size)
    assert float(k) != pytest.approx(0.0, abs=1e-4)  # our fit: logits pick row 13 and see the outlier


# -- ablations: switches are live, training lowers the loss ----------------------------------------------------
SWITCHES = [
    {}, {"y_source": "fixed"}, {"y_source": "plane"}, {"y_source": "local"}, {"comp_form": "z_glo"},
    {"comp_form": "eq15"}, {"horizon_only": True}, {"y_glo_doubled_center": True, "comp_loss_sum": True},
]


@pytest.mark.parametrize("switch", SWITCHES, ids=lambda s: ",".join(s) or "default")
def test_a_few_steps_lower_the_loss(scene, switch):
    base = noisy(targets_to_outputs(scene, dim_mean=MEAN), scale=0.5)
    params = {k: v.clone().requires_grad_(True) for k, v in base.items()}
    opt = torch.optim.Adam(params.values(), lr=0.02)
    totals = []
    for _ in range(15):
        terms = compute_losses(params, scene, weights=LossWeights(), dim_mean=MEAN, complementary=True, **switch)
        total = sum(terms.values())
        totals.append(float(total.detach()))
        opt.zero_grad()
        total.backward()
        opt.step()
    assert totals[-1] < 0.8 * totals[0]
    assert ("compensated_depth_loss" in terms) == (not switch.get("horizon_only"))
    assert "horizon_hm_loss" in terms


def test_y_source_and_form_change_the_complementary_terms_only(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN))
    ref = compute_losses(out, scene, weights=LossWeights(), dim_mean=MEAN, complementary=True)
    comp_terms = {"compensated_depth_loss", "weighted_avg_depth_loss", "corner_loss"}
    for switch in SWITCHES[1:6]:
        got = compute_losses(out, scene, weights=LossWeights(), dim_mean=MEAN, complementary=True, **switch)
        for name in ref:
            if name in comp_terms:
                continue
            assert float(got[name]) == float(ref[name]), (switch, name)
        assert float(got["compensated_depth_loss"]) != float(ref["compensated_depth_loss"]), switch


def test_local_y_is_the_hosts_bottom_centre(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN), keys=("depth",), scale=0.1)
    dec = decode(out, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], dim_mean=MEAN,
                 complementary=True, y_source="local", score_threshold=0.0, max_detections=4)
    assert torch.isnan(dec["ground_plane"]).all()
    # by hand: merge the 4 host depths (Eq. 2), unproject keypoint 8 at it, take y
    s = dec["sigmas"][..., :4]
    z = (dec["depths"][..., :4] / s).sum(-1) / (1 / s).sum(-1)
    P = scene["P2"][:, None].double()
    uv = dec["keypoints"][..., 8, :].double()
    for b in range(2):
        for k in range(4):
            Pb = P[b, 0].numpy()
            zk = float(z[b, k])
            u, v = uv[b, k].numpy()
            # solve P2 [x, y, zk, 1] ~ (u, v, 1) for x, y
            A = np.array([[Pb[0, 0] - u * Pb[2, 0], Pb[0, 1] - u * Pb[2, 1]], [Pb[1, 0] - v * Pb[2, 0], Pb[1, 1] - v * Pb[2, 1]]])
            r = np.array([u * Pb[2, 3] - Pb[0, 3] - (Pb[0, 2] - u * Pb[2, 2]) * zk,
                          v * Pb[2, 3] - Pb[1, 3] - (Pb[1, 2] - v * Pb[2, 2]) * zk])
            y = np.linalg.solve(A, r)[1]
            assert float(dec["y_glo"][b, k]) == pytest.approx(min(max(y, -2.14), 4.09), abs=1e-4)


def test_horizon_only_network_and_decode(scene):
    net = MonoCD(backbone="resnet18", pretrained=False, neck="plain", head_conv=8, host_options={"edge_fusion": False},
                 horizon_only=True).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, 64, 128))
    assert "horizon" in out and "comp_log_sigma" not in out
    assert not any("comp_out" in k for k in net.state_dict())
    full = targets_to_outputs(scene, dim_mean=MEAN)
    del full["comp_log_sigma"]
    dec = decode(full, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"], dim_mean=MEAN,
                 complementary=False)
    assert dec["depths"].shape[-1] == 4 and torch.isfinite(dec["ground_plane"]).all()
    terms = compute_losses(full, scene, weights=LossWeights(), dim_mean=MEAN, complementary=True, horizon_only=True)
    assert "horizon_hm_loss" in terms and "compensated_depth_loss" not in terms
