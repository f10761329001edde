"""DLA-34 up-sampling neck (DLAUp + IDAUp, spec §3.1): six backbone levels -> one 64-channel stride-4 map.

Iterative deep aggregation: a deeper map is projected to the shallower map's width, up-sampled by a
depthwise transposed convolution (bilinear-initialised, trainable), added to the shallower map and
merged by a "node" convolution. Every projection and node is a :class:`ConvBlock`: a 3x3 modulated
deformable convolution (``kind='dcn'``, the release) or a plain 3x3 convolution (``kind='plain'``: ONNX
export and fast CPU training), followed by BN and ReLU.

A DCN block at initialisation (zero offsets, mask sigmoid(0) = 0.5, zero bias) equals a plain block whose
conv weights are half the DCN weights; ``tests/models/test_neck.py`` checks the whole neck that way.

Module names (``dla_up.ida_{i}.{proj,up,node}_{j}``, ``ida_up.*``) mirror the release so that
:mod:`monocd.models.convert` maps it one to one.
"""

from __future__ import annotations

import torch
from torch import nn

from monocd.errors import MonocdError
from monocd.models.dcn import ModulatedDeformConv2d

NECK_KINDS = ("dcn", "plain")


def bilinear_kernel(size: int) -> torch.Tensor:  # [size, size]
    """The separable bilinear interpolation kernel that makes a stride size/2 transposed conv up-sample."""
    factor = (size + 1) // 2
    centre = factor - 1 if size % 2 == 1 else factor - 0.5
    t = torch.arange(size, dtype=torch.float64)
    profile = 1.0 - (t - centre).abs() / factor  # [size]
    return (profile[:, None] * profile[None, :]).float()


class ConvBlock(nn.Module):
    """3x3 conv (deformable or plain, with bias) + BN + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kind: str = "dcn", dcn_impl: str = "auto") -> None:
        super().__init__()
        if kind not in NECK_KINDS:
            raise MonocdError(f"neck must be one of {NECK_KINDS}, got {kind!r}")
        if kind == "dcn":
            self.conv: nn.Module = ModulatedDeformConv2d(in_channels, out_channels, 3, padding=1, impl=dcn_impl)
        else:
            self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=True)
        self.bn = nn.BatchNorm2d(out_channels, momentum=0.1)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class IDAUp(nn.Module):
    """Merges maps ``layers[start:]`` (widths ``in_channels``) into ``out_channels``, deepest last.

    For i = 1..n-1: ``layers[start+i] = node_i(up_i(proj_i(layers[start+i])) + layers[start+i-1])``, where
    ``up_factors[i]`` is the stride ratio between map i and map 0 of this group. Works in place on the
    list, like the release, because DLAUp reads the intermediate results back.
    """

    def __init__(
        self,
        out_channels: int,
        in_channels: list[int],
        up_factors: list[int],
        kind: str = "dcn",
        dcn_impl: str = "auto",
    ) -> None:
        super().__init__()
        self.n = len(in_channels)
        for i in range(1, self.n):
            f = int(up_factors[i])
            setattr(self, f"proj_{i}", ConvBlock(in_channels[i], out_channels, kind, dcn_impl))
            up = nn.ConvTranspose2d(
                out_channels, out_channels, 2 * f, stride=f, padding=f // 2, groups=out_channels, bias=False
            )
            with torch.no_grad():
                up.weight.copy_(bilinear_kernel(2 * f).expand_as(up.weight))
            setattr(self, f"up_{i}", up)
            setattr(self, f"node_{i}", ConvBlock(out_channels, out_channels, kind, dcn_impl))

    def forward(self, layers: list[torch.Tensor], start: int) -> None:
        for i in range(1, self.n):
            j = start + i
            up = getattr(self, f"up_{i}")(getattr(self, f"proj_{i}")(layers[j]))
            layers[j] = getattr(self, f"node_{i}")(up + layers[j - 1])


class DLAUp(nn.Module):
    """Cascade of IDAUp modules over levels ``first_level..`` (spec §3.1).

    ``ida_0`` merges the two deepest levels, ``ida_1`` the three deepest, ...; returns the maps
    ``[out@s(first), ..., out@s(last-1), deepest level unchanged]``, shallowest first.
    """

    def __init__(self, channels: list[int], kind: str = "dcn", dcn_impl: str = "auto") -> None:
        super().__init__()
        n = len(channels)
        in_channels = list(channels)
        scales = [2**i for i in range(n)]
        for i in range(n - 1):
            j = n - 2 - i  # the shallowest level of this IDAUp
            factors = [s // scales[j] for s in scales[j:]]
            setattr(self, f"ida_{i}", IDAUp(channels[j], in_channels[j:], factors, kind, dcn_impl))
            # After ida_i, levels j+1.. hold maps of width channels[j] at level j's stride.
            scales[j + 1 :] = [scales[j]] * (n - j - 1)
            in_channels[j + 1 :] = [channels[j]] * (n - j - 1)
        self.n = n

    def forward(self, layers: list[torch.Tensor]) -> list[torch.Tensor]:
        layers = list(layers)
        out = [layers[-1]]
        for i in range(self.n - 1):
            getattr(self, f"ida_{i}")(layers, self.n - 2 - i)
            out.insert(0, layers[-1])
        return out


class DLANeck(nn.Module):
    """DLAUp over backbone levels ``first_level..`` plus the final IDAUp down to ``last_level`` (exclusive).

    Input: the six DLA-34 levels (strides 1..32); output: ``[B, channels[first_level], H/4, W/4]``.
    """

    def __init__(
        self,
        in_channels: tuple[int, ...] = (16, 32, 64, 128, 256, 512),
        first_level: int = 2,
        last_level: int = 5,
        kind: str = "dcn",
        dcn_impl: str = "auto",
    ) -> None:
        super().__init__()
        if kind not in NECK_KINDS:
            raise MonocdError(f"neck must be one of {NECK_KINDS}, got {kind!r}")
        self.kind = kind
        self.first_level = first_level
        self.last_level = last_level
        chans = list(in_channels[first_level:])
        self.dla_up = DLAUp(chans, kind, dcn_impl)
        n_out = last_level - first_level
        self.out_channels = chans[0]
        self.ida_up = IDAUp(chans[0], chans[:n_out], [2**i for i in range(n_out)], kind, dcn_impl)

    def forward(self, levels: list[torch.Tensor]) -> torch.Tensor:  # -> [B, 64, H/4, W/4]
        x = self.dla_up(levels[self.first_level :])
        y = x[: self.last_level - self.first_level]
        self.ida_up(y, 0)
        return y[-1]
