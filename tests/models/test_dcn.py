"""Deformable convolution: the grid_sample implementation against torchvision's kernel and conv2d."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torchvision.ops import deform_conv2d

from monocd.errors import MonocdError
from monocd.models.dcn import ModulatedDeformConv2d, deform_conv2d_gather, deform_conv2d_grid_sample

FAST = {"grid_sample": deform_conv2d_grid_sample, "gather": deform_conv2d_gather}


def _inputs(c: int, o: int, h: int = 9, w: int = 13, b: int = 2, dilation: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c, h, w, generator=g)
    # Large offsets so that many taps leave the image (zero padding) and land between pixels.
    offset = torch.randn(b, 18, h, w, generator=g) * 3.0
    mask = torch.rand(b, 9, h, w, generator=g)
    weight = torch.randn(o, c, 3, 3, generator=g) * 0.2
    bias = torch.randn(o, generator=g)
    return x, offset, mask, weight, bias


@pytest.mark.parametrize("impl", sorted(FAST))
@pytest.mark.parametrize(("c", "o"), [(8, 4), (4, 8), (6, 6)])  # narrowing uses the project-first path
@pytest.mark.parametrize("dilation", [1, 2])
def test_fast_impls_equal_torchvision(impl: str, c: int, o: int, dilation: int) -> None:
    x, offset, mask, weight, bias = _inputs(c, o)
    ref = deform_conv2d(x, offset, weight, bias, padding=(dilation, dilation), dilation=(dilation, dilation),
                        mask=mask)
    ours = FAST[impl](x, offset, mask, weight, bias, padding=dilation, dilation=dilation)
    assert ours.shape == ref.shape
    torch.testing.assert_close(ours, ref, atol=1e-4, rtol=1e-4)


def test_gather_at_exact_and_border_positions() -> None:
    """Integer and half-integer positions on, just off and far off the image border (spec: 0 outside)."""
    g = torch.Generator().manual_seed(5)
    x, weight, mask = torch.randn(1, 3, 5, 6, generator=g), torch.randn(2, 3, 3, 3, generator=g), torch.rand(1, 9, 5, 6)
    offset = torch.zeros(1, 18, 5, 6)
    offset[:, 0::2] = torch.tensor([-1.0, -2, 5, 4, 0, 1, -1.5, 4.5, 3]).view(1, 9, 1, 1)
    offset[:, 1::2] = torch.tensor([4.0, -1, 0, -2, 6, 0.5, 3, -1, 2]).view(1, 9, 1, 1)
    ref = deform_conv2d(x, offset, weight, None, padding=(1, 1), mask=mask)
    torch.testing.assert_close(deform_conv2d_gather(x, offset, mask, weight, None), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("impl", sorted(FAST))
@pytest.mark.parametrize(("c", "o"), [(8, 4), (6, 6)])
def test_fast_impl_gradients_equal_torchvision(impl: str, c: int, o: int) -> None:
    tensors = _inputs(c, o, h=6, w=7, b=1)
    grads = []
    for ref in (True, False):
        x, offset, mask, weight, bias = (t.clone().requires_grad_(True) for t in tensors)
        if ref:
            y = deform_conv2d(x, offset, weight, bias, padding=(1, 1), mask=mask)
        else:
            y = FAST[impl](x, offset, mask, weight, bias)
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        grads.append([t.grad for t in (x, offset, mask, weight, bias)])
    for name, a, b in zip(("x", "offset", "mask", "weight", "bias"), *grads):
        # Offsets at exact pixel coordinates have a kinked bilinear derivative; random offsets avoid that.
        torch.testing.assert_close(b, a, atol=2e-3, rtol=2e-3, msg=f"gradient of {name}")


@pytest.mark.parametrize(("c", "o"), [(8, 4), (5, 7)])
def test_zero_offset_unit_mask_is_conv2d(c: int, o: int) -> None:
    x, offset, mask, weight, bias = _inputs(c, o)
    zero, ones = torch.zeros_like(offset), torch.ones_like(mask)
    ref = F.conv2d(x, weight, bias, padding=1)
    for fn in FAST.values():
        torch.testing.assert_close(fn(x, zero, ones, weight, bias), ref, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(deform_conv2d(x, zero, weight, bias, padding=(1, 1), mask=ones), ref,
                               atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("impl", ["torchvision", "grid_sample", "gather", "auto"])
def test_layer_at_init_is_half_a_conv(impl: str) -> None:
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(6, 5, impl=impl)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(2, 6, 8, 10)
    ref = F.conv2d(x, layer.weight * 0.5, layer.bias, padding=1)  # mask = sigmoid(0) = 0.5
    torch.testing.assert_close(layer(x), ref, atol=1e-5, rtol=1e-5)


def test_layer_implementations_agree_with_learned_offsets() -> None:
    torch.manual_seed(1)
    layer = ModulatedDeformConv2d(6, 4, impl="torchvision")
    with torch.no_grad():
        layer.offset_mask.weight.normal_(std=0.3)
        layer.offset_mask.bias.normal_()
    x = torch.randn(1, 6, 7, 9)
    ref = layer(x)
    for impl in ("grid_sample", "gather"):
        layer.impl = impl
        torch.testing.assert_close(layer(x), ref, atol=1e-4, rtol=1e-4)
        assert layer.resolved_impl(torch.device("cpu")) == impl
    layer.impl = "auto"
    assert layer.resolved_impl(torch.device("cpu")) == "gather"
    assert layer.resolved_impl(torch.device("cuda")) == "torchvision"


def test_layer_runs_in_float32_under_autocast() -> None:
    layer = ModulatedDeformConv2d(4, 4)
    x = torch.randn(1, 4, 6, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = layer(x.bfloat16())
    assert y.dtype == torch.float32
    torch.testing.assert_close(y, layer(x), atol=1e-2, rtol=1e-2)


def test_bad_arguments() -> None:
    with pytest.raises(MonocdError, match="dcn_impl"):
        ModulatedDeformConv2d(4, 4, impl="cuda_ext")
    x, offset, mask, weight, bias = _inputs(4, 4)
    for fn in FAST.values():
        with pytest.raises(MonocdError, match="offset"):
            fn(x, offset[:, :9], mask, weight, bias)
