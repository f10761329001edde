"""Prediction heads on the neck's 64-channel stride-4 map (spec §3.2-3.5).

Every branch is "3x3 conv (no bias) + BN + LeakyReLU(0.01)" (the release's InPlaceABN) followed by 1x1
output convs. The 3x3 "stems" of all branches read the same input, so :class:`FusedStems` computes them
as ONE convolution with ``N * head_conv`` output channels and splits the result: the same numbers as N
separate convolutions (``fused=False`` computes them separately, for checking and for the benchmark),
but one large GEMM instead of N small ones.

- :class:`MonoFlexHead` is the CenterNet/MonoFlex host: class heatmap (bias -log 99), the 8 regression
  groups of spec §3.2 (the released channel grouping; orientation classes and offsets share a group),
  and edge fusion for truncated objects (:class:`EdgeFusion`, spec §3.4).
- :class:`ComplementaryBranch` is MonoCD's addition, a separate module so that other CenterNet-style
  hosts can carry it: the horizon heatmap head (profiles ``paper`` / ``released``) and the log sigmas of
  the three complementary depths. Its 3x3 stems may live in the host's fused stem (``own_stems=False``)
  or in its own.

Outputs are raw pre-activation maps named as in ``docs/interfaces.md`` ("Network output"). Dimensions
are ordered (h, w, l) (the release's (l, h, w) rows are permuted by the converter).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from monocd.errors import MonocdError

HORIZON_PROFILES = ("paper", "released")
HEATMAP_PRIOR = 0.01
HEATMAP_BIAS = -math.log(1.0 / HEATMAP_PRIOR - 1.0)  # -log(99): sigmoid(bias) = 0.01 at init
LEAKY_SLOPE = 0.01

# Regression groups of the host in the release's order: (stem name, ((output key, channels), ...)).
LOCAL_GROUPS: tuple[tuple[str, tuple[tuple[str, int], ...]], ...] = (
    ("box2d", (("box2d", 4),)),
    ("offset_3d", (("offset_3d", 2),)),
    ("keypoints", (("keypoints", 20),)),
    ("keypoint_log_sigma", (("keypoint_log_sigma", 3),)),
    ("dims", (("dims", 3),)),
    ("orientation", (("ori_cls", 8), ("ori_offset", 8))),
    ("depth", (("depth", 1),)),
    ("depth_log_sigma", (("depth_log_sigma", 1),)),
)
UNCERTAINTY_KEYS = ("keypoint_log_sigma", "depth_log_sigma", "comp_log_sigma")


def _output_conv(in_channels: int, out_channels: int, key: str) -> nn.Conv2d:
    """1x1 output conv with the release's init: zero bias, small xavier weights for the log sigmas."""
    conv = nn.Conv2d(in_channels, out_channels, 1, bias=True)
    if key in UNCERTAINTY_KEYS:
        nn.init.xavier_normal_(conv.weight, gain=0.01)
    nn.init.zeros_(conv.bias)
    return conv


class FusedStems(nn.Module):
    """N parallel "3x3 conv (no bias) + BN + LeakyReLU" branches on one input, as one convolution.

    Parameters are those of the N branches stacked along the output channels in the order of
    ``names``: ``conv.weight [N*W, C, 3, 3]``, ``bn.* [N*W]``. BN is per channel, so fusing changes no
    number. In eval mode the BN is folded into the conv. ``fused = False`` runs N convolutions and N
    batch norms on slices of the same parameters (the release's computation).
    """

    def __init__(self, in_channels: int, width: int, names: tuple[str, ...]) -> None:
        super().__init__()
        if len(set(names)) != len(names) or not names:
            raise MonocdError(f"stem names must be unique and non-empty, got {names}")
        self.names = tuple(names)
        self.width = width
        self.fused = True
        self.conv = nn.Conv2d(in_channels, len(names) * width, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(len(names) * width, momentum=0.1)

    def index(self, name: str) -> slice:
        i = self.names.index(name)
        return slice(i * self.width, (i + 1) * self.width)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:  # [B, C, H, W] -> name: [B, W, H, W]
        bn = self.bn
        if self.fused:
            if not bn.training and bn.running_mean is not None and bn.running_var is not None:
                # Inference: fold BN into the conv (per-channel scale and shift), one pass less over the
                # largest tensor of the network.
                scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # [N*W]
                y = F.conv2d(x, self.conv.weight * scale.view(-1, 1, 1, 1), bn.bias - bn.running_mean * scale,
                             padding=1)
                y = F.leaky_relu(y, LEAKY_SLOPE, inplace=True)  # [B, N*W, H, W]
            else:
                y = F.leaky_relu(bn(self.conv(x)), LEAKY_SLOPE)  # [B, N*W, H, W]
            return dict(zip(self.names, torch.split(y, self.width, dim=1)))
        use_batch_stats = bn.training or bn.running_mean is None
        if bn.training and bn.num_batches_tracked is not None:
            bn.num_batches_tracked.add_(1)
        out: dict[str, torch.Tensor] = {}
        for name in self.names:
            s = self.index(name)
            y = F.conv2d(x, self.conv.weight[s], padding=1)
            y = F.batch_norm(
                y,
                bn.running_mean[s] if bn.running_mean is not None else None,
                bn.running_var[s] if bn.running_var is not None else None,
                bn.weight[s],
                bn.bias[s],
                use_batch_stats,
                bn.momentum if bn.momentum is not None else 0.0,
                bn.eps,
            )
            out[name] = F.leaky_relu(y, LEAKY_SLOPE)
        return out


class PaperHorizonHead(nn.Module):
    """Horizon head as the paper describes it: 2 x (3x3 conv, dilation 2, BN, ReLU) + 1x1 output."""

    def __init__(self, in_channels: int, head_conv: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, head_conv, 3, padding=2, dilation=2, bias=False),
            nn.BatchNorm2d(head_conv, momentum=0.1),
            nn.ReLU(inplace=True),
            nn.Conv2d(head_conv, head_conv, 3, padding=2, dilation=2, bias=False),
            nn.BatchNorm2d(head_conv, momentum=0.1),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(head_conv, 1, 1, bias=True)
        nn.init.constant_(self.out.bias, HEATMAP_BIAS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, 64, H, W] -> [B, 1, H, W]
        return self.out(self.body(x))


class ComplementaryBranch(nn.Module):
    """MonoCD's complementary-depth branch: horizon heatmap logits and ``num_depths`` complementary-depth log
    sigmas (3 for MonoFlex's keypoint groups, 1 for a host that gives only its 3D centre, 0 for the
    horizon-only control: the horizon head alone).

    ``stem_names`` are the 3x3 stems it needs (the horizon stem only in the ``released`` profile, whose
    horizon head is one 3x3 conv + BN + LeakyReLU like every other branch). A host that fuses its stems
    includes these names and passes the results to :meth:`forward`; with ``own_stems=True`` the branch
    computes them itself and ``forward(features)`` needs nothing from the host.
    """

    def __init__(
        self, in_channels: int, head_conv: int, horizon_profile: str = "paper", own_stems: bool = False,
        num_depths: int = 3,
    ) -> None:
        super().__init__()
        if num_depths < 0:
            raise MonocdError(f"ComplementaryBranch: num_depths must be >= 0, got {num_depths}")
        self.num_depths = num_depths
        if horizon_profile not in HORIZON_PROFILES:
            raise MonocdError(f"horizon_profile must be one of {HORIZON_PROFILES}, got {horizon_profile!r}")
        self.horizon_profile = horizon_profile
        self.stem_names: tuple[str, ...] = ("comp_log_sigma",) if num_depths else ()
        if horizon_profile == "released":
            self.stem_names += ("horizon",)
            self.horizon_out = nn.Conv2d(head_conv, 1, 1, bias=True)
            nn.init.constant_(self.horizon_out.bias, HEATMAP_BIAS)
        else:
            self.paper_horizon = PaperHorizonHead(in_channels, head_conv)
        self.comp_out = _output_conv(head_conv, num_depths, "comp_log_sigma") if num_depths else None
        self.stems = FusedStems(in_channels, head_conv, self.stem_names) if own_stems and self.stem_names else None

    def forward(
        self, features: torch.Tensor, stems: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        if self.stems is not None:
            stems = self.stems(features)
        if stems is None and self.stem_names:
            raise MonocdError("ComplementaryBranch built with own_stems=False needs the host's stems")
        if self.horizon_profile == "released":
            horizon = self.horizon_out(stems["horizon"])  # [B, 1, H, W]
        else:
            horizon = self.paper_horizon(features)  # [B, 1, H, W]
        out = {"horizon": horizon}
        if self.comp_out is not None:
            out["comp_log_sigma"] = self.comp_out(stems["comp_log_sigma"])  # [B, G, H, W]
        return out


def _edge_branch(channels: int, out_channels: int) -> nn.Sequential:
    # Index layout (0 conv, 1 BN, 2 no activation, 3 output conv) as in the release, for the converter.
    return nn.Sequential(
        nn.Conv1d(channels, channels, 3, padding=1, padding_mode="replicate"),
        nn.BatchNorm1d(channels, momentum=0.1),
        nn.Identity(),
        nn.Conv1d(channels, out_channels, 1),
    )


class EdgeFusion(nn.Module):
    """Learned corrections for the pixels on the border of the valid image region (spec §3.4).

    The class-stem and offset-stem features are read at the border loop ``edge_indices`` (integer (x, y)
    output pixels, so a gather is the exact equivalent of the release's ``grid_sample`` at pixel
    centres), run through a 1-D conv branch each along the loop, and added to the heatmap logits and
    the raw 3D offset at the first ``edge_len`` loop slots of each image. The padding slots (pixel
    (0, 0)) take part in the Conv1d / BN1d like in the release, and are masked out of the addition.
    """

    def __init__(self, head_conv: int, num_classes: int) -> None:
        super().__init__()
        self.heatmap = _edge_branch(head_conv, num_classes)
        self.offset = _edge_branch(head_conv, 2)

    def forward(
        self,
        cls_feature: torch.Tensor,  # [B, Wc, H, W]
        offset_feature: torch.Tensor,  # [B, Wc, H, W]
        heatmap: torch.Tensor,  # [B, C, H, W] logits
        offset: torch.Tensor,  # [B, 2, H, W] raw
        edge_indices: torch.Tensor,  # [B, E, 2] int64 (x, y) out px
        edge_len: torch.Tensor,  # [B] int64
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, wc, h, w = cls_feature.shape
        e = edge_indices.shape[1]
        if e == 0:
            return heatmap, offset
        idx = edge_indices[..., 1].long() * w + edge_indices[..., 0].long()  # [B, E]
        cls_edge = cls_feature.reshape(b, wc, h * w).gather(2, idx[:, None].expand(b, wc, e))  # [B, Wc, E]
        off_edge = offset_feature.reshape(b, wc, h * w).gather(2, idx[:, None].expand(b, wc, e))  # [B, Wc, E]
        valid = torch.arange(e, device=idx.device)[None] < edge_len.to(idx.device)[:, None]  # [B, E]
        d_heat = self.heatmap(cls_edge) * valid[:, None].to(heatmap.dtype)  # [B, C, E]
        d_off = self.offset(off_edge) * valid[:, None].to(offset.dtype)  # [B, 2, E]
        c = heatmap.shape[1]
        heatmap = heatmap.reshape(b, c, h * w).scatter_add(2, idx[:, None].expand(b, c, e), d_heat.to(heatmap.dtype))
        offset = offset.reshape(b, 2, h * w).scatter_add(2, idx[:, None].expand(b, 2, e), d_off.to(offset.dtype))
        return heatmap.view(b, c, h, w), offset.view(b, 2, h, w)


class MonoFlexHead(nn.Module):
    """Class heatmap + local regression groups (+ edge fusion), optionally carrying MonoCD's branch.

    ``forward(features, edge_indices, edge_len)`` returns the raw maps of ``docs/interfaces.md``;
    with ``complementary`` set (a :class:`ComplementaryBranch`) also ``horizon`` and ``comp_log_sigma``.
    """

    def __init__(
        self,
        in_channels: int = 64,
        num_classes: int = 1,
        head_conv: int = 256,
        edge_fusion: bool = True,
        complementary: ComplementaryBranch | None = None,
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.head_conv = head_conv
        self.complementary = complementary
        extra = complementary.stem_names if complementary is not None and complementary.stems is None else ()
        self.stems = FusedStems(in_channels, head_conv, ("cls",) + tuple(g for g, _ in LOCAL_GROUPS) + extra)
        self.cls_out = nn.Conv2d(head_conv, num_classes, 1, bias=True)
        nn.init.constant_(self.cls_out.bias, HEATMAP_BIAS)
        self.outputs = nn.ModuleDict(
            {key: _output_conv(head_conv, ch, key) for _, outs in LOCAL_GROUPS for key, ch in outs}
        )
        self.group_of = {key: g for g, outs in LOCAL_GROUPS for key, _ in outs}
        self.edge_fusion = EdgeFusion(head_conv, num_classes) if edge_fusion else None

    def forward(
        self,
        features: torch.Tensor,  # [B, 64, Ho, Wo]
        edge_indices: torch.Tensor | None = None,  # [B, E, 2] int64
        edge_len: torch.Tensor | None = None,  # [B] int64
    ) -> dict[str, torch.Tensor]:
        stems = self.stems(features)
        out = {"heatmap": self.cls_out(stems["cls"])}  # [B, C, Ho, Wo]
        for key, conv in self.outputs.items():
            out[key] = conv(stems[self.group_of[key]])
        if self.edge_fusion is not None:
            if edge_indices is None or edge_len is None:
                raise MonocdError("edge fusion is enabled: forward needs edge_indices and edge_len (spec §2.6)")
            out["heatmap"], out["offset_3d"] = self.edge_fusion(
                stems["cls"], stems["offset_3d"], out["heatmap"], out["offset_3d"], edge_indices, edge_len
            )
        if self.complementary is not None:
            out.update(self.complementary(features, stems if self.complementary.stems is None else None))
        return out
