"""Modulated deformable convolution (DCNv2) on top of stock PyTorch.

The released network used the DCNv2 CUDA extension, which no longer builds on current PyTorch. Its
mathematics: for every output pixel p and kernel tap k,

    y(p) = sum_k  w_k * x(p + p_k + dp_k(p)) * m_k(p)  + b

with the offsets ``dp`` and the mask ``m = sigmoid(.)`` predicted by a 3x3 conv (27 channels for a 3x3
kernel: 18 offsets laid out as interleaved (dy, dx) per tap, then 9 mask logits) that starts at zero, so
at initialisation the layer is a plain convolution scaled by sigmoid(0) = 0.5.

Two implementations of the same operator:

- ``torchvision``: :func:`torchvision.ops.deform_conv2d` (same offset layout and mask semantics as
  DCNv2). The reference, and the better kernel on CUDA.
- ``grid_sample``: the K taps are sampled with one bilinear :func:`torch.nn.functional.grid_sample` call
  (zero padding, which is exactly torchvision's out-of-image rule), multiplied by the mask and contracted
  with the weights in one matrix product (when the layer narrows, C > O, the input is first projected to
  the O outputs of every tap and those are sampled instead, which is the same sum in another order). On CPU this is several times faster than torchvision's kernel
  at the neck's sizes, with outputs equal to ~1e-5.

``auto`` picks ``grid_sample`` for CPU tensors and ``torchvision`` otherwise. The layer always computes in
float32, also under autocast, because sampling positions in half precision lose sub-pixel accuracy.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import deform_conv2d as tv_deform_conv2d

from monocd.errors import MonocdError

DCN_IMPLS = ("torchvision", "grid_sample", "auto")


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
            return "grid_sample" if device.type == "cpu" else "torchvision"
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
        if self.resolved_impl(x.device) == "grid_sample":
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
