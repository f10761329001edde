"""Every loss term of ``compute_losses`` against a hand computation (spec §5, DESIGN §3).

The reference below is written out independently in float64 numpy, object by object, from the formulas
of spec §5 and the docstrings of :mod:`monocd.models.losses` (it calls nothing of ``monocd``): a tiny batch
with known raw outputs and targets, one plain object, one truncated object with invalid depth groups and
one empty slot. A changed weight, sign or term of any loss moves its value well past the tolerance.
The sections after the value tests pin the inputs ``compute_losses`` and ``training_y_glo`` accept (dtypes,
integer flags, the reducer) and every range and switch reaching each branch, against the same reference.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch
from torch import Tensor

from monocd.models.losses import LOSS_NAMES, LossWeights, compute_losses, training_y_glo
from tests.models.helpers import DIM_MEAN, encoded_scene, targets_to_outputs, unproject_by_hand

# the weights of spec §5's table, written out (not read from LossWeights)
W = {"hm_loss": 1.0, "bbox_loss": 1.0, "depth_loss": 1.0, "offset_loss": 0.5, "orien_loss": 1.0,
     "dims_loss": 1.0, "corner_loss": 0.2, "keypoint_loss": 1.0, "keypoint_depth_loss": 0.2,
     "trunc_offset_loss": 0.1, "weighted_avg_depth_loss": 0.2, "compensated_depth_loss": 0.1,
     "horizon_hm_loss": 1.0}
DOWN = 4
ZMIN, ZMAX = 0.1, 100.0
UMIN, UMAX = -10.0, 10.0
YMIN, YMAX = -2.14, 4.09
BIN_CENTRES = (0.0, math.pi / 2, math.pi, -math.pi / 2)
GROUPS = (((8, 9),), ((0, 4), (2, 6)), ((1, 5), (3, 7)))
CORNERS = ((1, 0, 1), (1, 0, -1), (-1, 0, -1), (-1, 0, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1), (-1, -1, 1))


# ------------------------------------------------------------------------------------------------------------
# the hand computation
# ------------------------------------------------------------------------------------------------------------
def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def focal(logits, target):
    p = np.clip(sigmoid(logits), 1e-4, 1 - 1e-4)
    pos = target == 1.0
    s = -(((1 - p) ** 2 * np.log(p))[pos].sum() + ((1 - target) ** 4 * p ** 2 * np.log(1 - p))[~pos].sum())
    return s / max(1, int(pos.sum()))


def giou_loss(raw, tgt):
    pl, pt, pr, pb = np.maximum(raw, 0.0)
    tl, tt, tr, tb = tgt
    # boxes around the shared point (0, 0): [-l, -t] .. [r, b]
    iw = min(pr, tr) - max(-pl, -tl)
    ih = min(pb, tb) - max(-pt, -tt)
    inter = iw * ih
    union = (pl + pr) * (pt + pb) + (tl + tr) * (tt + tb) - inter
    iou = (inter + 1) / (union + 1)
    enclose = (max(pr, tr) - min(-pl, -tl)) * (max(pb, tb) - min(-pt, -tt)) + 1e-7
    return 1 - (iou - (enclose - union) / enclose) + np.maximum(-raw, 0.0).sum()


def ray_plane_y(P, plane, u, v):
    # P[:, :3] X + P[:, 3] = w (u, v, 1) and n . X + d = 0, solved for (X, w)
    A = np.zeros((4, 4))
    A[:3, :3] = P[:, :3]
    A[:3, 3] = -np.array([u, v, 1.0])
    A[3, :3] = plane[:3]
    rhs = np.concatenate([-P[:, 3], [-plane[3]]])
    return np.linalg.solve(A, rhs)[1]


def corners(loc, dims, ry):
    h, w, l = dims
    c, s = math.cos(ry), math.sin(ry)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    local = np.array([[sx * l / 2, sy * h, sz * w / 2] for sx, sy, sz in CORNERS])
    return local @ R.T + loc


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def clamp_depth(z):
    return ZMAX if not np.isfinite(z) else min(max(z, ZMIN), ZMAX)


def reference_losses(outputs, batch, dim_mean, *, complementary=True):
    """All terms by spec §5, one object at a time (float64)."""
    o = {k: v.detach().double().numpy() for k, v in outputs.items()}
    g = {k: (v.double().numpy() if v.dtype.is_floating_point else v.numpy())
         for k, v in batch.items() if isinstance(v, torch.Tensor)}
    dim_mean = dim_mean.double().numpy()
    objs = [(b, m) for b, m in zip(*np.nonzero(g["mask"]))]
    n = len(objs)
    acc = {k: 0.0 for k in ("bbox", "n_bbox", "depth", "off", "n_off", "trunc", "n_trunc", "cls", "reg", "n_reg",
                            "dims", "kp", "n_kp", "soft", "corner")}
    unc = {"key": [0.0, 0, 0.0, 0], "comp": [0.0, 0, 0.0, 0]}  # valid sum, count, invalid sum, count

    for b, m in objs:
        cx, cy = (int(c) for c in g["center"][b, m])

        def at(key, cx=cx, cy=cy, b=b):
            return o[key][b, :, cy, cx]

        P, pad = g["P2"][b], g["pad"][b]
        fy, cyy, ty, tz = P[1, 1], P[1, 2], P[1, 3], P[2, 3]
        if g["box2d_valid"][b, m]:
            acc["bbox"] += giou_loss(at("box2d"), g["box2d_ltrb"][b, m])
            acc["n_bbox"] += 1
        z_gt = g["depth"][b, m]
        z_dir = clamp_depth(math.exp(-at("depth")[0]))
        u_dir = np.clip(at("depth_log_sigma")[0], UMIN, UMAX)
        acc["depth"] += abs(z_dir - z_gt) * math.exp(-u_dir) + u_dir
        e = np.abs(at("offset_3d") - g["offset_3d"][b, m]).sum()
        if g["trunc"][b, m]:
            acc["trunc"] += math.log(1 + e)
            acc["n_trunc"] += 1
        else:
            acc["off"] += e
            acc["n_off"] += 1
        logits, pairs = at("ori_cls").reshape(4, 2), at("ori_offset").reshape(4, 2)
        for i in range(4):
            t = int(g["ori_bin"][b, m, i])
            acc["cls"] += (math.log(np.exp(logits[i]).sum()) - logits[i, t]) / 4
            if t:
                s_, c_ = pairs[i] / np.linalg.norm(pairs[i])
                off_t = g["ori_offset"][b, m, i]
                acc["reg"] += abs(s_ - math.sin(off_t)) + abs(c_ - math.cos(off_t))
                acc["n_reg"] += 1
        dims = np.exp(at("dims")) * dim_mean[int(g["cls"][b, m])]
        acc["dims"] += np.abs(dims - g["dims"][b, m]).sum()
        kp = at("keypoints").reshape(10, 2)
        vis = g["keypoint_vis"][b, m]
        acc["kp"] += np.abs(kp - g["keypoints"][b, m])[vis].sum()
        acc["n_kp"] += int(vis.sum())

        H = dims[0]
        v = (cy + kp[:, 1]) * DOWN - pad[1]  # image rows of the 10 predicted keypoints
        z_key = [clamp_depth(np.mean([fy * H / (v[bt] - v[tp]) - tz for bt, tp in grp])) for grp in GROUPS]
        depths, log_sig = [z_dir] + z_key, [u_dir] + list(np.clip(at("keypoint_log_sigma"), UMIN, UMAX))
        branches = [("key", z_key, log_sig[1:4])]
        if complementary:
            bottom = (g["center"][b, m] + g["keypoints"][b, m, 8]) * DOWN - pad  # GT bottom centre, img px
            y_gnd = min(max(ray_plane_y(P, g["ground_plane"][b], *bottom), YMIN), YMAX)
            z_comp = []
            for grp in GROUPS:
                zs = []
                for bt, tp in grp:
                    vm = (v[bt] + v[tp]) / 2
                    zs.append((fy * (y_gnd - H / 2) + ty - vm * tz) / (vm - cyy))
                z_comp.append(clamp_depth(np.mean(zs)))
            u_comp = list(np.clip(at("comp_log_sigma"), UMIN, UMAX))
            branches.append(("comp", z_comp, u_comp))
            depths += z_comp
            log_sig += u_comp
        for name, zs, us in branches:
            for j in range(3):
                err = abs(zs[j] - z_gt) * math.exp(-us[j])
                if g["depth_valid"][b, m, j]:
                    unc[name][0] += err + us[j]
                    unc[name][1] += 1
                else:  # no +log sigma for invalid groups
                    unc[name][2] += err
                    unc[name][3] += 1
        inv = [math.exp(-u) for u in log_sig]
        z_soft = sum(w * z for w, z in zip(inv, depths)) / sum(inv)
        acc["soft"] += abs(z_soft - z_gt)

        uv = (np.array([cx, cy]) + at("offset_3d")) * DOWN - pad
        centre = unproject_by_hand(P, uv[0], uv[1], z_soft)
        k = int(np.argmax(logits[:, 1] - logits[:, 0]))
        alpha = wrap(math.atan2(pairs[k, 0], pairs[k, 1]) + BIN_CENTRES[k])
        ry = wrap(alpha + math.atan2(centre[0], centre[2]))
        pred = corners(centre + np.array([0.0, H / 2, 0.0]), dims, ry)
        true = corners(g["location"][b, m], g["dims"][b, m], g["ry"][b, m])
        acc["corner"] += np.abs(pred - true).sum(-1).mean()

    def mean(s, c):
        return s / max(1, c)

    ref = {
        "hm_loss": focal(o["heatmap"], g["heatmap"]),
        "bbox_loss": mean(acc["bbox"], acc["n_bbox"]),
        "depth_loss": mean(acc["depth"], n),
        "offset_loss": mean(acc["off"], acc["n_off"]),
        "orien_loss": mean(acc["cls"], n) + mean(acc["reg"], acc["n_reg"]),
        "dims_loss": mean(acc["dims"], n),
        "corner_loss": mean(acc["corner"], n),
        "keypoint_loss": mean(acc["kp"], acc["n_kp"]),
        "keypoint_depth_loss": mean(*unc["key"][:2]) + mean(*unc["key"][2:]),
        "trunc_offset_loss": mean(acc["trunc"], acc["n_trunc"]),
        "weighted_avg_depth_loss": mean(acc["soft"], n),
    }
    if complementary:
        ref["compensated_depth_loss"] = mean(*unc["comp"][:2]) + mean(*unc["comp"][2:])
        ref["horizon_hm_loss"] = focal(o["horizon"], g["horizon_heatmap"])
    return {k: W[k] * v for k, v in ref.items()}, unc


# ------------------------------------------------------------------------------------------------------------
# the tiny batch: B = 1, M = 3 (a plain object, a truncated one, an empty slot), 6 x 4 output maps
# ------------------------------------------------------------------------------------------------------------
MEAN = torch.tensor([[1.5, 1.6, 3.9], [1.75, 0.65, 0.85]])
P2 = torch.tensor([[20.0, 0.0, 10.0, 0.5], [0.0, 21.0, 6.0, -0.1], [0.0, 0.0, 1.0, 0.01]])
PLANE = torch.tensor([0.02, -0.9995, 0.025, 1.65])
PLANE[:3] = PLANE[:3] / PLANE[:3].norm()


def tiny_case():
    g = torch.Generator().manual_seed(3)

    def rnd(*shape, scale=1.0):
        return scale * torch.randn(*shape, generator=g)

    Ho, Wo, M = 4, 6, 3
    centres = [(2, 2), (5, 1)]
    heat_t = torch.rand(1, 2, Ho, Wo, generator=g) * 0.9
    heat_t[0, 0, 2, 2] = heat_t[0, 1, 1, 5] = 1.0
    hz_t = torch.rand(1, 1, Ho, Wo, generator=g) * 0.9
    hz_t[0, 0, 1, :] = 1.0
    kp_gt = torch.zeros(1, M, 10, 2)
    kp_gt[..., :2] = rnd(1, M, 10, 2, scale=0.3)
    kp_gt[:, :, 8, 1] += 0.6  # GT bottom centre below the centre (and the horizon)
    vis = torch.ones(1, M, 10, dtype=torch.bool)
    vis[0, 1, [0, 4, 1, 5]] = False  # the truncated object's cut-off edges
    vis[0, 2] = False
    batch = {
        "P2": P2[None], "pad": torch.tensor([[2, 2]]), "image_size": torch.tensor([[20, 12]]),
        "ground_plane": PLANE[None],
        "heatmap": heat_t, "horizon_heatmap": hz_t,
        "mask": torch.tensor([[True, True, False]]), "cls": torch.tensor([[0, 1, 0]]),
        "center": torch.tensor([[centres[0], centres[1], (0, 0)]]),
        "offset_3d": torch.tensor([[[0.3, -0.2], [2.5, 1.7], [0.0, 0.0]]]),
        "trunc": torch.tensor([[False, True, False]]),
        "box2d_ltrb": torch.tensor([[[1.0, 0.8, 1.2, 0.9], [0.5, 0.7, 0.2, 0.6], [0.0, 0.0, 0.0, 0.0]]]),
        "box2d_valid": torch.tensor([[True, True, False]]),
        "keypoints": kp_gt, "keypoint_vis": vis,
        "depth_valid": torch.tensor([[[True, True, False], [True, False, False], [False, False, False]]]),
        "dims": torch.tensor([[[1.45, 1.7, 4.1], [1.8, 0.6, 0.9], [1.0, 1.0, 1.0]]]),
        "location": torch.tensor([[[0.4, 1.6, 8.0], [2.5, 1.5, 6.0], [0.0, 1.0, 10.0]]]),
        "depth": torch.tensor([[8.0, 6.0, 10.0]]),
        "ry": torch.tensor([[0.4, -2.0, 0.0]]),
        "ori_bin": torch.tensor([[[True, True, False, False], [False, False, True, True], [False] * 4]]),
        "ori_offset": torch.tensor([[[0.4, -1.17, 0.0, 0.0], [0.0, 0.0, -0.3, 1.27], [0.0] * 4]]),
    }
    # raw outputs: noise everywhere, chosen values at the two centres
    out = {"heatmap": rnd(1, 2, Ho, Wo, scale=2.0), "horizon": rnd(1, 1, Ho, Wo, scale=2.0)}
    for key, ch in (("box2d", 4), ("offset_3d", 2), ("keypoints", 20), ("keypoint_log_sigma", 3),
                    ("dims", 3), ("ori_cls", 8), ("ori_offset", 8), ("depth", 1), ("depth_log_sigma", 1),
                    ("comp_log_sigma", 3)):
        out[key] = rnd(1, ch, Ho, Wo, scale=0.3)
    for m, (x, y) in enumerate(centres):
        kp = kp_gt[0, m] + rnd(10, 2, scale=0.05)
        kp[[0, 1, 2, 3, 8], 1] += 0.5  # bottoms 1 out px (4 img px) below the tops
        kp[[4, 5, 6, 7, 9], 1] -= 0.5
        out["keypoints"][0, :, y, x] = kp.reshape(20)
        out["depth"][0, 0, y, x] = -math.log(7.0 + 1.5 * m)
    out["box2d"][0, :, 2, 2] = torch.tensor([1.1, -0.2, 1.0, 0.7])  # one negative side: the hinge
    out["comp_log_sigma"][0, :, 1, 5] = torch.tensor([0.2, 12.0, -0.4])  # 12 is clamped to 10
    out["depth_log_sigma"][0, 0, 2, 2] = -11.0  # clamped to -10
    return out, batch


def losses(out, batch, **kw):
    kw.setdefault("complementary", True)
    kw.setdefault("y_source", "plane")
    return compute_losses(out, batch, weights=LossWeights(), dim_mean=MEAN, **kw)


@pytest.fixture(scope="module")
def case():
    return tiny_case()


def test_the_tiny_batch_is_not_degenerate(case):
    # every term is exercised away from its minimum and from the clamps it should not hit
    ref, unc = reference_losses(*case, MEAN)
    for name in LOSS_NAMES:
        assert ref[name] > 1e-2, name
    assert unc["key"][1] == 3 and unc["key"][3] == 3  # 3 valid and 3 invalid depth groups
    assert unc["comp"][2] > 0


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_each_term_equals_the_hand_computation(case, name):
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)
    got = losses(out, batch)
    assert float(got[name]) == pytest.approx(ref[name], rel=2e-5, abs=1e-6), name


def test_baseline_terms_equal_the_hand_computation(case):
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN, complementary=False)
    got = losses(out, batch, complementary=False)
    assert set(got) == set(ref)
    for name, value in ref.items():
        assert float(got[name]) == pytest.approx(value, rel=2e-5, abs=1e-6), name


def test_invalid_groups_push_only_their_sigma(case):
    # an invalid group: no gradient to its depth's inputs, gradient exp(-u) |z - z*| (negative) to its sigma
    out, batch = case
    out = {k: v.clone().requires_grad_(True) for k, v in out.items()}
    losses(out, batch)["compensated_depth_loss"].backward()
    grad_u = out["comp_log_sigma"].grad[0, :, 1, 5]  # truncated object: groups 1, 2 invalid
    ref, unc = reference_losses(out, batch, MEAN)
    n_bad = unc["comp"][3]
    assert n_bad == 3
    # d/du of 0.1 |z - z*| exp(-u) / n_bad is negative for the unclamped invalid sigma; the clamped one is 0
    assert float(grad_u[1]) == 0.0
    assert float(grad_u[2]) < 0.0
    # the valid centre group also carries +u: its gradient is 0.1 (1 - |z - z*| exp(-u)) / n_ok
    assert float(grad_u[0]) != 0.0


def test_invalid_group_path_with_a_truncated_encoded_object():
    # a car cut by the left border, encoded by the real target encoder: truncated, some groups invalid
    batch = encoded_scene([[(-8.0, 8.0, 1.5, 1.6, 3.9, 0.3, "Car"), (2.0, 14.0, 1.5, 1.6, 3.9, -1.0, "Car")]])
    mask = batch["mask"][0]
    trunc = batch["trunc"][0][mask]
    assert bool(trunc.any()), "the scene must hold a truncated object"
    valid = batch["depth_valid"][0][mask]
    assert not bool(valid[trunc].all()), "the truncated object must have an invalid depth group"
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN, log_sigma=0.3)
    g = torch.Generator().manual_seed(5)
    out = {k: v + 0.05 * torch.randn(v.shape, generator=g) for k, v in out.items()}
    dm = DIM_MEAN
    ref, unc = reference_losses(out, batch, dm)
    assert unc["key"][3] > 0
    got = compute_losses(out, batch, weights=LossWeights(), dim_mean=dm, complementary=True, y_source="plane")
    for name in LOSS_NAMES:
        assert float(got[name]) == pytest.approx(ref[name], rel=1e-4, abs=1e-6), name


def test_a_float64_batch_gives_the_same_float32_terms(case):
    # every batch tensor is cast to float32 on the way in, whatever its dtype
    out, batch = case
    b64 = {k: v.double() if isinstance(v, torch.Tensor) and v.dtype.is_floating_point else v
           for k, v in batch.items()}
    ref, got = losses(out, batch), losses(out, b64)
    for name in LOSS_NAMES:
        assert got[name].dtype == torch.float32, name
        assert float(got[name]) == pytest.approx(float(ref[name]), rel=1e-6, abs=1e-7), name
    ref_h, got_h = losses(out, batch, y_source="horizon"), losses(out, b64, y_source="horizon")
    assert got_h["compensated_depth_loss"].dtype == torch.float32
    assert float(got_h["compensated_depth_loss"]) == pytest.approx(float(ref_h["compensated_depth_loss"]), rel=1e-6)


# ------------------------------------------------------------------------------------------------------------
# compute_losses: the dtypes and flags it accepts, the reducer, and every range and switch reaching
# each branch (the hand computation above, with its constants changed where the setting changes them)
# ------------------------------------------------------------------------------------------------------------
Batch = dict[str, Tensor]
FLAGS = ("mask", "box2d_valid", "trunc", "keypoint_vis", "depth_valid", "ori_bin")
CENTRES = ((2, 2), (5, 1))  # the two objects of tiny_case, (x, y) out px


def assert_terms_equal_reference(got: Batch, ref: dict[str, float], names: tuple[str, ...] = LOSS_NAMES) -> None:
    """Each named term is float32 and equals the hand computation."""
    for name in names:
        assert got[name].dtype == torch.float32, name
        assert float(got[name]) == pytest.approx(ref[name], rel=2e-5, abs=1e-6), name


def test_counts_reach_the_reducer_as_float32_and_are_divided_by_the_replicas(case: tuple[Batch, Batch]) -> None:
    """``norm(n) = max(1, reducer(float32 n)) / num_replicas``: a reducer that doubles every count (two
    identical ranks) with ``num_replicas = 2`` gives every term of one process, and sees float32 counts."""
    out, batch = case
    seen: list[torch.dtype] = []

    def two_ranks(count: Tensor) -> Tensor:
        seen.append(count.dtype)
        return count * 2

    ref, _ = reference_losses(out, batch, MEAN)
    got = losses(out, batch, num_positive_reducer=two_ranks, num_replicas=2)
    assert_terms_equal_reference(got, ref)
    assert seen and set(seen) == {torch.float32}


def test_integer_flags_give_the_terms_of_bool_flags(case: tuple[Batch, Batch]) -> None:
    """Slot mask and every per-object flag given as 0/1 int64 are read as bool, class indices in uint8 as
    indices: the terms equal the hand computation on the bool / int64 batch."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)
    as_int = {k: (v.long() if k in FLAGS else v) for k, v in batch.items()}
    as_int["cls"] = batch["cls"].to(torch.uint8)  # an index, not a boolean mask
    assert_terms_equal_reference(losses(out, as_int), ref)


def test_a_float64_pad_gives_float32_terms(case: tuple[Batch, Batch]) -> None:
    """``pad`` is cast to float32 (``p_img = p_out * 4 - pad``): a float64 pad gives float32 terms equal to
    the hand computation."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)
    b64 = {**batch, "pad": batch["pad"].double()}
    assert_terms_equal_reference(losses(out, b64), ref)


def test_box2d_valid_counts_only_on_used_slots(case: tuple[Batch, Batch]) -> None:
    """``bbox_loss = sum_{mask & box2d_valid} (1 - GIoU + hinge) / count``: a stray ``box2d_valid`` on the
    empty slot changes nothing."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)  # iterates over the mask's objects only
    stray = {**batch, "box2d_valid": torch.ones_like(batch["box2d_valid"])}
    assert float(losses(out, stray)["bbox_loss"]) == pytest.approx(ref["bbox_loss"], rel=2e-5, abs=1e-6)


def test_depth_range_clamps_the_direct_depth(case: tuple[Batch, Batch]) -> None:
    """``depth_loss = mean_i |clamp(e^-o_i, lo, hi) - z*_i| e^-u_i + u_i`` (u clamped to [-10, 10]) with the
    ``depth_range`` passed in: the second object's 8.5 m is clamped to hi = 7.5."""
    out, batch = case
    lo, hi = 0.1, 7.5
    xs, ys = torch.tensor(CENTRES).T
    o = out["depth"][0, 0, ys, xs].double().numpy()
    u = np.clip(out["depth_log_sigma"][0, 0, ys, xs].double().numpy(), -10.0, 10.0)
    z_gt = batch["depth"][0, :2].double().numpy()
    z = np.clip(np.exp(-o), lo, hi)
    assert z[1] == hi  # the clamp is hit
    expected = W["depth_loss"] * np.mean(np.abs(z - z_gt) * np.exp(-u) + u)
    got = losses(out, batch, depth_range=(lo, hi))["depth_loss"]
    assert float(got) == pytest.approx(expected, rel=2e-5)


@pytest.mark.parametrize("raw", [12.0, -11.0])
def test_every_log_sigma_is_clamped_to_both_ends(case: tuple[Batch, Batch], raw: float) -> None:
    """``u = clamp(o_sigma, -10, 10)`` on the direct, keypoint and complementary branches: a raw 12 / -11 on a
    valid group enters ``|z - z*| e^-u + u`` and the soft depth as 10 / -10; every term equals the hand
    computation (the other sigmas of the plain object are set to 0, so no e^10 term hides a +-2)."""
    out, batch = case
    out = {k: v.clone() for k, v in out.items()}
    for key in ("depth_log_sigma", "keypoint_log_sigma", "comp_log_sigma"):
        out[key][0, :, 2, 2] = 0.0
    out["depth_log_sigma"][0, 0, 1, 5] = raw
    out["keypoint_log_sigma"][0, 1, 2, 2] = raw
    out["comp_log_sigma"][0, 0, 2, 2] = raw
    ref, _ = reference_losses(out, batch, MEAN)
    assert_terms_equal_reference(losses(out, batch), ref)


@pytest.mark.parametrize(("kwargs", "consts", "moved"), [
    ({"depth_range": (0.1, 7.5)}, {"ZMAX": 7.5},
     ("depth_loss", "keypoint_depth_loss", "compensated_depth_loss")),
    ({"down_ratio": 5}, {"DOWN": 5}, ("keypoint_depth_loss", "compensated_depth_loss", "corner_loss")),
    ({"y_range": (1.0, 1.0)}, {"YMIN": 1.0, "YMAX": 1.0}, ("compensated_depth_loss",)),
    ({"y_range": (1.0, 1.0), "y_source": "local"}, {"YMIN": 1.0, "YMAX": 1.0}, ("compensated_depth_loss",)),
], ids=["depth_range", "down_ratio", "y_range", "y_range_local"])
def test_ranges_and_down_ratio_reach_every_branch(case: tuple[Batch, Batch], monkeypatch: pytest.MonkeyPatch,
                                                   kwargs: dict[str, object], consts: dict[str, float], moved: tuple[str, ...]) -> None:
    """The hand computation with its constants changed (z clamped to [0.1, 7.5]; ``p_img = 5 p_out - pad``;
    ``y_glo`` pinned to 1 m, also for the host's local y) equals ``compute_losses`` given the same setting,
    and the setting moves the terms that use it."""
    out, batch = case
    default = losses(out, batch)
    for name, value in consts.items():
        monkeypatch.setattr(sys.modules[__name__], name, value)
    ref, _ = reference_losses(out, batch, MEAN)
    got = losses(out, batch, **kwargs)
    assert_terms_equal_reference(got, ref)
    for name in moved:
        assert abs(float(got[name]) - float(default[name])) > 1e-3, name


def test_two_truncated_objects_average_their_log_offset(case: tuple[Batch, Batch]) -> None:
    """``trunc_offset_loss = 0.1 sum_trunc log(1 + |o - o*|_1) / n_trunc`` with n_trunc = 2 (and an empty
    ``offset_loss``): every term equals the hand computation."""
    out, batch = case
    both = {**batch, "trunc": torch.tensor([[True, True, False]])}
    ref, _ = reference_losses(out, both, MEAN)
    assert ref["offset_loss"] == 0.0 and ref["trunc_offset_loss"] > 1e-2
    assert_terms_equal_reference(losses(out, both), ref)


def test_a_single_object_is_not_an_empty_batch(case: tuple[Batch, Batch]) -> None:
    """The empty-batch guard zeroes the terms only for 0 objects: with one object every term equals the hand
    computation (means over n = 1)."""
    out, batch = case
    one = {**batch, "mask": torch.tensor([[True, False, False]])}
    ref, _ = reference_losses(out, one, MEAN)
    assert ref["depth_loss"] != 0.0
    assert_terms_equal_reference(losses(out, one), ref)


def test_doubled_center_moves_the_training_bottom_pixel(case: tuple[Batch, Batch]) -> None:
    """``y_glo_doubled_center``: ``y_glo`` at ``(2 center + kp8) * 4 - pad`` (spec bug 1), i.e. the hand
    computation on a batch whose GT ``kp8`` is shifted by ``center``, for every term that uses ``y_glo``."""
    out, batch = case
    kp = batch["keypoints"].clone()
    kp[..., 8, :] += batch["center"].float()
    ref, _ = reference_losses(out, {**batch, "keypoints": kp}, MEAN)
    got, plain = losses(out, batch, y_glo_doubled_center=True), losses(out, batch)
    names = ("compensated_depth_loss", "weighted_avg_depth_loss", "corner_loss")
    assert_terms_equal_reference(got, ref, names)
    assert abs(float(got["compensated_depth_loss"]) - float(plain["compensated_depth_loss"])) > 1e-4


def test_fixed_y_source_uses_the_camera_height(case: tuple[Batch, Batch]) -> None:
    """``y_source='fixed'``: the flat road ``-y + h = 0`` with h = ``camera_height`` = 1.2 m, i.e. the hand
    computation with ``ground_plane = (0, -1, 0, 1.2)``."""
    out, batch = case
    ref, _ = reference_losses(out, {**batch, "ground_plane": torch.tensor([[0.0, -1.0, 0.0, 1.2]])}, MEAN)
    assert_terms_equal_reference(losses(out, batch, y_source="fixed", camera_height=1.2), ref)


def test_horizon_fit_reaches_the_training_plane(case: tuple[Batch, Batch]) -> None:
    """``y_source='horizon'`` with ``horizon_fit='ransac'``: the hand computation on the RANSAC plane of the
    predicted horizon (one wild column, which least squares follows and RANSAC ignores)."""
    from monocd.geometry import Calibration
    from monocd.models.complementary import ground_planes

    out, batch = case
    horizon = torch.full_like(out["horizon"], -8.0)
    horizon[..., 1, :] = 8.0
    horizon[..., 1, 3] = -8.0
    horizon[..., -1, 3] = 8.0
    out = {**out, "horizon": horizon}
    _, plane = ground_planes(out, Calibration(batch["P2"].float()), pad=batch["pad"].float(),
                             image_size=batch["image_size"], down_ratio=DOWN, camera_height=1.65,
                             y_source="horizon", plane=None, horizon_fit="ransac")
    ref, _ = reference_losses(out, {**batch, "ground_plane": plane}, MEAN)
    got = losses(out, batch, y_source="horizon", horizon_fit="ransac")
    assert_terms_equal_reference(got, ref)
    ls = losses(out, batch, y_source="horizon", horizon_fit="ls")
    assert abs(float(got["compensated_depth_loss"]) - float(ls["compensated_depth_loss"])) > 1e-4


# ------------------------------------------------------------------------------------------------------------
# training_y_glo
# ------------------------------------------------------------------------------------------------------------
def test_training_y_glo_defaults_and_missing_horizon(case):
    from monocd.models.losses import training_y_glo

    out, batch = case
    default = training_y_glo(out, batch)
    explicit = training_y_glo(out, batch, camera_height=1.65, down_ratio=4, y_range=(-2.14, 4.09),
                              y_source="horizon", horizon_fit="ls")
    assert default.dtype == torch.float32
    torch.testing.assert_close(default, explicit, rtol=0, atol=0)
    no_horizon = {k: v for k, v in out.items() if k != "horizon"}
    with pytest.raises(ValueError, match=r"complementary losses need outputs\['horizon'\]"):
        training_y_glo(no_horizon, batch)
    with pytest.raises(ValueError, match=r"complementary losses need outputs\['horizon'\]"):
        losses(no_horizon, batch, y_source="horizon")


def test_training_y_glo_on_the_horizon_is_clamped_to_the_range_ends(case):
    # P2 = [I | 0]: the ray through (u, v) is (u, v, 1) z exactly; pad 0, bottom row v = (0 + kp8_y) * 4
    from monocd.models.losses import training_y_glo

    out, batch = case
    b = dict(batch)
    b["P2"] = torch.tensor([[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]])
    b["pad"] = torch.zeros(1, 2, dtype=torch.long)
    b["center"] = torch.tensor([[[2, 0], [3, 0], [0, 0]]])
    kp = batch["keypoints"].clone()
    kp[0, 0, 8] = torch.tensor([0.0, 0.0])  # v = 0: on the flat road's horizon -> 0 * inf = nan
    kp[0, 1, 8] = torch.tensor([0.0, 0.25])  # v = 1: on the pitched road's horizon, ray dir y = 1
    b["keypoints"] = kp
    s = 2 ** -0.5
    b["ground_plane"] = torch.tensor([[0.0, -1.0, 0.0, 1.65]])
    y = training_y_glo(out, b, y_source="plane")
    assert float(y[0, 0]) == pytest.approx(4.09)  # nan -> the far end of y_range
    b["ground_plane"] = torch.tensor([[0.0, -s, s, 1.65]])
    y = training_y_glo(out, b, y_source="plane", y_range=(-2.0, 3.0))
    assert float(y[0, 1]) == pytest.approx(-2.0)  # -inf -> the low end


def test_training_y_glo_uses_the_fit_and_the_bottom_pixels_it_is_given(case):
    from monocd.geometry import Calibration
    from monocd.models.complementary import ground_height, ground_planes
    from monocd.models.losses import training_y_glo

    out, batch = case
    B, _, Ho, Wo = out["horizon"].shape
    # a straight horizon at row 1 with one wild column (valid columns 1..5): least squares tilts towards it,
    # RANSAC ignores it
    horizon = torch.full((B, 1, Ho, Wo), -8.0)
    horizon[..., 1, :] = 8.0
    horizon[..., 1, 3] = -8.0
    horizon[..., Ho - 1, 3] = 8.0
    out = {**out, "horizon": horizon}
    P2 = batch["P2"].float()
    ys = {}
    for fit in ("ls", "ransac"):
        ys[fit] = training_y_glo(out, batch, horizon_fit=fit)
        _, plane = ground_planes(out, Calibration(P2), pad=batch["pad"].float(), image_size=batch["image_size"],
                                 down_ratio=4, camera_height=1.65, y_source="horizon", plane=None,
                                 horizon_fit=fit)
        kp8 = (batch["center"].float() + batch["keypoints"].float()[..., 8, :]) * 4 - batch["pad"].float()[:, None]
        torch.testing.assert_close(ys[fit], ground_height(plane, Calibration(P2[:, None]), kp8, (-2.14, 4.09)))
    assert (ys["ls"] - ys["ransac"]).abs().max() > 1e-3  # the two fits differ here, so the keyword matters
    # a host's own bottom pixels (bottom_uv), in any float dtype: the same y at the same pixels, float32 out
    kp8 = (batch["center"].double() + batch["keypoints"].double()[..., 8, :]) * 4 - batch["pad"].double()[:, None]
    given = training_y_glo(out, batch, bottom_uv=kp8)
    assert given.dtype == torch.float32
    torch.testing.assert_close(given, ys["ls"])
    moved = training_y_glo(out, batch, bottom_uv=kp8 + torch.tensor([0.0, 6.0], dtype=torch.float64))
    assert (moved - given).abs().max() > 1e-3


def test_training_y_glo_error_message_is_exact(case):
    from monocd.models.losses import training_y_glo

    out, batch = case
    with pytest.raises(ValueError) as err:
        training_y_glo({k: v for k, v in out.items() if k != "horizon"}, batch)
    assert str(err.value) == "complementary losses need outputs['horizon'] (or y_source 'fixed' / 'plane')"


@pytest.mark.parametrize("key", ["pad", "center"])
def test_training_y_glo_casts_pad_and_centre_to_float32(case: tuple[Batch, Batch], key: str) -> None:
    """``y = clamp(y of the ray through (center + kp8) * 4 - pad on the plane, -2.14, 4.09)``, float32 also
    when ``pad`` or ``center`` comes as float64."""
    out, batch = case
    b64 = {**batch, key: batch[key].double()}
    y = training_y_glo(out, b64, y_source="plane")
    assert y.dtype == torch.float32
    P, plane = batch["P2"][0].double().numpy(), batch["ground_plane"][0].double().numpy()
    uv = (batch["center"][0].double() + batch["keypoints"][0, :, 8].double()) * DOWN - batch["pad"][0].double()
    expected = [min(max(ray_plane_y(P, plane, u, v), YMIN), YMAX) for u, v in uv.tolist()]  # 3 slots
    assert y[0].tolist() == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert not math.isclose(expected[0], expected[1])  # two distinct, unclamped heights
