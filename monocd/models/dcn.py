"""Modulated deformable convolution (DCNv2) on top of stock PyTorch.

The released network used the DCNv2 CUDA extension, which no longer builds on current PyTorch. Its
mathematics: for every output pixel p and kernel tap k,

    y(p) = sum_k  w_k * x(p + p_k + dp_k(p)) * m_k(p)  + b

with the offsets ``dp`` and the mask ``m = sigmoid(.)`` predicted by a 3x3 conv (27 channels for a 3x3
kernel: 18 offsets laid out as interleaved (dy, dx) per tap, then 9 mask logits) that starts at zero, so
at initialisation the layer is a plain convolution scaled by sigmoid(0) = 0.5.

Three implementations of the same operator (``dcn_impl``):

- ``torchvision``: :func:`torchvision.ops.deform_conv2d` (same offset layout and mask semantics as
  DCNv2). The reference, and the better kernel on CUDA.
- ``gather`` (:func:`deform_conv2d_gather`): bilinear sampling as weighted gathers of rows of a
  channels-last table (``F.embedding_bag``), the mask folded into the weights, then one matrix product.
  The fastest on CPU (several times torchvision's CPU kernel at the neck's sizes), equal to ~1e-6.
- ``grid_sample`` (:func:`deform_conv2d_grid_sample`): the K taps sampled with one bilinear
  :func:`torch.nn.functional.grid_sample` call (zero padding is exactly torchvision's out-of-image
  rule), times the mask, then one contraction with the weights; equal to ~1e-5 (the coordinate
  normalisation rounds). Kept as a second, independent formulation.

When the layer narrows (C > O), ``gather`` and ``grid_sample`` first project the input to the O outputs
of every tap and sample those (the same sum in another order, fewer samples).

``auto`` picks ``gather`` for CPU tensors and ``torchvision`` otherwise. The layer always computes in
float32, also under autocast, because sampling positions in half precision lose sub-pixel accuracy.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import deform_conv2d as tv_deform_conv2d

from monocd.errors import MonocdError

DCN_IMPLS = ("torchvision", "grid_sample", "gather", "auto")


def _check_shapes(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
                  padding: int, dilation: int) -> tuple[int, ...]:
    """``(b, c, h, w, o, kh, kw, k, ho, wo)`` of a stride-1 deformable conv; mismatches raise MonocdError."""
    b, c, h, w = x.shape
    o, c_w, kh, kw = weight.shape
    if c_w != c:
        raise MonocdError(f"deformable conv: input has {c} channels, weight expects {c_w}")
    k = kh * kw
    ho = h + 2 * padding - dilation * (kh - 1)
    wo = w + 2 * padding - dilation * (kw - 1)
    if offset.shape != (b, 2 * k, ho, wo) or mask.shape != (b, k, ho, wo):
        raise MonocdError(
            f"deformable conv: offset {tuple(offset.shape)} / mask {tuple(mask.shape)} do not match "
            f"{(b, 2 * k, ho, wo)} / {(b, k, ho, wo)}"
        )
    return b, c, h, w, o, kh, kw, k, ho, wo


def deform_conv2d_grid_sample(
    x: torch.Tensor,  # [B, C, H, W]
    offset: torch.Tensor,  # [B, 2K, Ho, Wo], (dy, dx) interleaved per tap
    mask: torch.Tensor,  # [B, K, Ho, Wo], already in [0, 1]
    weight: torch.Tensor,  # [O, C, kh, kw]
    bias: torch.Tensor | None,  # [O]
    padding: int = 1,
    dilation: int = 1,
) -> torch.Tensor:  # [B, O, Ho, Wo]
    """Stride-1 modulated deformable convolution written as bilinear sampling plus one contraction.

    Equal to ``torchvision.ops.deform_conv2d(x, offset, weight, bias, padding=padding,
    dilation=dilation, mask=mask)`` (1 offset group, 1 weight group) up to float rounding.
    """
    b, c, h, w, o, kh, kw, k, ho, wo = _check_shapes(x, offset, mask, weight, padding, dilation)
    dtype, device = x.dtype, x.device
    # Regular sampling positions of every tap, in input pixels.
    ky, kx = torch.meshgrid(
        torch.arange(kh, device=device, dtype=dtype) * dilation,
        torch.arange(kw, device=device, dtype=dtype) * dilation,
        indexing="ij",
    )
    base_y = torch.arange(ho, device=device, dtype=dtype) - padding  # [Ho]
    base_x = torch.arange(wo, device=device, dtype=dtype) - padding  # [Wo]
    off = offset.view(b, k, 2, ho, wo)
    py = base_y.view(1, 1, ho, 1) + ky.reshape(1, k, 1, 1) + off[:, :, 0]  # [B, K, Ho, Wo]
    px = base_x.view(1, 1, 1, wo) + kx.reshape(1, k, 1, 1) + off[:, :, 1]  # [B, K, Ho, Wo]
    # align_corners=False maps pixel index i to (2i + 1) / size - 1; zeros padding reproduces the rule
    # "corners outside the image contribute 0" of torchvision / DCNv2.
    grid = torch.stack(((2 * px + 1) / w - 1, (2 * py + 1) / h - 1), dim=-1)  # [B, K, Ho, Wo, 2]
    if o < c:
        # Sampling is linear, so W_k . sample(x) = sample(W_k . x): project the C input channels to the O
        # outputs of every tap first (one matmul), then sample only O channels per tap.
        z = torch.matmul(weight.permute(2, 3, 0, 1).reshape(k * o, c), x.reshape(b, c, h * w))  # [B, K*O, HW]
        sampled = F.grid_sample(
            z.view(b * k, o, h, w), grid.view(b * k, ho, wo, 2), mode="bilinear", padding_mode="zeros",
            align_corners=False,
        )  # [B*K, O, Ho, Wo]
        out = (sampled.view(b, k, o, ho, wo) * mask.view(b, k, 1, ho, wo)).sum(dim=1)  # [B, O, Ho, Wo]
        if bias is not None:
            out = out + bias.view(1, o, 1, 1)
        return out
    # Otherwise sample the C input channels at all K taps in one call, then contract with the weights.
    sampled = F.grid_sample(
        x, grid.view(b, k * ho, wo, 2), mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [B, C, K*Ho, Wo]
    sampled = sampled.view(b, c, k, ho * wo) * mask.reshape(b, 1, k, ho * wo)  # [B, C, K, Ho*Wo]
    out = torch.matmul(weight.reshape(o, c * k), sampled.view(b, c * k, ho * wo))  # [B, O, Ho*Wo]
    if bias is not None:
        out = out + bias.view(1, o, 1)
    return out.view(b, o, ho, wo)


def deform_conv2d_gather(
    x: torch.Tensor,  # [B, C, H, W]
    offset: torch.Tensor,  # [B, 2K, Ho, Wo], (dy, dx) interleaved per tap
    mask: torch.Tensor,  # [B, K, Ho, Wo], already in [0, 1]
    weight: torch.Tensor,  # [O, C, kh, kw]
    bias: torch.Tensor | None,  # [O]
    padding: int = 1,
    dilation: int = 1,
) -> torch.Tensor:  # [B, O, Ho, Wo] (channels_last strides)
    """Stride-1 modulated deformable convolution as weighted row gathers (``F.embedding_bag``).

    Bilinear sampling of a channels-last map is a weighted sum of 4 rows of the ``[pixels, C]`` table;
    the mask folds into those 4 weights. With the table zero-padded by one row/column before and two
    after the image, clamping the sampling position to [-1, size] reproduces torchvision's rule (a
    position at or beyond -1 / size samples 0; corners off the image contribute 0) with no extra test.
    When the layer narrows (C > O) the table is first projected to the O outputs of every tap and each
    output pixel is ONE bag of K*4 rows; otherwise each (pixel, tap) is a bag of 4 input rows, followed
    by one matrix product with the weights. Weights are computed in float32 arithmetic directly, so this
    matches torchvision more closely (~1e-6) than the grid_sample route, whose coordinate normalisation
    rounds.
    """
    b, c, h, w, o, kh, kw, k, ho, wo = _check_shapes(x, offset, mask, weight, padding, dilation)
    dtype, device = x.dtype, x.device
    hp, wp = h + 3, w + 3  # padded table: 1 zero row/column before the image, 2 after
    narrow = o < c
    rows = b * hp * wp * (k if narrow else 1)
    itype = torch.int32 if rows < 2**31 - 1 else torch.int64
    ky, kx = torch.meshgrid(
        torch.arange(kh, device=device, dtype=dtype) * dilation,
        torch.arange(kw, device=device, dtype=dtype) * dilation,
        indexing="ij",
    )
    off = offset.view(b, k, 2, ho, wo).permute(0, 3, 4, 1, 2).contiguous()  # [B, Ho, Wo, K, 2]
    m = mask.permute(0, 2, 3, 1).contiguous()  # [B, Ho, Wo, K]
    base_y = (torch.arange(ho, device=device, dtype=dtype) - padding).view(ho, 1, 1) + ky.reshape(k)  # [Ho,1,K]
    base_x = (torch.arange(wo, device=device, dtype=dtype) - padding).view(1, wo, 1) + kx.reshape(k)  # [1,Wo,K]
    py = (base_y + off[..., 0]).clamp_(-1.0, float(h))  # [B, Ho, Wo, K]
    px = (base_x + off[..., 1]).clamp_(-1.0, float(w))  # [B, Ho, Wo, K]
    # a NaN position (non-finite features upstream) reads a valid row; its NaN weights make that output NaN,
    # as torchvision's does, instead of an out-of-range index
    y0 = py.floor().nan_to_num_(nan=-1.0)
    x0 = px.floor().nan_to_num_(nan=-1.0)
    fx = px - x0
    wy1 = (py - y0) * m  # mask folded into the row weights
    wy = torch.stack((m - wy1, wy1), dim=-1)  # [B, Ho, Wo, K, 2]
    wx = torch.stack((1 - fx, fx), dim=-1)  # [B, Ho, Wo, K, 2]
    wts = (wy.unsqueeze(-1) * wx.unsqueeze(-2)).view(b, ho, wo, k, 4)  # corners (0,0) (0,1) (1,0) (1,1)
    # Table row of corner (0, 0): padded (y0 + 1, x0 + 1) of image b; exact in float (< 2**24 per image).
    first = torch.add(x0, y0, alpha=wp).to(itype)  # [B, Ho, Wo, K]
    first += (torch.arange(b, device=device, dtype=itype) * (hp * wp) + (wp + 1)).view(b, 1, 1, 1)
    corner = torch.tensor([0, 1, wp, wp + 1], device=device, dtype=itype)  # [4]
    table = F.pad(x.permute(0, 2, 3, 1), (0, 0, 1, 2, 1, 2)).reshape(b * hp * wp, c)  # [B*Hp*Wp, C]
    if narrow:
        # Rows of the projected table are (pixel, tap): index = pixel * K + tap.
        w_taps = weight.permute(1, 2, 3, 0).reshape(c, k * o)  # [C, K*O]
        table = torch.matmul(table, w_taps).view(rows, o)  # [B*Hp*Wp*K, O]
        const = corner * k + torch.arange(k, device=device, dtype=itype).view(k, 1)  # [K, 4]
        idx = (first * k).unsqueeze(-1) + const  # [B, Ho, Wo, K, 4]
        out = F.embedding_bag(
            idx.view(b * ho * wo, k * 4), table, per_sample_weights=wts.view(b * ho * wo, k * 4), mode="sum"
        )  # [B*Ho*Wo, O]
    else:
        idx = first.unsqueeze(-1) + corner  # [B, Ho, Wo, K, 4]
        sampled = F.embedding_bag(
            idx.view(b * ho * wo * k, 4), table, per_sample_weights=wts.view(b * ho * wo * k, 4), mode="sum"
        )  # [B*Ho*Wo*K, C]
        out = torch.matmul(sampled.view(b * ho * wo, k * c), weight.permute(2, 3, 1, 0).reshape(k * c, o))
    if bias is not None:
        out = out + bias
    return out.view(b, ho, wo, o).permute(0, 3, 1, 2)


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: an offset/mask predictor (zero-initialised) and the deformable convolution.

    Parameter names follow our converter's mapping from the release: ``weight``, ``bias`` and
    ``offset_mask`` (the 27-channel 3x3 conv).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        padding: int = 1,
        dilation: int = 1,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        if impl not in DCN_IMPLS:
            raise MonocdError(f"dcn_impl must be one of {DCN_IMPLS}, got {impl!r}")
        self.impl = impl
        self.padding = padding
        self.dilation = dilation
        self.kernel_size = kernel_size
        k = kernel_size * kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels))
        self.offset_mask = nn.Conv2d(
            in_channels, 3 * k, kernel_size, padding=padding, dilation=dilation, bias=True
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # DCNv2's init: uniform(+-1/sqrt(fan_in)) weights, zero bias; zero offsets and mask logits.
        bound = 1.0 / math.sqrt(self.weight.shape[1] * self.kernel_size**2)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.zeros_(self.bias)
        nn.init.zeros_(self.offset_mask.weight)
        nn.init.zeros_(self.offset_mask.bias)

    def resolved_impl(self, device: torch.device) -> str:
        if self.impl == "auto":
            return "gather" if device.type == "cpu" else "torchvision"
        return self.impl

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, C, H, W] -> [B, O, Ho, Wo]
        device_type = x.device.type
        if torch.is_autocast_enabled(device_type):
            with torch.autocast(device_type=device_type, enabled=False):
                return self._forward(x.float())
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.kernel_size * self.kernel_size
        om = self.offset_mask(x)  # [B, 3K, Ho, Wo]
        offset = om[:, : 2 * k]  # [B, 2K, Ho, Wo]
        mask = torch.sigmoid(om[:, 2 * k :])  # [B, K, Ho, Wo]
        impl = self.resolved_impl(x.device)
        if impl == "gather":
            return deform_conv2d_gather(
                x, offset, mask, self.weight, self.bias, padding=self.padding, dilation=self.dilation
            )
        if impl == "grid_sample":
            return deform_conv2d_grid_sample(
                x, offset, mask, self.weight, self.bias, padding=self.padding, dilation=self.dilation
            )
        return tv_deform_conv2d(
            x.contiguous(),
            offset.contiguous(),
            self.weight,
            self.bias,
            padding=(self.padding, self.padding),
            dilation=(self.dilation, self.dilation),
            mask=mask.contiguous(),
        )

    def extra_repr(self) -> str:
        o, c = self.weight.shape[:2]
        return f"{c}, {o}, kernel_size={self.kernel_size}, padding={self.padding}, impl={self.impl!r}"
