"""The SMOKE host: heads and their parameter count, the release's radius rule and targets, the disentangled
corner loss against hand computations, decode, training, the complementary branch on and off, every class."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monocd.models.hosts.base import ComplementaryWeights, DecodeOptions, LossOptions
from monocd.models.hosts.smoke import (
    DEPTH_REF,
    HEATMAP_BIAS,
    SMOKEHead,
    SMOKEHost,
    SMOKELossWeights,
    decode_smoke,
    group_norm,
    smoke_encode_targets,
    smoke_losses,
    smoke_radius,
    smoke_targets,
)
from tests.models.helpers import DIM_MEAN, KITTI_P2, make_scene

CLASSES = ["Car", "Pedestrian", "Cyclist"]
#: SMOKE's terms with the four corner groups, without the complementary depth
FOUR_GROUPS = ("hm_loss", "depth_loss", "offset_loss", "dim_loss", "ori_loss")
SMALL = dict(image_size=(250, 90), canvas=(256, 96), num_classes=3)  # output map 64 x 24
#: (x, z, h, w, l, ry, cls): a car, a pedestrian, a cyclist; a second image with one car
SMALL_BOXES = [[(-1.0, 14.0, 1.5, 1.6, 3.9, 0.3, 0), (2.0, 22.0, 1.8, 0.7, 0.9, -2.0, 1),
                (-3.0, 18.0, 1.7, 0.6, 1.8, 1.2, 2)],
               [(0.5, 9.0, 1.55, 1.65, 3.7, 1.3, 0)]]


def small_p2() -> torch.Tensor:
    P2 = KITTI_P2.clone()
    P2[0, 0] = P2[1, 1] = 180.0  # a camera that fits 9..25 m objects into 250 x 90 px
    P2[0, 2], P2[1, 2] = 125.0, 40.0
    return P2


def small_scene(**kw) -> dict:
    return make_scene(SMALL_BOXES, P2=small_p2(), **SMALL, **kw)


def _logit(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p) - torch.log1p(-p)


def perfect_outputs(batch: dict, *, logit: float = 15.0) -> dict[str, torch.Tensor]:
    """The raw SMOKE output that decodes exactly to the batch's ground truth, written from the formulas of the
    module docstring (delta_z = (z - 28.01) / 16.32, dims = mean exp(sigmoid(x) - 0.5), alpha = atan2)."""
    heat = batch["heatmap"].float()
    B, C, Ho, Wo = heat.shape
    mask = batch["mask"]
    mean = DIM_MEAN[batch["cls"]]  # [B, M, 3]
    alpha = batch["alpha"].float()
    values = {
        "depth": ((batch["depth"].float() - 28.01) / 16.32)[..., None],
        "offset_3d": batch["offset_3d"].float(),
        "dims": _logit(torch.log(batch["dims"].float() / mean) + 0.5),
        "ori": torch.stack((torch.sin(alpha), torch.cos(alpha)), -1) * 3.0,  # any scale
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
    ch = {"heatmap": C, "depth": 1, "offset_3d": 2, "dims": 3, "ori": 2}
    return {k: scale * torch.randn(B, c, Ho, Wo, generator=g) for k, c in ch.items()}


def with_branch_outputs(out: dict, seed: int = 7) -> dict:
    g = torch.Generator().manual_seed(seed)
    B, _, Ho, Wo = out["heatmap"].shape
    return dict(out, horizon=torch.randn(B, 1, Ho, Wo, generator=g),
                comp_log_sigma=torch.randn(B, 1, Ho, Wo, generator=g),
                depth_log_sigma=torch.randn(B, 1, Ho, Wo, generator=g))


# ---------------------------------------------------------------------------------------------------------
# heads
# ---------------------------------------------------------------------------------------------------------
def test_head_shapes_init_and_parameter_count_by_hand():
    head = SMOKEHead(64, num_classes=3, head_conv=32)
    out = head(torch.randn(2, 64, 6, 10))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "heatmap": (2, 3, 6, 10), "depth": (2, 1, 6, 10), "offset_3d": (2, 2, 6, 10), "dims": (2, 3, 6, 10),
        "ori": (2, 2, 6, 10)}
    stem = 64 * 32 * 9 + 32 + 2 * 32  # 3x3 conv with bias + GroupNorm's weight and bias
    assert sum(p.numel() for p in head.parameters()) == 2 * stem + (32 * 3 + 3) + (32 * 8 + 8)
    with_sigma = SMOKEHead(64, num_classes=3, head_conv=32, direct_sigma=True)
    assert sum(p.numel() for p in with_sigma.parameters()) == 2 * stem + (32 * 3 + 3) + (32 * 8 + 8) + (32 + 1)
    assert torch.all(head.outputs["heatmap"].bias == HEATMAP_BIAS) and HEATMAP_BIAS == -2.19
    assert torch.all(head.outputs["regression"].bias == 0) and torch.all(head.stems["regression"][0].bias == 0)
    assert head.stems["heatmap"][1].num_groups == 32
    assert (group_norm(256).num_groups, group_norm(48).num_groups, group_norm(8).num_groups) == (32, 16, 8)
    # the four regression outputs are the 8 channels of one 1x1 conv, in the release's order
    x = torch.randn(1, 64, 5, 7)
    reg = head.outputs["regression"](head.stems["regression"](x))
    got = head(x)
    assert torch.equal(torch.cat([got[k] for k in ("depth", "offset_3d", "dims", "ori")], 1), reg)


# ---------------------------------------------------------------------------------------------------------
# targets
# ---------------------------------------------------------------------------------------------------------
def test_radius_rule_of_the_release_by_hand():
    # h = w = 10 out px, overlap 0.7: the three roots (20 - sqrt(400 - 4 * 30 / 1.7)) / 2 = 0.925,
    # (40 - sqrt(1600 - 16 * 30)) / 8 = 0.8167, (-14 + sqrt(196 + 4 * 2.8 * 30)) / 5.6 = 1.6205
    r = smoke_radius(np.array([10.0]), np.array([10.0]))
    assert r[0] == pytest.approx((40 - math.sqrt(1600 - 480)) / 8, rel=1e-9)
    assert r[0] == pytest.approx(0.8167, abs=1e-4)
    from monocd.data.targets import gaussian_radius

    assert gaussian_radius(np.array([10.0]), np.array([10.0]))[0] > 3 * r[0]  # the shared (CenterNet) rule: over 3x larger
    r = smoke_radius(np.array([40.0, 12.0]), np.array([30.0, 60.0]))
    h, w = 40.0, 30.0
    b1, c1 = h + w, h * w * 0.3 / 1.7
    b2, c2 = 2 * (h + w), 0.3 * h * w
    b3, c3 = -1.4 * (h + w), -0.3 * h * w
    expect = min((b1 - math.sqrt(b1 ** 2 - 4 * c1)) / 2, (b2 - math.sqrt(b2 ** 2 - 16 * c2)) / 8,
                 (b3 + math.sqrt(b3 ** 2 - 4 * 2.8 * c3)) / 5.6)
    assert r[0] == pytest.approx(expect, rel=1e-9)


def _labels(objs):
    from monocd.data.kitti import LabelArrays

    n = len(objs)
    return LabelArrays(
        types=[o[0] for o in objs], truncated=np.zeros(n), occluded=np.zeros(n, np.int64), alpha=np.zeros(n),
        box2d=np.array([o[4] for o in objs], float).reshape(n, 4), dims=np.array([o[1] for o in objs], float),
        location=np.array([o[2] for o in objs], float), ry=np.array([o[3] for o in objs], float))


def test_encode_targets_on_hand_made_objects_of_every_class():
    P2 = small_p2().double()
    objs = [("Car", (1.5, 1.6, 3.9), (-1.0, 1.6, 14.0), 0.3, (60, 30, 120, 70)),
            ("Pedestrian", (1.8, 0.7, 0.9), (2.0, 1.6, 12.0), -2.0, (140, 30, 160, 70)),
            ("Cyclist", (1.7, 0.6, 1.8), (-3.0, 1.6, 18.0), 1.2, (80, 30, 110, 70))]
    plane = torch.tensor([0.0, -1.0, 0.0, 1.65])
    t = smoke_encode_targets(_labels(objs), P2, plane, (250, 90), classes=CLASSES, canvas=(256, 96),
                             max_objects=8, filters=None)
    assert t["heatmap"].shape == (3, 24, 64) and t["mask"].sum() == 3
    pad = np.array([3, 3])
    for m, (name, dims, loc, _ry, _) in enumerate(objs):
        c = CLASSES.index(name)
        assert t["cls"][m] == c
        h = dims[0]
        # the projected 3D centre by hand: P2 times (x, y - h/2, z, 1)
        X = np.array([loc[0], loc[1] - h / 2, loc[2], 1.0])
        p = P2.numpy() @ X
        uv_out = (p[:2] / p[2] + pad) / 4
        peak = np.floor(uv_out + 0.5).astype(int)
        assert tuple(t["center"][m]) == tuple(peak)
        assert t["heatmap"][c, peak[1], peak[0]] == 1.0  # the peak of its own class channel
        assert t["heatmap"][[k for k in range(3) if k != c], peak[1], peak[0]].max() < 1.0
        assert t["offset_3d"][m] == pytest.approx(uv_out - peak, abs=1e-5)
    # the radius of the car: the projected 3D box's extent in out px, the release's rule
    from monocd.geometry import Calibration, box_corners

    corners = box_corners(torch.tensor(objs[0][2], dtype=torch.float64), torch.tensor(objs[0][1], dtype=torch.float64),
                          torch.tensor(objs[0][3], dtype=torch.float64))
    uv, _ = Calibration(P2).project(corners)
    box = (np.concatenate([uv.numpy().min(0), uv.numpy().max(0)]) + np.tile(pad, 2)) / 4
    box[[0, 2]] = box[[0, 2]].clip(0, 63)
    box[[1, 3]] = box[[1, 3]].clip(0, 23)
    r = int(smoke_radius(np.array([box[3] - box[1]]), np.array([box[2] - box[0]]))[0])
    cx, cy = t["center"][0]
    row = t["heatmap"][0, cy]
    assert (row[cx - r:cx + r + 1] > 0).all() and row[cx + r + 1] == 0 and row[cx - r - 1] == 0


def test_regression_targets_by_hand_for_every_class():
    batch = small_scene()
    t = smoke_targets(batch, dim_mean=DIM_MEAN)
    for b, m in batch["mask"].nonzero().tolist():
        z = batch["depth"][b, m].item()
        assert t["depth"][b, m].item() == pytest.approx((z - 28.01) / 16.32, rel=1e-6)
        c = int(batch["cls"][b, m])
        for i in range(3):
            expect = math.log(batch["dims"][b, m, i].item() / DIM_MEAN[c, i].item())
            assert t["dims"][b, m, i].item() == pytest.approx(expect, abs=1e-6)
        a = batch["alpha"][b, m].item()
        assert t["ori"][b, m].tolist() == pytest.approx([math.sin(a), math.cos(a)], abs=1e-6)
    assert set(batch["cls"][batch["mask"]].tolist()) == {0, 1, 2}
    assert DEPTH_REF == (28.01, 16.32)


# ---------------------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------------------
def test_perfect_outputs_give_zero_corner_terms():
    batch = small_scene()
    got = smoke_losses(perfect_outputs(batch), batch, dim_mean=DIM_MEAN)
    assert tuple(got) == FOUR_GROUPS
    for name in FOUR_GROUPS[1:]:
        assert got[name].item() == pytest.approx(0.0, abs=1e-5), name
    assert got["hm_loss"].item() < 1e-3


@pytest.mark.parametrize(("b", "m"), [(0, 0), (0, 1), (0, 2)])  # a car, a pedestrian, a cyclist
def test_only_depth_wrong_gives_only_the_depth_term_by_hand(b, m):
    batch = small_scene()
    out = perfect_outputs(batch)
    x, y = batch["center"][b, m].tolist()
    out["depth"][b, 0, y, x] += 0.1  # delta_z: the depth moves by 0.1 * 16.32 m along the centre's viewing ray
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN)
    for name in ("offset_loss", "dim_loss", "ori_loss"):
        assert got[name].item() == pytest.approx(0.0, abs=1e-5), name
    # each corner moves by dz ((u - cx) / fx, (v - cy) / fy, 1): for X = (u (Z + tz) - cx Z - tx) / fx
    P = small_p2()
    fx, fy, cx, cy = P[0, 0].item(), P[1, 1].item(), P[0, 2].item(), P[1, 2].item()
    u = (x + batch["offset_3d"][b, m, 0].item()) * 4 - batch["pad"][b, 0].item()
    v = (y + batch["offset_3d"][b, m, 1].item()) * 4 - batch["pad"][b, 1].item()
    dz = 0.1 * 16.32
    per_corner = abs(dz) * (abs(u - cx) / fx + abs(v - cy) / fy + 1)
    M = batch["mask"].shape[1]
    assert got["depth_loss"].item() == pytest.approx(8 * per_corner / (10 * M), rel=1e-4)
    # the release's joint location group sees the same error
    joint = smoke_losses(out, batch, dim_mean=DIM_MEAN, joint_location=True)
    assert tuple(joint) == ("hm_loss", "loc_loss", "dim_loss", "ori_loss")
    assert joint["loc_loss"].item() == pytest.approx(got["depth_loss"].item(), rel=1e-5)


def test_only_height_wrong_gives_only_the_dimension_term_by_hand():
    batch = small_scene()
    out = perfect_outputs(batch)
    b, m = 0, 1  # the pedestrian
    x, y = batch["center"][b, m].tolist()
    h_new = 1.9
    out["dims"][b, 0, y, x] = _logit(torch.tensor(math.log(h_new / DIM_MEAN[1, 0].item()) + 0.5))
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN)
    for name in ("depth_loss", "offset_loss", "ori_loss"):
        assert got[name].item() == pytest.approx(0.0, abs=1e-5), name
    # the bottom centre stays: only the 4 top corners move, each by the height change in y
    dh = abs(h_new - batch["dims"][b, m, 0].item())
    assert got["dim_loss"].item() == pytest.approx(4 * dh / (10 * 8), rel=1e-4)


def test_only_orientation_wrong_gives_only_the_orientation_term_by_hand():
    batch = small_scene()
    out = perfect_outputs(batch)
    b, m = 0, 2  # the cyclist
    x, y = batch["center"][b, m].tolist()
    a = batch["alpha"][b, m].item() + 0.2
    out["ori"][b, :, y, x] = torch.tensor([math.sin(a), math.cos(a)])
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN)
    for name in ("depth_loss", "offset_loss", "dim_loss"):
        assert got[name].item() == pytest.approx(0.0, abs=1e-5), name
    # the footprint corners (+-l/2, +-w/2) rotate by 0.2 about the bottom centre: plain 2D rotations
    h, w, l = batch["dims"][b, m].tolist()
    ry = batch["ry"][b, m].item()
    total = 0.0
    for dx, dz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        pts = []
        for angle in (ry, ry + 0.2):  # R_y: (dx, dz) -> (c dx + s dz, -s dx + c dz)
            c, s = math.cos(angle), math.sin(angle)
            pts.append((c * dx + s * dz, -s * dx + c * dz))
        total += 2 * (abs(pts[0][0] - pts[1][0]) + abs(pts[0][1] - pts[1][1]))  # bottom and top corner
    assert got["ori_loss"].item() == pytest.approx(total / (10 * 8), rel=1e-4)


def test_heatmap_term_and_the_release_normalisation():
    batch = small_scene()
    out = random_outputs(batch, seed=3)
    w = SMOKELossWeights(hm=1.3, reg_divisor=5.0)
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN, host_weights=w)
    p = torch.sigmoid(out["heatmap"].double()).clamp(1e-4, 1 - 1e-4)
    t = batch["heatmap"].double()
    pos = t >= 1
    focal = torch.where(pos, (1 - p) ** 2 * torch.log(p), (1 - t) ** 4 * p ** 2 * torch.log(1 - p))
    assert got["hm_loss"].item() == pytest.approx(1.3 * -focal.sum().item() / int(pos.sum()), rel=1e-5)
    ref = smoke_losses(out, batch, dim_mean=DIM_MEAN)
    for name in FOUR_GROUPS[1:]:  # divided by reg_divisor * M: 5 instead of the release's 10
        assert got[name].item() == pytest.approx(2 * ref[name].item(), rel=1e-6)
    # M is the Batch's slot count, not the number of objects: padding the slots divides the terms
    wide = small_scene(max_objects=16)
    wide_loss = smoke_losses(random_outputs(wide, seed=3), wide, dim_mean=DIM_MEAN)
    assert wide_loss["depth_loss"].item() == pytest.approx(ref["depth_loss"].item() / 2, rel=1e-5)


def test_empty_batch_gives_finite_losses_and_gradients():
    empty = make_scene([[], []], **SMALL)
    out = with_branch_outputs(random_outputs(empty, seed=0))
    for v in out.values():
        v.requires_grad_(True)
    loss = smoke_losses(out, empty, dim_mean=DIM_MEAN, complementary=True, y_source="fixed")
    assert all(torch.isfinite(v) for v in loss.values())
    assert all(loss[k].item() == 0.0 for k in FOUR_GROUPS[1:]) and loss["hm_loss"].item() > 0
    sum(loss.values()).backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values())


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
def _match(det: dict, batch: dict, b: int) -> list[tuple[int, int]]:
    pairs = []
    for m in batch["mask"][b].nonzero()[:, 0].tolist():
        hit = (det["peak"][b] == batch["center"][b, m].float()).all(-1) & det["valid"][b]
        hit &= det["cls"][b] == batch["cls"][b, m]
        assert hit.sum() == 1
        pairs.append((int(hit.nonzero()[0, 0]), m))
    return pairs


def test_decode_of_perfect_outputs_gives_the_ground_truth_for_every_class():
    from monocd.geometry import Calibration, box_corners

    batch = small_scene()
    det = decode_smoke(perfect_outputs(batch), P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"],
                       dim_mean=DIM_MEAN, max_detections=10)
    assert int(det["valid"].sum()) == int(batch["mask"].sum())
    assert det["depths"].shape == (2, 10, 1) and det["keypoints"].shape == (2, 10, 0, 2)
    calib = Calibration(batch["P2"][:, None])
    for b in range(2):
        for k, m in _match(det, batch, b):
            assert torch.allclose(det["location"][b, k], batch["location"][b, m], atol=2e-3)
            assert torch.allclose(det["dims"][b, k], batch["dims"][b, m], atol=1e-4)
            assert math.cos(det["ry"][b, k] - batch["ry"][b, m]) == pytest.approx(1.0, abs=1e-8)
            assert det["score"][b, k].item() == det["heat"][b, k].item()  # SMOKE's score is the heat
            # the 2D box: the projected ground-truth 3D box, clipped to the 250 x 90 image
            uv, _ = calib[b:b + 1].unsqueeze(-1).project(box_corners(batch["location"][b:b + 1, m:m + 1],
                                                                     batch["dims"][b:b + 1, m:m + 1],
                                                                     batch["ry"][b:b + 1, m:m + 1]))
            lo, hi = uv[0, 0].amin(0), uv[0, 0].amax(0)
            expect = torch.cat((lo.clamp(min=0), torch.minimum(hi, torch.tensor([249.0, 89.0]))))
            assert torch.allclose(det["box2d"][b, k], expect, atol=1e-2)


def test_decode_of_hand_set_maps_gives_the_hand_computed_kitti_line():
    """One pedestrian peak with hand-set raw values: delta_z = 0 (z = 28.01 m), offset (0.25, -0.25), dims
    residual 0 (the class mean), (sin, cos) = (1, 0) (alpha = pi / 2); every number below by hand."""
    from monocd.data.kitti import parse_label_line
    from monocd.models.decode import result_lines

    Ho, Wo = 24, 64
    out = {"heatmap": torch.full((1, 3, Ho, Wo), -5.0), "depth": torch.zeros(1, 1, Ho, Wo),
           "offset_3d": torch.zeros(1, 2, Ho, Wo), "dims": torch.zeros(1, 3, Ho, Wo), "ori": torch.zeros(1, 2, Ho, Wo)}
    out["heatmap"][0, 1, 10, 20] = 3.0
    out["offset_3d"][0, :, 10, 20] = torch.tensor([0.25, -0.25])
    out["ori"][0, :, 10, 20] = torch.tensor([1.0, 0.0])
    P2 = small_p2()
    det = decode_smoke(out, P2=P2[None], pad=torch.tensor([[3, 3]]), image_size=torch.tensor([[250, 90]]),
                       dim_mean=DIM_MEAN)
    [line] = result_lines(det, 0, CLASSES)
    o = parse_label_line(line, require_score=True)
    fx, cx, tx = P2[0, 0].item(), P2[0, 2].item(), P2[0, 3].item()
    fy, cy, ty, tz = P2[1, 1].item(), P2[1, 2].item(), P2[1, 3].item(), P2[2, 3].item()
    u, v, z = 20.25 * 4 - 3, 9.75 * 4 - 3, 28.01  # the projected centre in image px, the depth
    x = (u * (z + tz) - cx * z - tx) / fx  # P2 inverted: u = (fx x + cx z + tx) / (z + tz)
    y = (v * (z + tz) - cy * z - ty) / fy
    h, w, l = DIM_MEAN[1].tolist()
    assert o.type == "Pedestrian"
    assert o.location == pytest.approx((x, y + h / 2, z), abs=0.006)  # the bottom centre, h / 2 below
    assert o.dims == pytest.approx((h, w, l), abs=0.006)
    assert o.alpha == pytest.approx(math.pi / 2, abs=0.006)
    assert o.ry == pytest.approx(math.pi / 2 + math.atan2(x, z), abs=0.006)
    assert o.score == pytest.approx(1 / (1 + math.exp(-3.0)), abs=1e-4)


def test_local_y_gives_back_the_direct_depth():
    """y_source='local': y is the host's own bottom centre at its own depth, so Eq. 14 at the 3D centre with
    that y returns the direct depth (one depth, no keypoints: no new information, as for MonoDLE)."""
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.3), seed=9)
    out["depth"] = out["depth"] - 1.0  # depths around 12 m: y stays inside y_range
    det = decode_smoke(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN,
                       complementary=True, y_source="local", score_threshold=0.0)
    assert torch.isnan(det["ground_plane"]).all()
    inside = (det["y_glo"] > -2.1) & (det["y_glo"] < 4.0)
    assert inside.sum() > 10
    assert torch.allclose(det["depths"][..., 1][inside], det["depths"][..., 0][inside], rtol=1e-4)
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN, complementary=True, y_source="local")
    on = smoke_losses(out, batch, dim_mean=DIM_MEAN, complementary=True, y_source="fixed")
    assert torch.isfinite(got["compensated_depth_loss"]) and got["compensated_depth_loss"] != on["compensated_depth_loss"]


def test_decode_gives_valid_kitti_lines_with_every_class_name():
    from monocd.data.kitti import parse_label_line
    from monocd.models.decode import result_lines

    batch = small_scene()
    det = decode_smoke(perfect_outputs(batch), P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"],
                       dim_mean=DIM_MEAN)
    objs = [parse_label_line(line, require_score=True) for line in result_lines(det, 0, CLASSES)]
    assert sorted(o.type for o in objs) == ["Car", "Cyclist", "Pedestrian"]
    for m in range(3):
        o = next(o for o in objs if o.type == CLASSES[int(batch["cls"][0, m])])
        assert o.location == pytest.approx(tuple(batch["location"][0, m].tolist()), abs=0.01)
        assert o.dims == pytest.approx(tuple(batch["dims"][0, m].tolist()), abs=0.006)
        assert 0 <= o.box2d[0] <= o.box2d[2] <= 249 and o.score > 0.99


def test_threshold_and_refused_switches():
    from monocd.errors import MonocdError

    batch = small_scene()
    out = perfect_outputs(batch, logit=0.5)  # heat sigmoid(0.5) = 0.62 at the peaks
    kw = dict(P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN)
    assert int(decode_smoke(out, score_threshold=0.6, **kw)["valid"].sum()) == 4
    assert int(decode_smoke(out, score_threshold=0.63, **kw)["valid"].sum()) == 0
    with pytest.raises(MonocdError, match="released_semantics"):
        decode_smoke(out, released_semantics=True, **kw)
    with pytest.raises(MonocdError, match="comp_form"):
        decode_smoke(with_branch_outputs(out), complementary=True, comp_form="z_glo", **kw)
    with pytest.raises(MonocdError, match="y_glo_doubled_center"):
        smoke_losses(with_branch_outputs(out), batch, dim_mean=DIM_MEAN, complementary=True,
                     y_glo_doubled_center=True)


# ---------------------------------------------------------------------------------------------------------
# the host in the network, and the complementary branch
# ---------------------------------------------------------------------------------------------------------
def tiny_net(complementary: bool, seed: int = 0):
    from monocd.models.detector import MonoCD

    torch.manual_seed(seed)
    return MonoCD(host="smoke", complementary=complementary, backbone="resnet18", neck="plain", head_conv=8,
                  num_classes=3)


def test_network_outputs_and_the_host_contract():
    from monocd.models.hosts import HOSTS, Host, SMOKEHost

    assert HOSTS["smoke"] is SMOKEHost
    on, off = tiny_net(True).eval(), tiny_net(False).eval()
    assert isinstance(on.host, Host) and on.host.name == "smoke" and SMOKEHost.num_comp_depths == 1
    x = torch.randn(2, 3, 96, 256)
    with torch.no_grad():
        out_on, out_off = on(x), off(x)
    heads = {"heatmap": 3, "depth": 1, "offset_3d": 2, "dims": 3, "ori": 2}
    assert {k: v.shape[1] for k, v in out_off.items()} == heads
    assert {k: v.shape[1] for k, v in out_on.items()} == {**heads, "depth_log_sigma": 1, "horizon": 1,
                                                          "comp_log_sigma": 1}
    assert all(v.shape[2:] == (24, 64) for v in out_on.values())
    # the branch adds the complementary module and the direct depth's sigma; SMOKE's own outputs stay
    result = on.load_state_dict(off.state_dict(), strict=False)
    assert not result.unexpected_keys and result.missing_keys
    assert all(k.startswith(("heads.complementary.", "heads.outputs.depth_log_sigma.")) for k in result.missing_keys)
    with torch.no_grad():
        again = on(x)
    for k in heads:
        assert torch.equal(again[k], out_off[k]), k


def test_complementary_on_off_changes_only_what_it_should():
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=4, scale=0.5))
    kw = dict(dim_mean=DIM_MEAN, y_source="fixed")
    off = smoke_losses(out, batch, complementary=False, **kw)
    on = smoke_losses(out, batch, complementary=True, **kw)
    assert tuple(off) == FOUR_GROUPS
    assert tuple(on) == FOUR_GROUPS + ("direct_sigma_loss", "compensated_depth_loss", "horizon_hm_loss")
    for name in FOUR_GROUPS:
        assert torch.equal(on[name], off[name]), name
    dk = dict(P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN, y_source="fixed")
    d_off = decode_smoke(out, complementary=False, score_threshold=0.0, **dk)
    d_on = decode_smoke(out, complementary=True, score_threshold=0.0, **dk)
    for key in ("valid", "cls", "score", "heat", "dims", "alpha", "peak", "y_glo", "keypoints"):
        assert torch.equal(d_on[key], d_off[key]), key
    assert d_off["depths"].shape[-1] == 1 and d_on["depths"].shape[-1] == 2
    assert torch.equal(d_on["depths"][..., 0], d_off["depth"])
    assert not torch.allclose(d_on["depth"], d_off["depth"])


def test_direct_sigma_and_complementary_terms_by_hand():
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.5), seed=9)
    weights = ComplementaryWeights(compensated_depth=0.3, horizon_hm=0.7)
    got = smoke_losses(out, batch, dim_mean=DIM_MEAN, complementary=True, y_source="fixed", comp_weights=weights,
                       host_weights=SMOKELossWeights(direct_sigma=0.5))
    P = batch["P2"][0]
    fy, cy, ty, tz = P[1, 1].item(), P[1, 2].item(), P[1, 3].item(), P[2, 3].item()
    sig, comp, n = 0.0, 0.0, 0
    for b, m in batch["mask"].nonzero().tolist():
        x, y = batch["center"][b, m].tolist()
        z_gt = batch["depth"][b, m].item()
        z = 28.01 + 16.32 * out["depth"][b, 0, y, x].item()
        u = out["depth_log_sigma"][b, 0, y, x].item()
        sig += abs(z - z_gt) * math.exp(-u) + u
        c = int(batch["cls"][b, m])
        H = DIM_MEAN[c, 0].item() * math.exp(1 / (1 + math.exp(-out["dims"][b, 0, y, x].item())) - 0.5)
        v = (y + out["offset_3d"][b, 1, y, x].item()) * 4 - batch["pad"][b, 1].item()  # 3D-centre row, img px
        zc = min(max((fy * (1.65 - H / 2) + ty - v * tz) / (v - cy), 0.1), 100.0)  # Eq. 14, flat road
        uc = out["comp_log_sigma"][b, 0, y, x].item()
        comp += abs(zc - z_gt) * math.exp(-uc) + uc
        n += 1
    assert got["direct_sigma_loss"].item() == pytest.approx(0.5 * sig / n, rel=1e-5)
    assert got["compensated_depth_loss"].item() == pytest.approx(0.3 * comp / n, rel=1e-5)


def test_direct_sigma_loss_does_not_train_the_direct_depth():
    batch = small_scene()
    out = with_branch_outputs(random_outputs(batch, seed=8, scale=0.5), seed=9)
    for key in ("depth", "depth_log_sigma"):
        out[key].requires_grad_(True)
    smoke_losses(out, batch, dim_mean=DIM_MEAN, complementary=True, y_source="fixed")["direct_sigma_loss"].backward()
    assert out["depth"].grad is None or not out["depth"].grad.any()
    assert out["depth_log_sigma"].grad.abs().sum() > 0


def test_merge_by_hand():
    batch = small_scene()
    out = with_branch_outputs(perfect_outputs(batch), seed=3)
    det = decode_smoke(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN,
                       complementary=True, y_source="fixed")
    for b in range(2):
        for k, m in _match(det, batch, b):
            x, y = batch["center"][b, m].tolist()
            z_d, z_c = det["depths"][b, k].tolist()
            assert z_d == pytest.approx(batch["depth"][b, m].item(), rel=1e-5)
            s_d, s_c = math.exp(out["depth_log_sigma"][b, 0, y, x].item()), math.exp(out["comp_log_sigma"][b, 0, y, x].item())
            assert det["sigmas"][b, k].tolist() == pytest.approx([s_d, s_c], rel=1e-5)
            assert det["depth"][b, k].item() == pytest.approx((z_d / s_d + z_c / s_c) / (1 / s_d + 1 / s_c), rel=1e-5)


@pytest.mark.parametrize("complementary", [False, True])
def test_a_few_training_steps_lower_the_loss(complementary):
    batch = small_scene()
    net = tiny_net(complementary, seed=1).train()
    image = torch.randn(2, 3, 96, 256, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    history = []
    for _ in range(8):
        losses = net.host.losses(net(image), batch, LossOptions(dim_mean=DIM_MEAN, complementary=complementary))
        total = sum(losses.values())
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(total.item())
    assert sum(history[-2:]) < 0.9 * sum(history[:2])


def test_train_and_eval_commands_run_end_to_end(tmp_path):
    """``monocd train configs/tiny_cpu.yaml --set model.host=smoke`` for 2 iterations, then ``monocd eval``."""
    from monocd.cli import main
    from monocd.data.kitti import read_label
    from monocd.data.synthetic import generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, frames=6, seed=2, size=(256, 96), val_fraction=0.34)
    common = ["--set", "model.host=smoke", "--set", f"data.root={root}", "--set", "data.synthetic=false",
              "--set", "data.classes=[Car,Pedestrian,Cyclist]"]
    assert main(["train", "configs/tiny_cpu.yaml", *common, "--out", str(tmp_path / "run"), "--stop-at", "2"]) == 0
    out = tmp_path / "results"
    assert main(["eval", "configs/tiny_cpu.yaml", "--ckpt", str(tmp_path / "run" / "last.pth"), *common,
                 "--set", "decode.score_threshold=0", "--set", "eval.sampling=recall", "--out", str(out)]) == 0
    files = sorted(out.glob("*.txt"))
    assert [f.stem for f in files] == sorted((root / "ImageSets" / "val.txt").read_text().split())
    objs = [o for f in files for o in read_label(f, require_score=True)]
    assert objs and all(o.type in CLASSES and o.dims[0] > 0 for o in objs)


def test_configs_load_with_the_release_recipe():
    from monocd.engine.config import load_config

    plain = load_config("configs/smoke_kitti.yaml")
    cd = load_config("configs/smoke_cd_kitti.yaml")
    assert plain.model.host == cd.model.host == "smoke"
    assert not plain.model.complementary and cd.model.complementary
    assert plain.solver.lr == 2.5e-4 and plain.solver.batch_size == 32 and plain.solver.weight_decay == 0.0
    assert plain.decode.score_threshold == 0.25 and not plain.data.filters.consider_outside


# ---------------------------------------------------------------------------------------------------------
# surviving mutants of run 28: the regression targets' offset / corners and the host objects by hand
# ---------------------------------------------------------------------------------------------------------
def test_regression_targets_offset_and_corners_in_float32_whatever_the_batch_dtype():
    batch = small_scene()
    as64 = {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in batch.items()}
    for b in (batch, as64):
        t = smoke_targets(b, dim_mean=DIM_MEAN)
        for key in ("depth", "offset_3d", "dims", "ori", "corners"):
            assert t[key].dtype == torch.float32, key
        m = batch["mask"]
        torch.testing.assert_close(t["offset_3d"][m], batch["offset_3d"][m].float())
        # the ground-truth box: bottom centre (x, y, z), (h, w, l), ry -> 8 corners, by hand
        for bi, mi in m.nonzero().tolist():
            x, y, z = batch["location"][bi, mi].tolist()
            h, w, length = batch["dims"][bi, mi].tolist()
            ry = float(batch["ry"][bi, mi])
            got = t["corners"][bi, mi].double()  # [8, 3]
            c, s = math.cos(ry), math.sin(ry)
            for corner in got.tolist():  # each corner is at +-l/2, +-w/2 in the box frame and at y or y - h
                dx, dz = corner[0] - x, corner[2] - z
                along, across = c * dx - s * dz, s * dx + c * dz  # rotate back by -ry about the camera y axis
                assert abs(abs(along) - length / 2) < 1e-4 and abs(abs(across) - w / 2) < 1e-4
                assert min(abs(corner[1] - y), abs(corner[1] - (y - h))) < 1e-4
            assert float(got[:, 1].max() - got[:, 1].min()) == pytest.approx(h, abs=1e-4)


def test_host_objects_by_hand():
    batch = small_scene()
    out = random_outputs(batch, seed=3, scale=0.5)
    Ho, Wo = out["heatmap"].shape[-2:]
    index = torch.tensor([[5 * Wo + 7, 12 * Wo + 30], [3 * Wo + 50, 20 * Wo + 2]])  # [B, N] flat out px
    classes = torch.tensor([[0, 1], [2, 0]])
    opts = DecodeOptions(dim_mean=DIM_MEAN, depth_range=(0.1, 100.0), down_ratio=4)
    obj = SMOKEHost.host_objects(out, index=index, classes=classes, pad=batch["pad"], P2=batch["P2"],
                                 image_size=batch["image_size"], options=opts)
    for b in range(2):
        for n in range(2):
            y, x = divmod(int(index[b, n]), Wo)
            raw = {k: out[k][b, :, y, x] for k in ("depth", "offset_3d", "dims")}
            z = min(max(28.01 + float(raw["depth"][0]) * 16.32, 0.1), 100.0)
            h = float(DIM_MEAN[classes[b, n], 0]) * math.exp(1 / (1 + math.exp(-float(raw["dims"][0]))) - 0.5)
            v = (y + float(raw["offset_3d"][1])) * 4 - float(batch["pad"][b, 1])
            assert float(obj.depths[b, n, 0]) == pytest.approx(z, rel=1e-5)
            assert float(obj.height[b, n]) == pytest.approx(h, rel=1e-5)
            assert obj.seg_v[b, n, 0].tolist() == pytest.approx([v, v], rel=1e-5)
    # a float64 calibration / pad leave the objects in the outputs' float32
    obj64 = SMOKEHost.host_objects(out, index=index, classes=classes, pad=batch["pad"].double(),
                                   P2=batch["P2"].double(), image_size=batch["image_size"], options=opts)
    for name in ("depths", "height", "seg_v", "ground_uv"):
        assert getattr(obj64, name).dtype == torch.float32, name
        torch.testing.assert_close(getattr(obj64, name), getattr(obj, name), msg=name)


def _radius_by_hand(t: dict, P2: torch.Tensor, pad: tuple[int, int], dr: int, out_size: tuple[int, int],
                    m: int) -> int:
    """The release's radius of slot ``m``: the projected 3D box's extent + pad, / down ratio, clipped to the map."""
    from monocd.geometry import Calibration, box_corners

    corners = box_corners(*(torch.as_tensor(np.asarray(t[k][m]), dtype=torch.float64) for k in ("location", "dims", "ry")))
    uv = Calibration(P2.double()).project(corners)[0].numpy()  # [8, 2] img px
    box = (np.concatenate([uv.min(0), uv.max(0)]) + np.tile(pad, 2)) / dr
    box[[0, 2]] = box[[0, 2]].clip(0, out_size[0] - 1)
    box[[1, 3]] = box[[1, 3]].clip(0, out_size[1] - 1)
    return max(0, int(smoke_radius(np.array([box[3] - box[1]]), np.array([box[2] - box[0]]))[0]))


def _assert_peak_support(heat: np.ndarray, cx: int, cy: int, r: int) -> None:
    """The Gaussian of radius ``r`` at (cx, cy) covers exactly columns cx - r .. cx + r of its row (in the map)."""
    row = heat[cy]
    lo, hi = max(cx - r, 0), min(cx + r, row.shape[0] - 1)
    assert (row[lo:hi + 1] > 0).all() and row[cx] == 1.0
    if cx - r - 1 >= 0:
        assert row[cx - r - 1] == 0
    if cx + r + 1 < row.shape[0]:
        assert row[cx + r + 1] == 0


@pytest.mark.parametrize("down_ratio", [4, 2])
def test_heatmap_radius_uses_the_box_clipped_to_the_map_of_the_given_canvas(down_ratio):
    # near boxes cut by the left image edge, the right one and the bottom: each box is clipped to the output
    # map before the radius (the clip shrinks the radii at down ratio 2 from 3, 4, 6 to 2, 2, 3)
    P2 = small_p2().double()
    objs = [("Car", (1.6, 1.8, 4.5), (-3.5, 1.6, 6.0), 0.3, (0, 30, 60, 89)),  # one box size in 3 channels
            ("Pedestrian", (1.6, 1.8, 4.5), (4.0, 1.6, 6.0), -2.0, (200, 30, 249, 89)),
            ("Cyclist", (1.6, 1.8, 4.5), (0.3, 1.6, 4.5), 1.2, (100, 30, 150, 89))]
    plane = torch.tensor([0.0, -1.0, 0.0, 1.65])
    t = smoke_encode_targets(_labels(objs), P2, plane, (250, 90), classes=CLASSES, canvas=(256, 96),
                             down_ratio=down_ratio, max_objects=8, filters=None)
    out_size = (256 // down_ratio, 96 // down_ratio)
    assert t["heatmap"].shape == (3, out_size[1], out_size[0]) and t["mask"].sum() == 3
    radii = []
    for m in range(3):
        r = _radius_by_hand(t, P2, (3, 3), down_ratio, out_size, m)
        cx, cy = (int(c) for c in t["center"][m])
        _assert_peak_support(t["heatmap"][t["cls"][m]], cx, cy, r)
        radii.append(r)
    assert min(radii) >= 1


def test_heatmap_radius_on_the_default_kitti_canvas():
    # no canvas / down ratio given: a 1242 x 375 image on the default 1280 x 384 canvas at down ratio 4
    objs = [("Car", (1.5, 1.6, 3.9), (-1.0, 1.6, 7.0), 0.3, (400, 150, 700, 374)),
            ("Pedestrian", (1.8, 0.7, 0.9), (3.0, 1.6, 6.0), -2.0, (800, 100, 900, 374))]
    plane = torch.tensor([0.0, -1.0, 0.0, 1.65])
    t = smoke_encode_targets(_labels(objs), KITTI_P2.double(), plane, (1242, 375), classes=CLASSES, max_objects=8,
                             filters=None)
    assert t["heatmap"].shape == (3, 96, 320) and t["mask"].sum() == 2
    for m in range(2):
        r = _radius_by_hand(t, KITTI_P2, (19, 4), 4, (320, 96), m)
        assert r >= 1
        cx, cy = (int(c) for c in t["center"][m])
        _assert_peak_support(t["heatmap"][t["cls"][m]], cx, cy, r)


def test_radius_of_tiny_boxes_and_of_another_overlap_by_hand():
    # the second root (b2 - sqrt(b2^2 - 16 c2)) / 8 with b2 = 2 (h + w), c2 = (1 - o) h w is the smallest;
    # tiny boxes keep b2^2 - 16 c2 under 1 (h = w = 0.2: 0.64 - 0.192), so a floor of 1 there would show
    r = smoke_radius(np.array([0.2, 0.5]), np.array([0.2, 0.5]))
    assert r[0] == pytest.approx((0.8 - math.sqrt(0.64 - 16 * 0.3 * 0.04)) / 8, rel=1e-9)
    assert r[1] == pytest.approx((2.0 - math.sqrt(4.0 - 16 * 0.3 * 0.25)) / 8, rel=1e-9)
    # min_overlap 0.1, h = w = 10: (40 - sqrt(1600 - 16 * 0.9 * 100)) / 8; the third root (a3 = 4 o) is larger
    r = smoke_radius(np.array([10.0]), np.array([10.0]), min_overlap=0.1)
    assert r[0] == pytest.approx((40 - math.sqrt(1600 - 1440)) / 8, rel=1e-9)
    b3, c3 = -0.2 * 20, -0.9 * 100
    assert (b3 + math.sqrt(b3 ** 2 - 4 * 0.4 * c3)) / 0.8 > r[0]
    # min_overlap 0.01, h = w = 10: (40 - sqrt(1600 - 16 * 0.99 * 100)) / 8 = (40 - 4) / 8
    assert smoke_radius(np.array([10.0]), np.array([10.0]), min_overlap=0.01)[0] == pytest.approx(4.5, rel=1e-9)


def test_disentangled_corners_default_to_the_four_groups():
    from monocd.geometry import Calibration
    from monocd.models.hosts.smoke import disentangled_corners

    gt = {"depth": torch.tensor([[12.0]]), "offset": torch.tensor([[[0.25, -0.25]]]),
          "dims": torch.tensor([[[1.5, 1.6, 3.9]]]), "alpha": torch.tensor([[0.3]]),
          "location": torch.tensor([[[1.0, 1.6, 12.0]]]), "ry": torch.tensor([[0.38]])}
    pred = {"depth": torch.tensor([[14.0]]), "offset": torch.tensor([[[0.0, 0.5]]]),
            "dims": torch.tensor([[[1.7, 1.6, 4.1]]]), "alpha": torch.tensor([[-0.2]])}
    kw = dict(center=torch.tensor([[[40, 12]]]), pad=torch.tensor([[[3.0, 3.0]]]),
              calib=Calibration(small_p2()[None, None]), down_ratio=4)
    four = disentangled_corners(pred, gt, **kw)
    assert set(four) == {"depth", "offset", "dim", "ori"}
    joint = disentangled_corners(pred, gt, joint_location=True, **kw)
    assert set(joint) == {"loc", "dim", "ori"}
    torch.testing.assert_close(joint["dim"], four["dim"])


def test_training_ground_uv_is_the_bottom_keypoint_at_the_losses_down_ratio():
    from monocd.models.hosts.base import LossContext

    batch = small_scene()
    out = random_outputs(batch, seed=5)
    Wo = out["heatmap"].shape[-1]
    index = batch["center"][..., 1].long() * Wo + batch["center"][..., 0].long()
    for dr in (4, 2):
        ctx = LossContext(outputs=out, batch=batch, options=LossOptions(dim_mean=DIM_MEAN, down_ratio=dr), targets={},
                          index=index, mask=batch["mask"].bool())
        got = SMOKEHost.target_objects(ctx).ground_uv  # [B, M, 2] img px
        kp8 = batch["keypoints"][..., 8, :].float()
        want = (batch["center"].float() + kp8) * dr - batch["pad"].float()[:, None, :]
        m = batch["mask"].bool()
        torch.testing.assert_close(got[m], want[m])


def test_group_norm_groups_for_widths_that_do_not_divide_by_32():
    # 32 | c: 32 groups (1056 = 32 * 33 too); else 16 when 16 | c, else gcd(c, 32): 272 = 17 * 16 -> 16, 34 -> 2, 24 -> 8
    assert [group_norm(c).num_groups for c in (64, 1056, 272, 34, 24, 48)] == [32, 32, 16, 2, 8, 16]


def test_class_means_clamp_the_class_ids_to_the_table():
    from monocd.models.hosts.smoke import class_means, decode_smoke_dims

    got = class_means(torch.tensor([-1, 0, 1, 2, 5]), DIM_MEAN)  # [5, 3]
    torch.testing.assert_close(got, DIM_MEAN[[0, 0, 1, 2, 2]])
    torch.testing.assert_close(class_means(torch.tensor([0, 1, 4]), DIM_MEAN[:1]), DIM_MEAN[[0, 0, 0]])
    torch.testing.assert_close(class_means(torch.tensor([0, 3]), DIM_MEAN[:2]), DIM_MEAN[[0, 1]])
    # the dimensions come in the raw channels' dtype (float16 under mixed precision), the means cast to it
    raw = torch.zeros(2, 3, dtype=torch.float16)
    dims = decode_smoke_dims(raw, torch.tensor([0, 1]), DIM_MEAN)
    assert dims.dtype == torch.float16
    torch.testing.assert_close(dims.float(), DIM_MEAN[:2].half().float(), rtol=1e-3, atol=1e-3)


def test_host_constructor_defaults_options_and_refusals():
    from monocd.errors import MonocdError
    from monocd.models.complementary import ComplementaryBranch

    host = SMOKEHost()  # 64 neck channels, Car only, head width 256 (the release's)
    assert host.stems["heatmap"][0].in_channels == 64 and host.stems["heatmap"][0].out_channels == 256
    assert host.outputs["heatmap"].out_channels == 1
    small = SMOKEHost(in_channels=6, head_conv=8)
    assert small.stems["regression"][0].out_channels == 8 and small.outputs["regression"].in_channels == 8
    with pytest.raises(MonocdError, match="the smoke host has no option bogus"):
        SMOKEHost(in_channels=6, head_conv=8, options={"bogus": True})
    with pytest.raises(MonocdError, match="the smoke host carries 1 complementary depths"):
        SMOKEHost(in_channels=6, head_conv=8, complementary=ComplementaryBranch(6, 8, own_stems=True, num_depths=3))


def test_head_defaults_and_the_stems_relu():
    head = SMOKEHead()  # the release's head on the 64-channel neck: 3 classes, width 256
    assert head.stems["heatmap"][0].in_channels == 64 and head.stems["heatmap"][0].out_channels == 256
    assert head.outputs["heatmap"].out_channels == 3 and head.outputs["regression"].in_channels == 256
    torch.manual_seed(0)
    small = SMOKEHead(6, num_classes=2, head_conv=16)
    x = torch.randn(1, 6, 5, 7)
    with torch.no_grad():
        pre = small.stems["regression"][1](small.stems["regression"][0](x))  # conv + GroupNorm
        post = small.stems["regression"](x)
    assert float(pre.min()) < 0 and torch.equal(post, pre.clamp(min=0))  # "3x3 conv + GroupNorm + ReLU"


def test_decode_records_stay_float32_under_a_float64_default_dtype():
    """SMOKE has no keypoints: the empty ``[B, K, 0, 2]`` tensor takes the peaks' float32, not the default dtype,
    like every other decoded float field."""
    batch = small_scene()
    out = perfect_outputs(batch)
    kw = dict(P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN, max_detections=10)
    ref = decode_smoke(out, **kw)
    old = torch.get_default_dtype()
    try:
        torch.set_default_dtype(torch.float64)
        d64 = decode_smoke(out, **kw)
    finally:
        torch.set_default_dtype(old)
    for name, v in ref.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            assert d64[name].dtype == v.dtype == torch.float32, name
    assert d64["keypoints"].shape == (2, 10, 0, 2)


def test_heatmap_radius_of_boxes_cut_by_every_image_edge_over_a_sweep_of_positions():
    """Cars cut by the left, right, top and bottom edges, one per frame, at a sweep of positions and depths (so
    that some clipped extents sit near a radius step): every peak's support is the radius of the projected box
    plus the pad, / down ratio, clipped to 0 .. W - 1 / 0 .. H - 1 of the map, computed by hand."""
    P2 = small_p2().double()
    plane = torch.tensor([0.0, -1.0, 0.0, 1.65])
    out_size, pad = (128, 48), (3, 3)  # 250 x 90 on the 256 x 96 canvas at down ratio 2
    seen = set()
    sides = [(x, 1.6) for x in (-3.8, -3.5, -3.2, -2.9, -2.6, 2.8, 3.1, 3.4, 3.7, 4.0)]  # left / right cuts
    for z in (4.0, 4.5, 5.0, 5.5, 6.5, 8.0):
        for x, y in sides + [(0.2, 2.6), (0.5, 3.1), (-0.4, -0.4), (0.1, -0.1), (0.0, 1.6)]:
            objs = [("Car", (1.6, 1.8, 4.5), (x, y, z), 0.4, (0, 0, 249, 89))]
            t = smoke_encode_targets(_labels(objs), P2, plane, (250, 90), classes=CLASSES, canvas=(256, 96),
                                     down_ratio=2, max_objects=8, filters=None)
            if t["mask"].sum() == 0:  # centre off the map: no slot
                continue
            r = _radius_by_hand(t, P2, pad, 2, out_size, 0)
            cx, cy = (int(c) for c in t["center"][0])
            _assert_peak_support(t["heatmap"][t["cls"][0]], cx, cy, r)
            seen.add(r)
    assert len(seen) >= 3, seen  # the sweep spans several radii
