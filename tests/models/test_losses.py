"""Losses (spec §5, DESIGN §3): minimum at perfect predictions, gradients, empty batches, per-image
calibration, and that optimising the outputs drives the total down."""

from __future__ import annotations

import pytest
import torch

from monocd.geometry import Calibration, flat_plane
from monocd.models.losses import LOSS_NAMES, LossWeights, compute_losses
from tests.models.helpers import (
    DIM_MEAN,
    KITTI_P2,
    SCENE_BOXES,
    SCENE_BOXES_2,
    make_scene,
    targets_to_outputs,
    tilted_plane,
)

MEAN = DIM_MEAN[:1]


def losses(outputs, batch, **kw):
    kw.setdefault("complementary", True)
    return compute_losses(outputs, batch, weights=LossWeights(), dim_mean=MEAN, **kw)


def noisy(outputs: dict, scale: float = 0.3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {k: v + scale * torch.randn(v.shape, generator=g) for k, v in outputs.items()}


@pytest.fixture(scope="module")
def scene():
    return make_scene([SCENE_BOXES, SCENE_BOXES_2])


def test_perfect_predictions_give_the_minimum(scene):
    # log sigma 0 makes the uncertainty terms exactly |error|; the GT plane makes the compensated depths exact
    out = targets_to_outputs(scene, dim_mean=MEAN, log_sigma=0.0)
    terms = losses(out, scene, y_source="plane")
    assert list(terms) == list(LOSS_NAMES)
    for name, value in terms.items():
        assert abs(float(value)) < 2e-4, (name, float(value))
    # with the horizon fitted from the GT heatmap the plane is within a rounding of the truth
    terms_h = losses(out, scene, y_source="horizon")
    assert float(terms_h["compensated_depth_loss"]) < 0.01


@pytest.mark.parametrize(
    ("key", "names"),
    [
        ("heatmap", ["hm_loss"]),
        ("box2d", ["bbox_loss"]),
        ("depth", ["depth_loss", "weighted_avg_depth_loss", "corner_loss"]),
        ("offset_3d", ["offset_loss", "corner_loss"]),
        ("ori_cls", ["orien_loss"]),
        ("ori_offset", ["orien_loss", "corner_loss"]),
        ("dims", ["dims_loss", "corner_loss"]),
        ("keypoints", ["keypoint_loss", "keypoint_depth_loss", "compensated_depth_loss"]),
        ("keypoint_log_sigma", ["keypoint_depth_loss"]),
        ("depth_log_sigma", ["depth_loss"]),
        ("comp_log_sigma", ["compensated_depth_loss"]),
        ("horizon", ["horizon_hm_loss"]),
    ],
)
def test_each_term_grows_when_its_output_is_wrong(scene, key, names):
    out = targets_to_outputs(scene, dim_mean=MEAN, log_sigma=0.0)
    base = losses(out, scene, y_source="plane")
    bad = dict(out)
    g = torch.Generator().manual_seed(1)
    scale = 10.0 if key in ("heatmap", "horizon", "ori_cls") else 0.5  # perfect logits are saturated
    bad[key] = out[key] + scale * torch.randn(out[key].shape, generator=g) + 0.2
    worse = losses(bad, scene, y_source="plane")
    for name in names:
        assert float(worse[name]) > float(base[name]) + 1e-3, (key, name)


def test_gradients_reach_every_output(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN))
    for key in ("heatmap", "horizon"):  # unsaturated logits, so the clamp passes gradients
        out[key] = torch.randn(out[key].shape, generator=torch.Generator().manual_seed(2))
    out = {k: v.requires_grad_(True) for k, v in out.items()}
    terms = losses(out, scene)
    total = sum(terms.values())
    assert torch.isfinite(total)
    total.backward()
    for key, value in out.items():
        assert value.grad is not None, key
        assert torch.isfinite(value.grad).all(), key
        assert value.grad.abs().sum() > 0, key
        per_channel = value.grad.abs().sum(dim=(0, 2, 3))
        if key not in ("ori_offset", "heatmap"):  # inactive bins / absent classes get no gradient
            assert (per_channel > 0).all(), (key, per_channel)


def test_baseline_has_four_depths_and_no_horizon(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN, complementary=False))
    terms = losses(out, scene, complementary=False)
    assert "compensated_depth_loss" not in terms and "horizon_hm_loss" not in terms
    assert all(torch.isfinite(v) for v in terms.values())


def test_zero_initialised_outputs_have_finite_gradients(scene):
    # a zero keypoint map gives zero-height segments: depths clamp, gradients must stay finite
    out = {k: torch.zeros_like(v, requires_grad=True) for k, v in targets_to_outputs(scene, dim_mean=MEAN).items()}
    total = sum(losses(out, scene).values())
    total.backward()
    for key, value in out.items():
        assert torch.isfinite(value.grad).all(), key


def test_empty_batch_gives_zero_connected_to_every_output():
    empty = make_scene([[], []])
    out = {k: v.requires_grad_(True) for k, v in noisy(targets_to_outputs(empty, dim_mean=MEAN)).items()}
    terms = losses(out, empty)
    assert set(terms) == set(LOSS_NAMES)
    for name, value in terms.items():
        assert float(value.detach()) == 0.0, name
        assert value.requires_grad, name
    sum(terms.values()).backward()
    for key, value in out.items():
        assert value.grad is not None, key
        assert torch.isfinite(value.grad).all() and float(value.grad.abs().sum()) == 0.0, key


def test_image_without_objects_does_not_shift_calibration():
    # image 0: another camera and another road, no objects; image 1 must be scored with its own
    p2_other = KITTI_P2.clone()
    p2_other[0, 0] = p2_other[1, 1] = 980.0
    p2_other[1, 2] = 150.0
    both = make_scene([[], SCENE_BOXES], P2=[p2_other, KITTI_P2], planes=[tilted_plane(-0.05, 0.08), tilted_plane()])
    alone = {k: (v[1:] if isinstance(v, torch.Tensor) else v[1:]) for k, v in both.items()}
    out_both = noisy(targets_to_outputs(both, dim_mean=MEAN), scale=0.2)
    out_alone = {k: v[1:] for k, v in out_both.items()}
    t_both, t_alone = losses(out_both, both), losses(out_alone, alone)
    for name in LOSS_NAMES:
        if name in ("hm_loss", "horizon_hm_loss"):  # image 0's maps add (correctly) to the dense terms
            continue
        torch.testing.assert_close(t_both[name], t_alone[name], rtol=1e-5, atol=1e-6, msg=name)
    # and the calibration matters: scoring image 1 with image 0's camera changes the depth terms
    swapped = dict(alone)
    swapped["P2"] = both["P2"][:1]
    t_swapped = losses(out_alone, swapped)
    assert abs(float(t_swapped["keypoint_depth_loss"]) - float(t_alone["keypoint_depth_loss"])) > 1e-3


def test_num_positive_reducer_scales_the_normalisers(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN))
    plain = losses(out, scene)
    doubled = losses(out, scene, num_positive_reducer=lambda c: 2 * c)
    for name in LOSS_NAMES:
        torch.testing.assert_close(doubled[name], plain[name] / 2, rtol=1e-5, atol=1e-7, msg=name)


def test_y_source_fixed_uses_the_flat_road(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN))
    fixed = losses(out, scene, y_source="fixed")
    flat = dict(scene)
    flat["ground_plane"] = flat_plane(1.65, dtype=torch.float32).expand(2, 4)
    given = losses(out, flat, y_source="plane")
    torch.testing.assert_close(fixed["compensated_depth_loss"], given["compensated_depth_loss"])


def test_focal_losses_run_in_float32_under_autocast(scene):
    out = noisy(targets_to_outputs(scene, dim_mean=MEAN))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        terms = losses({k: v.to(torch.bfloat16) for k, v in out.items()}, scene)
    assert terms["hm_loss"].dtype == torch.float32 and terms["horizon_hm_loss"].dtype == torch.float32
    ref = losses({k: v.to(torch.bfloat16).float() for k, v in out.items()}, scene)
    torch.testing.assert_close(terms["hm_loss"], ref["hm_loss"], rtol=1e-5, atol=1e-6)


def test_optimising_the_outputs_halves_the_loss():
    torch.manual_seed(0)
    half = Calibration(KITTI_P2).scaled(0.5).P  # a half-size camera keeps the maps small
    batch = make_scene([SCENE_BOXES, SCENE_BOXES_2], P2=half, image_size=(621, 187), canvas=(640, 192))
    assert int(batch["mask"].sum()) == 6
    shapes = {k: v.shape for k, v in targets_to_outputs(batch, dim_mean=MEAN).items()}
    params = {k: torch.zeros(s) for k, s in shapes.items()}
    params["heatmap"] -= 4.595  # the heads' prior bias
    params["horizon"] -= 4.595
    params["keypoints"] += 0.1 * torch.randn(shapes["keypoints"])
    params["box2d"] += 1.0  # off the relu kink
    params = {k: v.requires_grad_(True) for k, v in params.items()}
    opt = torch.optim.Adam(params.values(), lr=0.05)
    first = None
    for _ in range(40):
        opt.zero_grad()
        total = sum(losses(params, batch).values())
        first = float(total.detach()) if first is None else first
        total.backward()
        opt.step()
    final = float(sum(losses(params, batch).values()).detach())
    assert final < first / 2, (first, final)


# -- with the real network and the real encoder -------------------------------------------------------------
SMALL_P2 = torch.tensor([[72.0, 0, 62.0, 4.5], [0, 72.0, 24.0, -0.03], [0, 0, 1, 0.005]])
SMALL_FRAMES = [
    [(-2.0, 9.0, 1.5, 1.6, 3.9, 0.3, "Car"), (2.5, 14.0, 1.5, 1.6, 3.9, -1.0, "Car")],
    [(0.5, 7.0, 1.5, 1.6, 3.9, 2.0, "Car"), (-4.5, 4.5, 1.5, 1.6, 3.9, 0.2, "Car")],  # 2nd: centre off-image
]


def small_batch(frames):
    from tests.models.helpers import encoded_scene

    return encoded_scene(frames, P2=SMALL_P2, image_size=(124, 60), canvas=(128, 64), classes=("Car",))


@pytest.mark.parametrize("empty", [False, True])
def test_gradients_reach_every_parameter_of_a_tiny_network(empty):
    from monocd.models.detector import MonoCD

    batch = small_batch([[], []] if empty else SMALL_FRAMES)
    assert int(batch["mask"].sum()) == (0 if empty else 4) and int(batch["trunc"].sum()) == (0 if empty else 1)
    torch.manual_seed(0)
    model = MonoCD(num_classes=1, head_conv=8, neck="plain")
    out = model(torch.randn(2, 3, 64, 128), batch["edge_indices"], batch["edge_len"])
    terms = losses(out, batch)
    total = sum(terms.values())
    total.backward()
    assert torch.isfinite(total)
    for name, p in model.named_parameters():
        assert p.grad is not None, name  # DDP needs every parameter in the graph, even for an empty batch
        assert torch.isfinite(p.grad).all(), name
        if empty:
            assert float(total.detach()) == 0.0 and float(p.grad.abs().sum()) == 0.0, name
        else:
            assert float(p.grad.abs().sum()) > 0, name


def test_real_fixture_targets_as_predictions(kitti_root):
    from tests.models.helpers import encoded_fixture_batch

    batch = encoded_fixture_batch(kitti_root)
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN, log_sigma=0.0)
    terms = compute_losses(out, batch, weights=LossWeights(), dim_mean=DIM_MEAN, complementary=True,
                           y_source="plane")
    for name, value in terms.items():
        if name in ("compensated_depth_loss", "weighted_avg_depth_loss", "corner_loss"):
            continue  # the planes files do not pass through the objects' bottoms
        assert abs(float(value)) < 2e-4, (name, float(value))
    noisy_terms = compute_losses(noisy(out), batch, weights=LossWeights(), dim_mean=DIM_MEAN, complementary=True)
    assert all(torch.isfinite(v) for v in noisy_terms.values())


def test_training_y_glo_is_taken_once_at_the_gt_bottom_keypoint():
    from monocd.models.losses import training_y_glo

    # objects stand on the plane: at the GT bottom pixel the plane height is the label's bottom y exactly
    # (the release's doubled centre offset would land far below the horizon and give another height)
    batch = make_scene([SCENE_BOXES, SCENE_BOXES_2])
    out = targets_to_outputs(batch, dim_mean=MEAN)
    y = training_y_glo(out, batch, y_source="plane")
    m = batch["mask"]
    torch.testing.assert_close(y[m], batch["location"][..., 1][m], atol=1e-4, rtol=0)
    # from the predicted horizon heatmap of the same image: the GT heatmap gives nearly the same heights
    y_h = training_y_glo(out, batch, y_source="horizon")
    assert (y_h[m] - batch["location"][..., 1][m]).abs().max() < 0.02
    # and another predicted horizon moves them (the plane comes from the prediction, not from the batch)
    shifted = dict(out)
    shifted["horizon"] = torch.roll(out["horizon"], shifts=4, dims=2)
    assert (training_y_glo(shifted, batch, y_source="horizon")[m] - y_h[m]).abs().min() > 0.05
    # predicted keypoints do not enter y_glo
    moved = dict(out)
    moved["keypoints"] = out["keypoints"] + 3.0
    torch.testing.assert_close(training_y_glo(moved, batch, y_source="horizon"), y_h)


def test_split_batch_with_averaged_counts_equals_the_whole_batch():
    # what DDP sees: each rank normalises its half by the all-reduced count / 2, gradients are averaged,
    # so the mean of the ranks' losses must equal the loss of the whole batch on one process
    batch = make_scene([SCENE_BOXES, SCENE_BOXES_2[:1], SCENE_BOXES_2, SCENE_BOXES[:3]])
    out = noisy(targets_to_outputs(batch, dim_mean=MEAN), scale=0.2)
    halves = [{k: v[i:i + 2] for k, v in batch.items()} for i in (0, 2)]
    outs = [{k: v[i:i + 2] for k, v in out.items()} for i in (0, 2)]
    counts = []
    for h, o in zip(halves, outs):
        rec = []
        losses(o, h, num_positive_reducer=lambda c, rec=rec: rec.append(c) or c)
        counts.append(rec)
    sums = [a + b for a, b in zip(*counts)]
    per_rank = []
    for h, o in zip(halves, outs):
        it = iter(sums)
        per_rank.append(losses(o, h, num_positive_reducer=lambda c, it=it: next(it), num_replicas=2))
    whole = losses(out, batch)
    for name in LOSS_NAMES:
        torch.testing.assert_close((per_rank[0][name] + per_rank[1][name]) / 2, whole[name], rtol=1e-5, atol=1e-6,
                                   msg=name)


def test_negative_box_distances_still_get_a_gradient(scene):
    # relu(raw) alone gives a side whose raw output went negative no gradient: the hinge revives it
    out = targets_to_outputs(scene, dim_mean=MEAN)
    box = out["box2d"].detach().clone()
    box[:, 3] = -2.0  # every "bottom" distance dead
    box.requires_grad_(True)
    out = {**out, "box2d": box}
    loss = losses(out, scene)["bbox_loss"]
    (grad,) = torch.autograd.grad(loss, box)
    assert grad[:, 3].abs().sum() > 0  # pushed back up
    assert (grad[:, 3] <= 0).all()
    healthy = targets_to_outputs(scene, dim_mean=MEAN)
    assert float(losses(healthy, scene)["bbox_loss"]) == pytest.approx(0.0, abs=1e-5)


def test_comp_gradient_off_stops_the_complementary_depths_at_keypoints_and_height(scene):
    base = noisy(targets_to_outputs(scene, dim_mean=MEAN))

    def grads(**kw):
        out = {k: v.clone().requires_grad_(True) for k, v in base.items()}
        terms = losses(out, scene, **kw)
        terms["compensated_depth_loss"].backward()
        return terms, {k: v.grad for k, v in out.items()}

    on_terms, on = grads()
    off_terms, off = grads(comp_gradient=False)
    assert on["keypoints"].abs().sum() > 0 and on["dims"].abs().sum() > 0
    assert off["keypoints"].abs().sum() == 0 and off["dims"].abs().sum() == 0  # only the sigma is trained
    torch.testing.assert_close(off["comp_log_sigma"], on["comp_log_sigma"])
    for name in on_terms:  # the forward values are unchanged
        torch.testing.assert_close(off_terms[name], on_terms[name])


# -- gradient paths the spec prescribes (spec §5.7 - §5.11), on the hand-checked tiny batch -------------------
# test_loss_values.tiny_case: object 0 at out pixel (x, y) = (2, 2) with depth groups [valid, valid, invalid],
# object 1 (truncated) at (5, 1) with [valid, invalid, invalid], an empty slot at (0, 0).
GROUP_KEYPOINTS = ((8, 9), (0, 4, 2, 6), (1, 5, 3, 7))  # spec §2.3
TINY_OBJECTS = (((2, 2), (True, True, False)), ((1, 5), (True, False, False)))  # ((y, x), depth_valid)


def _tiny_grads(term: str, **kw):
    from tests.models.test_loss_values import losses as tiny_losses
    from tests.models.test_loss_values import tiny_case
    out, batch = tiny_case()
    out = {k: v.clone().requires_grad_(True) for k, v in out.items()}
    terms = tiny_losses(out, batch, **kw)
    (sum(terms.values()) if term == "total" else terms[term]).backward()
    return out, batch, terms, {k: (torch.zeros_like(v) if v.grad is None else v.grad) for k, v in out.items()}


def _nonzero_channels(grad: torch.Tensor) -> dict[tuple[int, int], list[int]]:
    """``{(y, x): [channels with a nonzero gradient]}`` of a ``[1, C, Ho, Wo]`` gradient."""
    nz = (grad[0] != 0).nonzero().tolist()
    pixels = sorted({(y, x) for _, y, x in nz})
    return {p: sorted(c for c, y, x in nz if (y, x) == p) for p in pixels}


@pytest.mark.parametrize("y_source", ["plane", "horizon"])
@pytest.mark.parametrize("term, sigma_key", [("keypoint_depth_loss", "keypoint_log_sigma"),
                                             ("compensated_depth_loss", "comp_log_sigma")])
def test_invalid_depth_groups_reach_only_their_sigma(term, sigma_key, y_source):
    """Spec §5.7 / §5.8: an invalid group's depth is detached, so the keypoints of an invalid group get no
    gradient from its depth term (only the rows v of the valid groups' keypoints do, x never), the 3D
    height gets it through the valid groups (dims channel h only), the sigmas of every group get it (the
    invalid ones are pushed up), and nothing else is reached: not the direct depth, not the horizon map
    (the training ground plane comes without gradient, spec §5.8), not the other branch's sigmas."""
    out, _, _, g = _tiny_grads(term, y_source=y_source)
    expect_kp = {p: sorted(2 * k + 1 for grp, ok in zip(GROUP_KEYPOINTS, valid) if ok for k in grp)
                 for p, valid in TINY_OBJECTS}
    assert _nonzero_channels(g["keypoints"]) == dict(sorted(expect_kp.items()))
    assert _nonzero_channels(g["dims"]) == {(1, 5): [0], (2, 2): [0]}
    # comp sigma of object 1, group 1 is 12, clamped to 10: no gradient there (spec §4.4)
    sig = {(1, 5): [0, 2] if sigma_key == "comp_log_sigma" else [0, 1, 2], (2, 2): [0, 1, 2]}
    assert _nonzero_channels(g[sigma_key]) == sig
    for key in out:
        if key not in ("keypoints", "dims", sigma_key):
            assert float(g[key].abs().sum()) == 0.0, key


def test_keypoint_depth_sigma_gradients_by_hand():
    """d keypoint_depth_loss / du per group, u the keypoint log sigma at the object's pixel, with the
    keypoint depths computed by hand (z = mean over the group's edges of fy H / (v_b - v_t) - tz, v the
    image row of a predicted keypoint): 0.2 (1 - |z - z*| e^-u) / 3 for the 3 valid groups, and
    -0.2 |z - z*| e^-u / 3 for the 3 invalid ones (no +u term)."""
    import math
    out, batch, _, g = _tiny_grads("keypoint_depth_loss", y_source="plane")
    P, pad = batch["P2"][0].double(), batch["pad"][0].double()
    fy, tz = float(P[1, 1]), float(P[2, 3])
    mean_h = {0: 1.5, 1: 1.75}  # test_loss_values.MEAN, class 0 and 1
    edges = (((8, 9),), ((0, 4), (2, 6)), ((1, 5), (3, 7)))
    for m, ((y, x), valid) in enumerate(TINY_OBJECTS):
        kp = out["keypoints"].detach().double()[0, :, y, x].reshape(10, 2)
        H = math.exp(float(out["dims"].detach()[0, 0, y, x])) * mean_h[int(batch["cls"][0, m])]
        v = [(y + float(kp[k, 1])) * 4 - float(pad[1]) for k in range(10)]
        z_gt = float(batch["depth"][0, m])
        for j, ok in enumerate(valid):
            z = sum(fy * H / (v[b] - v[t]) - tz for b, t in edges[j]) / len(edges[j])
            z = min(max(z, 0.1), 100.0)
            u = float(out["keypoint_log_sigma"].detach()[0, j, y, x])
            err = abs(z - z_gt) * math.exp(-u)
            expect = 0.2 * (1 - err) / 3 if ok else -0.2 * err / 3
            assert float(g["keypoint_log_sigma"][0, j, y, x]) == pytest.approx(expect, rel=1e-4), (m, j)


def test_soft_depth_reaches_every_branch_and_sigma():
    """Spec §5.9: the 7-depth soft depth has no validity mask, so its loss reaches the rows of all 10
    keypoints (invalid groups included), the height, the direct depth and every sigma that is not clamped
    (object 0's direct log sigma is -11, clamped to -10; object 1's comp sigma of group 1 is 12)."""
    out, _, _, g = _tiny_grads("weighted_avg_depth_loss", y_source="horizon")
    rows = [2 * k + 1 for k in range(10)]
    assert _nonzero_channels(g["keypoints"]) == {(1, 5): rows, (2, 2): rows}
    assert _nonzero_channels(g["dims"]) == {(1, 5): [0], (2, 2): [0]}
    assert _nonzero_channels(g["depth"]) == {(1, 5): [0], (2, 2): [0]}
    assert _nonzero_channels(g["depth_log_sigma"]) == {(1, 5): [0]}
    assert _nonzero_channels(g["keypoint_log_sigma"]) == {(1, 5): [0, 1, 2], (2, 2): [0, 1, 2]}
    assert _nonzero_channels(g["comp_log_sigma"]) == {(1, 5): [0, 2], (2, 2): [0, 1, 2]}
    for key in ("heatmap", "horizon", "box2d", "offset_3d", "ori_cls", "ori_offset"):
        assert float(g[key].abs().sum()) == 0.0, key


def test_horizon_map_is_trained_by_the_horizon_loss_alone():
    """Spec §4 / §5.8: the predicted horizon reaches the complementary depths only through a fit without
    gradient, so the sum of every other term gives the horizon map no gradient, and the total's gradient
    there equals horizon_hm_loss's alone."""
    from tests.models.test_loss_values import losses as tiny_losses
    out, batch, _, g_total = _tiny_grads("total", y_source="horizon")
    _, _, _, g_hz = _tiny_grads("horizon_hm_loss", y_source="horizon")
    assert float(g_total["horizon"].abs().sum()) > 0
    torch.testing.assert_close(g_total["horizon"], g_hz["horizon"], rtol=0, atol=0)
    out = {k: v.detach().clone().requires_grad_(True) for k, v in out.items()}
    rest = tiny_losses(out, batch, y_source="horizon")
    sum(v for k, v in rest.items() if k != "horizon_hm_loss").backward()
    assert out["horizon"].grad is None or float(out["horizon"].grad.abs().sum()) == 0.0


def test_empty_slot_pixel_gets_no_regression_gradient():
    """Values read at an empty slot (here pixel (0, 0)) are detached (losses.py): no term reaches any
    regression map there; only the heatmaps (focal losses over every pixel) do."""
    _, _, _, g = _tiny_grads("total", y_source="horizon")
    for key, grad in g.items():
        at = float(grad[0, :, 0, 0].abs().sum())
        if key in ("heatmap", "horizon"):
            assert at > 0, key
        else:
            assert at == 0.0, key
