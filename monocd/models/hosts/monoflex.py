"""The MonoFlex host (Zhang et al., CVPR 2021) as MonoCD carries it (spec §3-§6): MonoCD's own host.

Heads: :class:`~monocd.models.heads.MonoFlexHead` (class heatmap, 2D box, 3D offset, 10 keypoints, 3
keypoint-depth sigmas, dims, MultiBin orientation, direct depth + sigma, edge fusion); its activations
(:mod:`monocd.models.decode`) and targets (:func:`monocd.data.targets.encode_targets`). Contract
(:class:`HostObjects`): D = 4 depths (direct, keypoint centre, corners 0/2, corners 1/3), S = 5 vertical
segments (keypoints 8/9, 0/4, 2/6, 1/5, 3/7) in G = 3 groups, ``y_glo`` at the bottom-centre keypoint 8.

Losses (spec §5 with the fixes of DESIGN §3): predictions are read at the ground-truth integer centres of
the ``M`` object slots of every image, so every object uses the calibration, padding and ground plane of its
own image (the released code shifts them when an image has no object). The training ``y_glo`` is read once
at the ground-truth bottom-centre keypoint ``center + keypoints[8]`` (the release's doubled centre with
``released_bugs.y_glo_doubled_center``). The soft depth and the corner loss see all ``4 + 3`` depths. A
batch with no object gives zero terms that are still connected to every network output.

State-dict keys and numbers are those of the former ``MonoCD.heads`` (converter parity holds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from monocd.data.targets import encode_targets as _encode_targets
from monocd.geometry import Calibration, box_corners, keypoint_depths_released, ry_from_alpha
from monocd.models.complementary import (
    ComplementaryBranch,
    HostObjects,
    clamp_depth,
    keypoint_bottom_uv,
    merge_depths,
    out_to_img,
)
from monocd.models.decode import (
    branch_depths,
    decode_alpha,
    decode_dims,
    decode_direct_depth,
    keypoint_group_visible,
    monoflex_objects,
)
from monocd.models.heads import MonoFlexHead
from monocd.models.hosts.base import (
    ComplementaryTerms,
    DecodeOptions,
    Host,
    LossContext,
    PeakContext,
    PeakObjects,
    TargetObjects,
)
from monocd.models.peaks import gather_at, pixel_xy
from monocd.models.terms import focal_loss, giou_loss_ltrb, masked_sum, uncertain_depth_loss


@dataclass(frozen=True)
class MonoFlexLossWeights:
    """Weight of each MonoFlex term (spec §5 table; the released MonoCD values)."""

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


@dataclass(frozen=True)
class MonoFlexOptions:
    """``model.host_options`` of the MonoFlex host."""

    edge_fusion: bool = True  # learned corrections on the border of the valid image region (spec §3.4)


#: Names of MonoFlex's own terms, in the release's order (the complementary ones follow).
LOSS_NAMES: tuple[str, ...] = (
    "hm_loss", "bbox_loss", "depth_loss", "offset_loss", "orien_loss", "dims_loss", "corner_loss",
    "keypoint_loss", "keypoint_depth_loss", "trunc_offset_loss", "weighted_avg_depth_loss",
)


class MonoFlexHost(MonoFlexHead, Host):
    """MonoFlex heads + losses + decode behind the host contract (:mod:`monocd.models.hosts.base`)."""

    name: ClassVar[str] = "monoflex"
    num_comp_depths: ClassVar[int] = 3
    fuses_complementary_stems: ClassVar[bool] = True
    branch_names: ClassVar[tuple[str, ...]] = ("direct", "key_center", "key_02", "key_13")
    comp_branch_names: ClassVar[tuple[str, ...]] = ("comp_center", "comp_02", "comp_13")
    loss_names: ClassVar[tuple[str, ...]] = LOSS_NAMES
    comp_dependent_terms: ClassVar[tuple[str, ...]] = ("weighted_avg_depth_loss", "corner_loss")
    LossWeights: ClassVar[type] = MonoFlexLossWeights
    Options: ClassVar[type] = MonoFlexOptions
    released_variant: ClassVar[bool] = True
    zero_if_empty: ClassVar[bool] = True
    dense_keys: ClassVar[tuple[str, ...]] = MonoFlexHead.DENSE_KEYS
    supports_error_sources: ClassVar[bool] = True

    def __init__(
        self,
        *,
        in_channels: int = 64,
        num_classes: int = 1,
        head_conv: int = 256,
        complementary: ComplementaryBranch | None = None,
        options: MonoFlexOptions | None = None,
    ) -> None:
        self.check_branch(complementary)
        opts = self.options_of(options)
        super().__init__(in_channels, num_classes, head_conv, edge_fusion=opts.edge_fusion, complementary=complementary)

    @property
    def supports_sparse_heads(self) -> bool:
        return True

    @property
    def heatmap_conv(self) -> torch.nn.Conv2d:
        return self.cls_out

    encode_targets = staticmethod(_encode_targets)

    # -- losses ---------------------------------------------------------------------------------------------------
    @classmethod
    def target_objects(cls, ctx: LossContext) -> TargetObjects:
        o = ctx.options
        B, M = ctx.mask.shape
        center = ctx.gt("center")  # [B, M, 2] (x, y) out px
        pad_m = ctx.pad[:, None, :]  # [B, 1, 2]
        lo_u, hi_u = o.uncertainty_range
        z_dir = decode_direct_depth(ctx.read("depth")[..., 0], o.depth_range)  # [B, M]
        u_dir = ctx.read("depth_log_sigma")[..., 0].clamp(lo_u, hi_u)
        dims_pred = decode_dims(ctx.read("dims"), ctx.gt("cls", torch.long), o.dim_mean)  # [B, M, 3] (h, w, l)
        kp_pred = ctx.read("keypoints").reshape(B, M, 10, 2)  # relative to the centre, out px
        height = dims_pred[..., 0]
        kp_img = out_to_img(center[..., None, :] + kp_pred, pad_m[:, :, None, :], o.down_ratio)  # [B, M, 10, 2]
        z_key = branch_depths(kp_img[..., 1], height, ctx.calib, y_ground=None, depth_range=o.depth_range)  # [B, M, 3]
        u_key = ctx.read("keypoint_log_sigma").clamp(lo_u, hi_u)  # [B, M, 3]
        objects = monoflex_objects(kp_img, height, torch.cat((z_dir[..., None], z_key), dim=-1),
                                   torch.cat((u_dir[..., None], u_key), dim=-1))
        depth_valid = ctx.gt("depth_valid", torch.bool)  # [B, M, 3]
        return TargetObjects(
            objects=objects, ground_uv=keypoint_bottom_uv(ctx.batch, down_ratio=o.down_ratio,
                                                          doubled_center=o.y_glo_doubled_center, device=ctx.device),
            comp_valid=ctx.mask[..., None] & depth_valid, comp_invalid=ctx.mask[..., None] & ~depth_valid,
            extras={"kp_pred": kp_pred, "dims": dims_pred, "z_key": z_key, "u_key": u_key})

    @classmethod
    def own_losses(cls, ctx: LossContext, targets: TargetObjects, comp: ComplementaryTerms | None
                   ) -> dict[str, Tensor]:
        o, w = ctx.options, cls.weights_of(ctx.options.host_weights)
        B, M = ctx.mask.shape
        mask = ctx.mask
        gt = ctx.gt
        losses: dict[str, Tensor] = {}
        n_obj = ctx.norm(mask.sum())

        # -- heatmap ---------------------------------------------------------------------------------------------
        hm_sum, hm_pos = focal_loss(ctx.outputs["heatmap"], gt("heatmap"))
        losses["hm_loss"] = w.hm * hm_sum / ctx.norm(hm_pos)

        # -- 2D box (GIoU on FCOS distances) ---------------------------------------------------------------------
        valid_2d = mask & gt("box2d_valid", torch.bool)
        raw_2d = ctx.read("box2d")  # [B, M, 4]
        giou = giou_loss_ltrb(F.relu(raw_2d), gt("box2d_ltrb"))  # [B, M]
        # The distances are relu(raw) (as released), so a side whose raw output went negative gets no gradient
        # from GIoU and can stay dead for good (we saw a whole "bottom" channel die in short CPU runs). A hinge
        # on the negative part, zero for any raw >= 0, brings it back without changing a healthy model's loss.
        giou = giou + F.relu(-raw_2d).sum(-1)
        losses["bbox_loss"] = w.bbox * masked_sum(giou, valid_2d) / ctx.norm(valid_2d.sum())

        # -- direct depth with uncertainty --------------------------------------------------------------------------
        z_gt = gt("depth")  # [B, M]
        objects = targets.objects
        z_dir, u_dir = objects.depths[..., 0], objects.log_sigmas[..., 0]
        per = (z_dir - z_gt).abs() * torch.exp(-u_dir) + u_dir
        losses["depth_loss"] = w.depth * masked_sum(per, mask) / n_obj

        # -- 3D offset, truncated objects in log scale ---------------------------------------------------------------
        off_pred = ctx.read("offset_3d")  # [B, M, 2]
        err = (off_pred - gt("offset_3d")).abs().sum(-1)  # [B, M]
        trunc = gt("trunc", torch.bool)
        inside, outside = mask & ~trunc, mask & trunc
        losses["offset_loss"] = w.offset * masked_sum(err, inside) / ctx.norm(inside.sum())

        # -- orientation (MultiBin) ------------------------------------------------------------------------------
        ori_cls, ori_off = ctx.read("ori_cls"), ctx.read("ori_offset")
        logits = ori_cls.reshape(B, M, 4, 2)
        bins = gt("ori_bin", torch.bool)  # [B, M, 4]
        ce = F.cross_entropy(logits.reshape(-1, 2), bins.reshape(-1).long(), reduction="none").reshape(B, M, 4)
        cls_term = masked_sum(ce.sum(-1) / 4, mask) / n_obj
        pair = F.normalize(ori_off.reshape(B, M, 4, 2), dim=-1)
        target_off = gt("ori_offset")
        reg = (pair[..., 0] - torch.sin(target_off)).abs() + (pair[..., 1] - torch.cos(target_off)).abs()
        active = mask[..., None] & bins
        reg_term = masked_sum(reg, active) / ctx.norm(active.sum())
        losses["orien_loss"] = w.orien * (cls_term + reg_term)

        # -- dimensions ------------------------------------------------------------------------------------------------
        dims_pred, dims_gt = targets.extras["dims"], gt("dims")
        losses["dims_loss"] = w.dims * masked_sum((dims_pred - dims_gt).abs().sum(-1), mask) / n_obj

        # -- keypoints and their depths -----------------------------------------------------------------------------
        kp_pred, kp_gt = targets.extras["kp_pred"], gt("keypoints")
        vis = mask[..., None] & gt("keypoint_vis", torch.bool)  # [B, M, 10]
        losses["keypoint_loss"] = w.keypoint * masked_sum((kp_pred - kp_gt).abs().sum(-1), vis) / ctx.norm(vis.sum())
        group_ok, group_bad = targets.comp_valid, targets.comp_invalid
        # valid groups train depth and sigma; invalid ones only push their sigma up (no +u, no depth grad)
        losses["keypoint_depth_loss"] = w.keypoint_depth * uncertain_depth_loss(
            targets.extras["z_key"], targets.extras["u_key"], z_gt, valid=group_ok, invalid=group_bad,
            n_valid=ctx.norm(group_ok.sum()), n_invalid=ctx.norm(group_bad.sum()))
        losses["trunc_offset_loss"] = w.trunc_offset * masked_sum(torch.log1p(err), outside) / ctx.norm(outside.sum())

        # -- uncertainty-weighted depth (4 or 7 branches) --------------------------------------------------------------
        z_soft = merge_depths(objects.depths, objects.log_sigmas, None if comp is None else comp.depths,
                              None if comp is None else comp.log_sigmas)[0]  # [B, M]
        losses["weighted_avg_depth_loss"] = w.weighted_avg_depth * masked_sum((z_soft - z_gt).abs(), mask) / n_obj

        # -- corners of the box built with the soft depth ----------------------------------------------------------
        height = objects.height
        center_img = out_to_img(gt("center") + off_pred, ctx.pad[:, None, :], o.down_ratio)  # [B, M, 2]
        c3d = ctx.calib.unproject(center_img[..., 0], center_img[..., 1], z_soft)  # [B, M, 3]
        loc_pred = c3d + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), -1)
        ry_pred = ry_from_alpha(decode_alpha(ori_cls, ori_off), c3d[..., 0], c3d[..., 2])
        corners_pred = box_corners(loc_pred, dims_pred, ry_pred)  # [B, M, 8, 3]
        corners_gt = box_corners(gt("location"), dims_gt, gt("ry"))
        per = (corners_pred - corners_gt).abs().sum(-1).mean(-1)  # [B, M]
        losses["corner_loss"] = w.corner * masked_sum(per, mask) / n_obj
        return losses

    # -- decode ---------------------------------------------------------------------------------------------------
    @classmethod
    def host_objects(cls, outputs: dict[str, Tensor], *, index: Tensor, classes: Tensor, pad: Tensor, P2: Tensor,
                     image_size: Tensor | None, options: DecodeOptions) -> HostObjects:
        """The contract record of the objects at ``index`` (``[B, N]``): see the module docstring."""
        o = options
        Wo = outputs["heatmap"].shape[-1]
        pix = index.to(torch.long)
        peak = pixel_xy(pix, Wo)  # [B, N, 2] out px

        def at(key: str) -> Tensor:
            return gather_at(outputs[key].float(), pix)

        B, N = pix.shape
        height = decode_dims(at("dims"), classes, o.dim_mean)[..., 0]  # [B, N]
        kp_img = out_to_img(peak[..., None, :] + at("keypoints").reshape(B, N, 10, 2),
                            pad.to(peak)[:, None, None, :], o.down_ratio)  # [B, N, 10, 2]
        calib = Calibration(P2.to(peak)[:, None])
        if o.released_semantics:  # the release's keypoint-depth denominator relu(h) + 1e-3
            z_key = clamp_depth(keypoint_depths_released(kp_img[..., 1], height, calib), o.depth_range)
        else:
            z_key = branch_depths(kp_img[..., 1], height, calib, y_ground=None, depth_range=o.depth_range)
        z_dir = decode_direct_depth(at("depth")[..., 0], o.depth_range)
        log_sig = torch.cat((at("depth_log_sigma"), at("keypoint_log_sigma")), dim=-1)  # [B, N, 4]
        seg_valid = None
        if image_size is not None:
            seg_valid = keypoint_group_visible(kp_img, image_size.to(pix.device)[:, None, :])
        return monoflex_objects(kp_img, height, torch.cat((z_dir[..., None], z_key), dim=-1), log_sig, seg_valid)

    @classmethod
    def peak_objects(cls, ctx: PeakContext) -> PeakObjects:
        o = ctx.options
        B, K = ctx.pix.shape
        Wo = ctx.outputs["heatmap"].shape[-1]
        Ho = ctx.outputs["heatmap"].shape[-2]
        objects = cls.host_objects(ctx.outputs, index=ctx.pix, classes=ctx.cls, pad=ctx.pad, P2=ctx.P2,
                                   image_size=ctx.image_size, options=o)
        groups_ok = objects.seg_valid  # [B, K, 3]
        dims = decode_dims(ctx.at("dims"), ctx.cls, o.dim_mean)  # [B, K, 3] (h, w, l)
        ltrb = F.relu(ctx.at("box2d"))  # [B, K, 4]
        box = torch.cat((ctx.peak - ltrb[..., :2], ctx.peak + ltrb[..., 2:]), dim=-1) * o.down_ratio
        box = box - ctx.pad[:, None, :].repeat(1, 1, 2)
        lim_hi = (ctx.image_size.to(box.dtype) - 1)[:, None, :].repeat(1, 1, 2)  # [B, 1, 4] (W-1, H-1, W-1, H-1)
        if o.released_semantics:  # the release clamps to the padded canvas size (spec §6.6, §9.3)
            canvas = torch.tensor([Wo * o.down_ratio - 1, Ho * o.down_ratio - 1], device=box.device, dtype=box.dtype)
            lim_hi = canvas.repeat(2).expand(B, 1, 4)
        return PeakObjects(
            objects=objects, own_valid=torch.cat((torch.ones_like(groups_ok[..., :1]), groups_ok), dim=-1),
            center_uv=out_to_img(ctx.peak + ctx.at("offset_3d"), ctx.pad[:, None, :], o.down_ratio),
            dims=dims, alpha=decode_alpha(ctx.at("ori_cls"), ctx.at("ori_offset")),
            box2d=torch.minimum(box.clamp(min=0), lim_hi), keypoints=objects_keypoints(ctx, o))


def objects_keypoints(ctx: PeakContext, o: DecodeOptions) -> Tensor:
    """The 10 keypoints ``[B, K, 10, 2]`` img px at the peaks."""
    B, K = ctx.pix.shape
    return out_to_img(ctx.peak[..., None, :] + ctx.at("keypoints").reshape(B, K, 10, 2),
                      ctx.pad[:, None, None, :], o.down_ratio)
