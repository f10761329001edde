"""The MonoFlex host (Zhang et al., CVPR 2021) as MonoCD carries it (spec §3-§6).

Heads: :class:`~monocd.models.heads.MonoFlexHead` (class heatmap, 2D box, 3D offset, 10 keypoints, 3
keypoint-depth sigmas, dims, MultiBin orientation, direct depth + sigma, edge fusion). Losses:
:func:`monocd.models.losses.compute_losses`; decode: :func:`monocd.models.decode.decode`; targets:
:func:`monocd.data.targets.encode_targets`. Contract (:class:`HostObjects`): D = 4 depths (direct, keypoint
centre, corners 0/2, corners 1/3), S = 5 vertical segments (keypoints 8/9, 0/4, 2/6, 1/5, 3/7) in G = 3
groups, ``y_glo`` at the bottom-centre keypoint 8.

State-dict keys and numbers are those of the former ``MonoCD.heads`` (converter parity holds).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor

from monocd.data.targets import encode_targets as _encode_targets
from monocd.models.complementary import ComplementaryBranch, HostObjects, out_to_img
from monocd.models.decode import (
    branch_depths,
    decode,
    decode_dims,
    decode_direct_depth,
    gather_at,
    keypoint_group_visible,
    monoflex_objects,
    pixel_xy,
)
from monocd.models.heads import MonoFlexHead
from monocd.models.losses import compute_losses


class MonoFlexHost(MonoFlexHead):
    """MonoFlex heads + losses + decode behind the host contract (:mod:`monocd.models.hosts.base`)."""

    name: ClassVar[str] = "monoflex"
    num_comp_depths: ClassVar[int] = 3
    fuses_complementary_stems: ClassVar[bool] = True
    branch_names: ClassVar[tuple[str, ...]] = ("direct", "key_center", "key_02", "key_13")
    comp_branch_names: ClassVar[tuple[str, ...]] = ("comp_center", "comp_02", "comp_13")
    target_keys: ClassVar[tuple[str, ...]] = (
        "heatmap", "horizon_heatmap", "mask", "cls", "center", "offset_3d", "trunc", "box2d_ltrb", "box2d_valid",
        "keypoints", "keypoint_vis", "depth_valid", "dims", "location", "depth", "ry", "ori_bin", "ori_offset",
        "P2", "pad", "image_size", "ground_plane")

    def __init__(
        self,
        *,
        in_channels: int = 64,
        num_classes: int = 1,
        head_conv: int = 256,
        complementary: ComplementaryBranch | None = None,
        edge_fusion: bool = True,
    ) -> None:
        super().__init__(in_channels, num_classes, head_conv, edge_fusion=edge_fusion, complementary=complementary)

    #: :func:`monocd.models.losses.compute_losses` (pure; ``complementary`` is an explicit keyword)
    losses = staticmethod(compute_losses)
    #: :func:`monocd.models.decode.decode` (pure; 7 or 4 branches)
    decode = staticmethod(decode)

    @staticmethod
    def host_objects(
        outputs: dict[str, Tensor],
        *,
        index: Tensor,  # [B, N] flat output pixels
        cls: Tensor,  # [B, N]
        pad: Tensor,  # [B, 2]
        dim_mean: Tensor,  # [C, 3]
        down_ratio: int = 4,
        P2: Tensor | None = None,  # [B, 3, 4] (needed for the keypoint depths)
        image_size: Tensor | None = None,  # [B, 2] (W, H): gives seg_valid
        depth_range: tuple[float, float] = (0.1, 100.0),
        uncertainty_range: tuple[float, float] | None = None,
    ) -> HostObjects:
        """The contract record of the objects at ``index`` (``[B, N]``): see the module docstring."""
        from monocd.geometry import Calibration

        if P2 is None:
            raise ValueError("MonoFlexHost.host_objects needs P2 for the keypoint depths")
        Wo = outputs["heatmap"].shape[-1]
        pix = index.to(torch.long)
        peak = pixel_xy(pix, Wo)  # [B, N, 2] out px

        def at(key: str) -> Tensor:
            return gather_at(outputs[key].float(), pix)

        B, N = pix.shape
        height = decode_dims(at("dims"), cls, dim_mean)[..., 0]  # [B, N]
        kp_img = out_to_img(peak[..., None, :] + at("keypoints").reshape(B, N, 10, 2),
                            pad.to(peak)[:, None, None, :], down_ratio)  # [B, N, 10, 2]
        calib = Calibration(P2.to(peak)[:, None])
        z_key = branch_depths(kp_img[..., 1], height, calib, y_ground=None, depth_range=depth_range)
        z_dir = decode_direct_depth(at("depth")[..., 0], depth_range)
        log_sig = torch.cat((at("depth_log_sigma"), at("keypoint_log_sigma")), dim=-1)  # [B, N, 4]
        if uncertainty_range is not None:
            log_sig = log_sig.clamp(*uncertainty_range)
        seg_valid = None
        if image_size is not None:
            seg_valid = keypoint_group_visible(kp_img, image_size.to(pix.device)[:, None, :])
        return monoflex_objects(kp_img, height, torch.cat((z_dir[..., None], z_key), dim=-1), log_sig, seg_valid)

    encode_targets = staticmethod(_encode_targets)
