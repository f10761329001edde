"""MonoCD training losses (spec §5 with the fixes of DESIGN §3), as one pure function of tensors.

Predictions are read at the ground-truth integer centres of the ``M`` object slots of every image and the
losses are computed on ``[B, M, ...]`` tensors under the slot mask, so every object uses the calibration,
padding and ground plane of its own image (the released code shifts them when an image has no object).
Means are sums divided by ``max(1, count)``. Under DDP ``num_positive_reducer`` sums each count over the
``num_replicas`` processes and every process divides by ``max(1, global count) / num_replicas``: DDP's
gradient average then equals one process on the whole batch, also when a rank has no objects (the clamp
is applied to the global count, never to a rank's share).

The fixes against the release: ``y_glo`` is evaluated once at the ground-truth bottom-centre keypoint
``center + keypoints[8]`` (not the doubled centre), on the plane fitted without gradient to the current
predicted horizon heatmap of the same image; the invalid compensated-depth term is averaged like the
keypoint one. A batch with no object gives zero terms that are still connected to every network output.

Numerical guard: values read at empty slots are detached copies, so degenerate formulas there (e.g. a
zero-height keypoint segment) can never send NaN gradients into the network.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from monocd.geometry import Calibration, box_corners, ry_from_alpha
from monocd.models.complementary import (
    compensated_depth_loss,
    complementary_depths_for,
    ground_height,
    ground_planes,
    horizon_hm_loss,
    local_ground_height,
    merge_depths,
    out_to_img,
)
from monocd.models.decode import (
    branch_depths,
    decode_alpha,
    decode_dims,
    decode_direct_depth,
    gather_at,
    monoflex_objects,
)
from monocd.models.terms import focal_loss, giou_loss_ltrb, uncertain_depth_loss
from monocd.models.terms import masked_sum as _masked_sum

__all__ = ["LOSS_NAMES", "LossWeights", "compute_losses", "focal_loss", "giou_loss_ltrb", "training_y_glo"]


@dataclass(frozen=True)
class LossWeights:
    """Weight of each loss term (spec §5 table; the released MonoCD values)."""

    hm: float = 1.0
    bbox: float = 1.0
    depth: float = 1.0
    offset: float = 0.5
    orien: float = 1.0
    dims: float = 1.0
    corner: float = 0.2
    keypoint: float = 1.0
    keypoint_depth: float = 0.2
    trunc_offset: float = 0.1
    weighted_avg_depth: float = 0.2
    compensated_depth: float = 0.1
    horizon_hm: float = 1.0


#: Names of the returned terms, in the release's order (the baseline lacks the last two MonoCD terms).
LOSS_NAMES: tuple[str, ...] = (
    "hm_loss", "bbox_loss", "depth_loss", "offset_loss", "orien_loss", "dims_loss", "corner_loss",
    "keypoint_loss", "keypoint_depth_loss", "trunc_offset_loss", "weighted_avg_depth_loss",
    "compensated_depth_loss", "horizon_hm_loss",
)


def training_y_glo(
    outputs: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    camera_height: float = 1.65,
    down_ratio: int = 4,
    y_range: tuple[float, float] = (-2.14, 4.09),
    y_source: str = "horizon",
    horizon_fit: str = "ls",
    doubled_center: bool = False,
    bottom_uv: Tensor | None = None,
) -> Tensor:
    """The training-time ground height ``y_glo [B, M]`` (no gradient; DESIGN §3).

    Evaluated once at each object's ground-truth bottom-centre keypoint ``center + keypoints[8]`` (img px),
    on the plane of its own image: fitted to the current predicted horizon heatmap (``y_source='horizon'``),
    the flat road (``fixed``) or ``batch['ground_plane']`` (``plane``). Clamped to ``y_range``.
    ``doubled_center`` reproduces the release (spec §5.8 / §9.2 bug 1): the pixel
    ``(2 center + keypoints[8]) * down_ratio - pad``, the centre added twice. A host whose targets
    locate the bottom centre otherwise passes it as ``bottom_uv [B, M, 2]`` (img px; then
    ``doubled_center`` does not apply).
    """
    device = outputs["heatmap"].device
    P2 = batch["P2"].to(device=device, dtype=torch.float32)
    pad = batch["pad"].to(device=device, dtype=torch.float32)
    with torch.no_grad():
        _, plane = ground_planes(
            outputs, Calibration(P2), pad=pad, image_size=batch["image_size"].to(device), down_ratio=down_ratio,
            camera_height=camera_height, y_source=y_source, plane=batch.get("ground_plane"),
            horizon_fit=horizon_fit)
        if plane is None:
            raise ValueError("complementary losses need outputs['horizon'] (or y_source 'fixed' / 'plane')")
        if bottom_uv is not None:
            bottom = bottom_uv.to(device=device, dtype=torch.float32)
        else:
            center = batch["center"].to(device=device, dtype=torch.float32)
            kp8 = batch["keypoints"].to(device=device, dtype=torch.float32)[..., 8, :]
            if doubled_center:
                kp8 = kp8 + center  # the release passes absolute keypoints and adds the centre again
            bottom = out_to_img(center + kp8, pad[:, None, :], down_ratio)  # [B, M, 2] GT bottom centre, img px
        return ground_height(plane, Calibration(P2[:, None]), bottom, y_range)


def compute_losses(
    outputs: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    weights: LossWeights,
    dim_mean: Tensor,
    complementary: bool,
    camera_height: float = 1.65,
    down_ratio: int = 4,
    depth_range: tuple[float, float] = (0.1, 100.0),
    y_range: tuple[float, float] = (-2.14, 4.09),
    uncertainty_range: tuple[float, float] = (-10.0, 10.0),
    comp_form: str = "eq14",
    comp_gradient: bool = True,
    y_source: str = "horizon",
    horizon_fit: str = "ls",
    horizon_only: bool = False,
    y_glo_doubled_center: bool = False,
    comp_loss_sum: bool = False,
    num_positive_reducer: Callable[[Tensor], Tensor] | None = None,
    num_replicas: int = 1,
    zero_if_empty: bool = True,
) -> dict[str, Tensor]:
    """Named, weighted loss terms; the training objective is their sum.

    Args:
        outputs: network output (``docs/interfaces.md``, "Network output"); batch: the collated "Batch".
        weights: per-term weights; dim_mean: ``[C, 3]`` class mean (h, w, l).
        complementary: MonoCD (7 depths, horizon loss) or the MonoFlex baseline (4 depths).
        comp_gradient: whether the complementary depths' losses (their own, the soft depth's and the corner
            loss) reach the keypoints and the 3D height they are computed from (the release), or only the
            sigmas (an ablation that separates the ensemble's gain from the extra training signal).
        y_source: source of the training-time ``y_glo``: ``horizon`` (plane fitted to the current
            prediction), ``fixed`` (flat road at ``camera_height``), ``plane`` (``batch['ground_plane']``) or
            ``local`` (the host's own bottom centre at its merged 4-branch depth, no gradient; Table 3 "lo.").
        horizon_only: a control: with ``complementary`` the horizon head is trained (``horizon_hm_loss``) but
            no complementary depth is computed (4 branches, no ``compensated_depth_loss``).
        y_glo_doubled_center: the release's training ``y_glo`` pixel (spec bug 1, :func:`training_y_glo`).
        comp_loss_sum: the release's invalid compensated-depth term summed, not averaged (spec bug 2).
        num_positive_reducer: maps a local count (float tensor) to its sum over the ``num_replicas``
            processes (an all-reduce sum under DDP), before ``max(1, .)``.
        zero_if_empty: a batch with no object returns all terms as zeros (still in the graph), like the
            release's guard.
    """
    def norm(count: Tensor) -> Tensor:
        c = count.to(torch.float32)
        if num_positive_reducer is not None:
            c = num_positive_reducer(c)
        return c.clamp(min=1.0) / num_replicas

    heat_logits = outputs["heatmap"]
    device = heat_logits.device
    B, _, Ho, Wo = heat_logits.shape
    mask = batch["mask"].to(device=device, dtype=torch.bool)  # [B, M]
    M = mask.shape[1]
    center = batch["center"].to(device)  # [B, M, 2] (x, y) out px
    center_f = center.to(torch.float32)
    index = center[..., 1] * Wo + center[..., 0]  # [B, M]
    P2 = batch["P2"].to(device=device, dtype=torch.float32)
    pad = batch["pad"].to(device=device, dtype=torch.float32)  # [B, 2]
    calib_m = Calibration(P2[:, None])  # [B, 1]
    pad_m = pad[:, None, :]  # [B, 1, 2]
    lo_u, hi_u = uncertainty_range

    def read(key: str) -> Tensor:
        # [B, M, ch]; empty slots are detached so nothing computed there can reach the network
        g = gather_at(outputs[key].float(), index)
        return torch.where(mask[..., None], g, g.detach())

    def gt(key: str, dtype=torch.float32) -> Tensor:
        return batch[key].to(device=device, dtype=dtype)

    losses: dict[str, Tensor] = {}
    n_obj = norm(mask.sum())

    # -- heatmap ---------------------------------------------------------------------------------------------
    hm_sum, hm_pos = focal_loss(heat_logits, gt("heatmap"))
    losses["hm_loss"] = weights.hm * hm_sum / norm(hm_pos)

    # -- 2D box (GIoU on FCOS distances) ---------------------------------------------------------------------
    valid_2d = mask & gt("box2d_valid", torch.bool)
    raw_2d = read("box2d")  # [B, M, 4]
    giou = giou_loss_ltrb(F.relu(raw_2d), gt("box2d_ltrb"))  # [B, M]
    # The distances are relu(raw) (as released), so a side whose raw output went negative gets no gradient
    # from GIoU and can stay dead for good (we saw a whole "bottom" channel die in short CPU runs). A hinge
    # on the negative part, zero for any raw >= 0, brings it back without changing a healthy model's loss.
    giou = giou + F.relu(-raw_2d).sum(-1)
    losses["bbox_loss"] = weights.bbox * _masked_sum(giou, valid_2d) / norm(valid_2d.sum())

    # -- direct depth with uncertainty --------------------------------------------------------------------------
    z_gt = gt("depth")  # [B, M]
    z_dir = decode_direct_depth(read("depth")[..., 0], depth_range)
    u_dir = read("depth_log_sigma")[..., 0].clamp(lo_u, hi_u)
    per = (z_dir - z_gt).abs() * torch.exp(-u_dir) + u_dir
    losses["depth_loss"] = weights.depth * _masked_sum(per, mask) / n_obj

    # -- 3D offset, truncated objects in log scale ---------------------------------------------------------------
    off_pred = read("offset_3d")  # [B, M, 2]
    err = (off_pred - gt("offset_3d")).abs().sum(-1)  # [B, M]
    trunc = gt("trunc", torch.bool)
    inside, outside = mask & ~trunc, mask & trunc
    losses["offset_loss"] = weights.offset * _masked_sum(err, inside) / norm(inside.sum())

    # -- orientation (MultiBin) ------------------------------------------------------------------------------
    ori_cls, ori_off = read("ori_cls"), read("ori_offset")
    logits = ori_cls.reshape(B, M, 4, 2)
    bins = gt("ori_bin", torch.bool)  # [B, M, 4]
    ce = F.cross_entropy(logits.reshape(-1, 2), bins.reshape(-1).long(), reduction="none").reshape(B, M, 4)
    cls_term = _masked_sum(ce.sum(-1) / 4, mask) / n_obj
    pair = F.normalize(ori_off.reshape(B, M, 4, 2), dim=-1)
    target_off = gt("ori_offset")
    reg = (pair[..., 0] - torch.sin(target_off)).abs() + (pair[..., 1] - torch.cos(target_off)).abs()
    active = mask[..., None] & bins
    reg_term = _masked_sum(reg, active) / norm(active.sum())
    losses["orien_loss"] = weights.orien * (cls_term + reg_term)

    # -- dimensions ------------------------------------------------------------------------------------------------
    cls = gt("cls", torch.long)
    dims_pred = decode_dims(read("dims"), cls, dim_mean)  # [B, M, 3] (h, w, l)
    dims_gt = gt("dims")
    losses["dims_loss"] = weights.dims * _masked_sum((dims_pred - dims_gt).abs().sum(-1), mask) / n_obj

    # -- keypoints and their depths -----------------------------------------------------------------------------
    kp_pred = read("keypoints").reshape(B, M, 10, 2)  # relative to the centre, out px
    kp_gt = gt("keypoints")
    vis = mask[..., None] & gt("keypoint_vis", torch.bool)  # [B, M, 10]
    losses["keypoint_loss"] = weights.keypoint * _masked_sum((kp_pred - kp_gt).abs().sum(-1), vis) / norm(vis.sum())

    height = dims_pred[..., 0]
    kp_img = out_to_img(center_f[..., None, :] + kp_pred, pad_m[:, :, None, :], down_ratio)  # [B, M, 10, 2]
    z_key = branch_depths(kp_img[..., 1], height, calib_m, y_ground=None, depth_range=depth_range)  # [B, M, 3]
    depth_valid = gt("depth_valid", torch.bool)  # [B, M, 3]
    group_ok, group_bad = mask[..., None] & depth_valid, mask[..., None] & ~depth_valid
    n_ok, n_bad = norm(group_ok.sum()), norm(group_bad.sum())

    # valid groups train depth and sigma; invalid ones only push their sigma up (no +u, no depth grad)
    u_key = read("keypoint_log_sigma").clamp(lo_u, hi_u)  # [B, M, 3]
    losses["keypoint_depth_loss"] = weights.keypoint_depth * uncertain_depth_loss(
        z_key, u_key, z_gt, valid=group_ok, invalid=group_bad, n_valid=n_ok, n_invalid=n_bad)
    losses["trunc_offset_loss"] = weights.trunc_offset * _masked_sum(torch.log1p(err), outside) / norm(outside.sum())

    # -- the complementary branch on the host's objects ------------------------------------------------------------
    objects = monoflex_objects(kp_img, height, torch.cat((z_dir[..., None], z_key), dim=-1),
                               torch.cat((u_dir[..., None], u_key), dim=-1))
    z_comp = u_comp = None
    use_comp = complementary and not horizon_only
    if use_comp:
        if y_source == "local":
            y_ground = local_ground_height(objects, calib_m, y_range)
        else:
            y_ground = training_y_glo(outputs, batch, camera_height=camera_height, down_ratio=down_ratio,
                                      y_range=y_range, y_source=y_source, horizon_fit=horizon_fit,
                                      doubled_center=y_glo_doubled_center)
        z_comp = complementary_depths_for(objects, y_ground, calib_m, comp_form, depth_range,
                                          detach_inputs=not comp_gradient)  # [B, M, 3]
        if not comp_gradient:  # stay in the keypoints' graph (zero gradient there, not None), as before
            z_comp = torch.cat((z_key, z_comp), dim=-1)[..., z_key.shape[-1]:]
        u_comp = read("comp_log_sigma").clamp(lo_u, hi_u)
        comp_loss = compensated_depth_loss(z_comp, u_comp, z_gt, group_valid=group_ok, group_invalid=group_bad,
                                           n_valid=n_ok, n_invalid=n_bad, weight=weights.compensated_depth,
                                           sum_invalid=comp_loss_sum)

    # -- uncertainty-weighted depth (4 or 7 branches) --------------------------------------------------------------
    z_soft = merge_depths(objects.depths, objects.log_sigmas, z_comp, u_comp)[0]  # [B, M]
    losses["weighted_avg_depth_loss"] = weights.weighted_avg_depth * _masked_sum((z_soft - z_gt).abs(), mask) / n_obj

    # -- corners of the box built with the soft depth ----------------------------------------------------------
    center_img = out_to_img(center_f + off_pred, pad_m, down_ratio)  # [B, M, 2]
    c3d = calib_m.unproject(center_img[..., 0], center_img[..., 1], z_soft)  # [B, M, 3]
    loc_pred = c3d + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), -1)
    ry_pred = ry_from_alpha(decode_alpha(ori_cls, ori_off), c3d[..., 0], c3d[..., 2])
    corners_pred = box_corners(loc_pred, dims_pred, ry_pred)  # [B, M, 8, 3]
    corners_gt = box_corners(gt("location"), dims_gt, gt("ry"))
    per = (corners_pred - corners_gt).abs().sum(-1).mean(-1)  # [B, M]
    losses["corner_loss"] = weights.corner * _masked_sum(per, mask) / n_obj

    if use_comp:
        losses["compensated_depth_loss"] = comp_loss
    if complementary:
        losses["horizon_hm_loss"] = horizon_hm_loss(outputs["horizon"], gt("horizon_heatmap"),
                                                    weight=weights.horizon_hm, norm=norm)

    ordered = {name: losses[name] for name in LOSS_NAMES if name in losses}
    if zero_if_empty:
        # under DDP the guard looks at the whole global batch: a rank whose images are empty still
        # contributes its heatmap / horizon terms when other ranks have objects (as one process would)
        total_obj = mask.sum().to(torch.float32)
        if num_positive_reducer is not None:
            total_obj = num_positive_reducer(total_obj)
        has_obj = (total_obj > 0).to(torch.float32)
        ordered = {name: value * has_obj for name, value in ordered.items()}
    return ordered
