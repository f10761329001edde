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


def patches_at(x: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """The zero-padded 3x3 neighbourhoods of ``x [B, C, H, W]`` at flat pixels ``pix [B, P]`` (``y W + x``):
    ``[B, P, C * 9]``, ordered (c, ky, kx) like a flattened conv weight ``[O, C, 3, 3]``."""
    B, C, H, W = x.shape
    P = pix.shape[1]
    padded = F.pad(x, (1, 1, 1, 1)).reshape(B, C, (H + 2) * (W + 2))
    ys = torch.div(pix, W, rounding_mode="floor")  # [B, P]
    xs = pix - ys * W
    k = torch.arange(3, device=pix.device)
    idx = (ys[..., None, None] + k[:, None]) * (W + 2) + xs[..., None, None] + k  # [B, P, 3, 3] padded px
    window = padded.gather(2, idx.reshape(B, 1, P * 9).expand(B, C, P * 9))  # [B, C, P*9]
    return window.reshape(B, C, P, 9).transpose(1, 2).reshape(B, P, C * 9)


def pointwise(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 ``conv`` applied to per-pixel features ``x [B, P, C_in] -> [B, P, C_out]``."""
    return F.linear(x, conv.weight.flatten(1), conv.bias)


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

    def _folds(self) -> bool:
        bn = self.bn
        return not bn.training and bn.running_mean is not None and bn.running_var is not None

    def folded(self, names: tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference weights of the blocks ``names`` with BN folded in (per-channel scale and shift): conv
        weight ``[n*W, C, 3, 3]`` and bias ``[n*W]``, blocks in the order of ``names``."""
        if not self._folds():
            raise MonocdError("FusedStems.folded needs eval mode (BN running statistics)")
        bn = self.bn
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # [N*W]
        weight = self.conv.weight * scale.view(-1, 1, 1, 1)  # [N*W, C, 3, 3]
        bias = bn.bias - bn.running_mean * scale  # [N*W]
        if tuple(names) == self.names:
            return weight, bias
        blocks = [self.index(n) for n in names]
        return torch.cat([weight[b] for b in blocks]), torch.cat([bias[b] for b in blocks])

    def dense(self, x: torch.Tensor, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """Eval mode: only the stems ``names`` over the whole map, ``[B, C, H, W] -> name: [B, W, H, W]``."""
        weight, bias = self.folded(names)
        y = F.leaky_relu(F.conv2d(x, weight, bias, padding=1), LEAKY_SLOPE, inplace=True)  # [B, n*W, H, W]
        return dict(zip(names, torch.split(y, self.width, dim=1)))

    def at(self, x: torch.Tensor, pix: torch.Tensor, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """Eval mode: the stems ``names`` at flat pixels ``pix [B, P]`` only, ``name: [B, P, W]``, equal to
        the dense stems read there. The convolution at P pixels is one matmul over their 3x3 neighbourhoods
        (:func:`patches_at`): the exported graph computes the per-object heads only at the K peaks."""
        weight, bias = self.folded(names)
        y = F.linear(patches_at(x, pix), weight.flatten(1), bias)  # [B, P, n*W]
        y = F.leaky_relu(y, LEAKY_SLOPE)
        return dict(zip(names, torch.split(y, self.width, dim=-1)))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:  # [B, C, H, W] -> name: [B, W, H, W]
        bn = self.bn
        if self.fused:
            if self._folds():
                # Inference: BN folded into the conv, one pass less over the largest tensor of the network.
                return self.dense(x, self.names)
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
        out = {"horizon": self._horizon(features, stems)}  # [B, 1, H, W]
        if self.comp_out is not None:
            out["comp_log_sigma"] = self.comp_out(stems["comp_log_sigma"])  # [B, G, H, W]
        return out

    def _horizon(self, features: torch.Tensor, stems: dict[str, torch.Tensor] | None) -> torch.Tensor:
        if self.horizon_profile == "released":
            return self.horizon_out(stems["horizon"])  # [B, 1, H, W]
        return self.paper_horizon(features)  # [B, 1, H, W]

    def horizon_map(self, features: torch.Tensor, host_stems: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Eval mode: the horizon logits ``[B, 1, H, W]`` alone, equal to ``forward``'s (the released profile's
        stem from the branch's own stems, or the host's dense ``host_stems["horizon"]``)."""
        if self.horizon_profile == "released" and self.stems is not None:
            host_stems = self.stems.dense(features, ("horizon",))
        return self._horizon(features, host_stems)

    def comp_at(self, features: torch.Tensor, pix: torch.Tensor,
                host_at: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Eval mode: ``comp_log_sigma`` at flat pixels ``pix [B, K]`` only, ``[B, K, G]`` (empty for the
        horizon-only control); the stem from the branch's own stems or the host's (``host_at``)."""
        if self.comp_out is None:
            return {}
        at = self.stems.at(features, pix, ("comp_log_sigma",)) if self.stems is not None else host_at
        return {"comp_log_sigma": pointwise(self.comp_out, at["comp_log_sigma"])}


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
        return (self.fuse(self.heatmap, cls_feature, heatmap, edge_indices, edge_len),
                self.fuse(self.offset, offset_feature, offset, edge_indices, edge_len))

    @staticmethod
    def loop_pixels(edge_indices: torch.Tensor, width: int) -> torch.Tensor:
        """Flat output pixels ``[B, E]`` of the border loop ``edge_indices [B, E, 2]`` (x, y)."""
        return edge_indices[..., 1].long() * width + edge_indices[..., 0].long()

    @staticmethod
    def correction(branch: nn.Sequential, loop_feature: torch.Tensor, edge_len: torch.Tensor) -> torch.Tensor:
        """``branch`` along the loop, ``[B, Wc, E] -> [B, out, E]``, zero on the padding slots."""
        e = loop_feature.shape[-1]
        valid = torch.arange(e, device=loop_feature.device)[None] < edge_len.to(loop_feature.device)[:, None]
        return branch(loop_feature) * valid[:, None].to(loop_feature.dtype)  # [B, out, E]

    def fuse(self, branch: nn.Sequential, feature: torch.Tensor, raw: torch.Tensor, edge_indices: torch.Tensor,
             edge_len: torch.Tensor) -> torch.Tensor:
        """``raw [B, c, H, W]`` plus ``branch``'s correction from ``feature [B, Wc, H, W]`` on the loop."""
        b, wc, h, w = feature.shape
        e = edge_indices.shape[1]
        if e == 0:
            return raw
        idx = self.loop_pixels(edge_indices, w)  # [B, E]
        loop = feature.reshape(b, wc, h * w).gather(2, idx[:, None].expand(b, wc, e))  # [B, Wc, E]
        delta = self.correction(branch, loop, edge_len).to(raw.dtype)  # [B, c, E]
        c = raw.shape[1]
        return raw.reshape(b, c, h * w).scatter_add(2, idx[:, None].expand(b, c, e), delta).view(b, c, h, w)

    def offset_at(self, offset_stems: FusedStems, features: torch.Tensor, pix: torch.Tensor,
                  edge_indices: torch.Tensor, edge_len: torch.Tensor) -> torch.Tensor:
        """Eval mode: the 3D offset's correction at flat pixels ``pix [B, K]``, ``[B, K, 2]``: the offset stem
        computed on the loop only (``offset_stems.at``), the branch along it, and each loop slot's correction
        summed onto the pixels it lies on (what ``fuse``'s scatter-add leaves there)."""
        e = edge_indices.shape[1]
        if e == 0:
            return pix.new_zeros((*pix.shape, 2), dtype=features.dtype)
        idx = self.loop_pixels(edge_indices, features.shape[-1])  # [B, E]
        loop = offset_stems.at(features, idx, ("offset_3d",))["offset_3d"].transpose(1, 2)  # [B, Wc, E]
        delta = self.correction(self.offset, loop, edge_len)  # [B, 2, E]
        on_loop = (pix[:, :, None] == idx[:, None, :]).to(delta.dtype)  # [B, K, E]
        return on_loop @ delta.transpose(1, 2)  # [B, K, 2]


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
            self._check_edges(edge_indices, edge_len)
            out["heatmap"], out["offset_3d"] = self.edge_fusion(
                stems["cls"], stems["offset_3d"], out["heatmap"], out["offset_3d"], edge_indices, edge_len
            )
        if self.complementary is not None:
            out.update(self.complementary(features, stems if self.complementary.stems is None else None))
        return out

    #: the outputs :meth:`dense_maps` computes over the whole map (the peak search and the horizon fit read them)
    DENSE_KEYS: tuple[str, ...] = ("heatmap", "horizon")

    def dense_maps(
        self,
        features: torch.Tensor,  # [B, 64, Ho, Wo]
        edge_indices: torch.Tensor | None = None,  # [B, E, 2] int64
        edge_len: torch.Tensor | None = None,  # [B] int64
    ) -> dict[str, torch.Tensor]:
        """Eval mode: only the outputs of :attr:`DENSE_KEYS` (``heatmap``, edge fused, and ``horizon`` with the
        complementary branch), equal to :meth:`forward`'s; 2 of the 11 released stems instead of all."""
        names = tuple(n for n in ("cls", "horizon") if n in self.stems.names)
        stems = self.stems.dense(features, names)
        heatmap = self.cls_out(stems["cls"])  # [B, C, Ho, Wo]
        if self.edge_fusion is not None:
            self._check_edges(edge_indices, edge_len)
            heatmap = self.edge_fusion.fuse(self.edge_fusion.heatmap, stems["cls"], heatmap, edge_indices, edge_len)
        out = {"heatmap": heatmap}
        if self.complementary is not None:
            out["horizon"] = self.complementary.horizon_map(features, stems)  # [B, 1, Ho, Wo]
        return out

    def maps_at(
        self,
        features: torch.Tensor,  # [B, 64, Ho, Wo]
        pix: torch.Tensor,  # [B, K] int64 flat output pixels
        edge_indices: torch.Tensor | None = None,  # [B, E, 2] int64
        edge_len: torch.Tensor | None = None,  # [B] int64
    ) -> dict[str, torch.Tensor]:
        """Eval mode: every output of :meth:`forward` but :attr:`DENSE_KEYS`, computed at ``pix`` only:
        ``key: [B, K, ch]``, equal to ``gather_at(forward(...)[key], pix)`` (the 3D offset's edge correction
        from its stem on the border loop). The exported graph's per-object heads
        (:class:`monocd.deploy.export.PeakGraph`): about 80 of the released network's 198 GFLOPs less."""
        names = tuple(n for n in self.stems.names if n not in ("cls", "horizon"))
        at = self.stems.at(features, pix, names)  # name: [B, K, W]
        out = {key: pointwise(conv, at[self.group_of[key]]) for key, conv in self.outputs.items()}
        if self.edge_fusion is not None:
            self._check_edges(edge_indices, edge_len)
            out["offset_3d"] = out["offset_3d"] + self.edge_fusion.offset_at(self.stems, features, pix, edge_indices,
                                                                             edge_len)
        if self.complementary is not None:
            out.update(self.complementary.comp_at(features, pix, at))
        return out

    def _check_edges(self, edge_indices: torch.Tensor | None, edge_len: torch.Tensor | None) -> None:
        if edge_indices is None or edge_len is None:
            raise MonocdError("edge fusion is enabled: forward needs edge_indices and edge_len (spec §2.6)")
