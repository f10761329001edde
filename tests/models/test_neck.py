"""DLAUp/IDAUp neck: shapes, bilinear up-convolutions, and the DCN neck at init vs its plain twin."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from monocd.errors import MonocdError
from monocd.models.dcn import ModulatedDeformConv2d
from monocd.models.neck import DLANeck, bilinear_kernel

CHANNELS = (16, 32, 64, 128, 256, 512)


def _levels(b: int, h: int, w: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, c, h // 2**i, w // 2**i, generator=g) for i, c in enumerate(CHANNELS)]


@pytest.mark.parametrize("kind", ["dcn", "plain"])
def test_neck_output_shape(kind: str) -> None:
    neck = DLANeck(CHANNELS, kind=kind).eval()
    with torch.no_grad():
        y = neck(_levels(2, 64, 96))
    assert y.shape == (2, 64, 16, 24)
    assert neck.out_channels == 64


def test_layout_mirrors_release() -> None:
    names = DLANeck(CHANNELS, kind="dcn").state_dict()
    # Spot checks against shared/reference/official_state_dict.txt (spec §3.1).
    assert names["dla_up.ida_0.proj_1.conv.weight"].shape == (256, 512, 3, 3)
    assert names["dla_up.ida_1.up_2.weight"].shape == (128, 1, 4, 4)
    assert names["dla_up.ida_2.proj_3.conv.offset_mask.weight"].shape == (27, 128, 3, 3)
    assert names["ida_up.proj_2.conv.weight"].shape == (64, 256, 3, 3)
    assert names["ida_up.up_2.weight"].shape == (64, 1, 8, 8)
    n_dcn = sum(isinstance(m, ModulatedDeformConv2d) for m in DLANeck(CHANNELS, kind="dcn").modules())
    assert n_dcn == 16


def test_bilinear_kernel_values() -> None:
    torch.testing.assert_close(bilinear_kernel(4)[0], torch.tensor([0.0625, 0.1875, 0.1875, 0.0625]))
    assert bilinear_kernel(8).shape == (8, 8)
    torch.testing.assert_close(bilinear_kernel(4).sum(), torch.tensor(4.0))  # stride 2: 4 outputs per input


@pytest.mark.parametrize("factor", [2, 4])
def test_up_convolution_is_bilinear_upsampling_inside(factor: int) -> None:
    neck = DLANeck(CHANNELS, kind="plain")
    up = neck.ida_up.up_1 if factor == 2 else neck.ida_up.up_2
    x = torch.randn(1, 64, 6, 7)
    with torch.no_grad():
        y = up(x)
    ref = F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=False)
    assert y.shape == ref.shape
    m = factor  # the borders differ (zero padding vs edge clamping)
    torch.testing.assert_close(y[..., m:-m, m:-m], ref[..., m:-m, m:-m], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("impl", ["torchvision", "grid_sample", "gather"])
def test_dcn_neck_at_init_equals_plain_neck_with_half_weights(impl: str) -> None:
    """Zero offsets and mask sigmoid(0) = 0.5 (spec §3.1): each DCN is a conv with half its weights."""
    torch.manual_seed(0)
    dcn = DLANeck(CHANNELS, kind="dcn", dcn_impl=impl)
    plain = DLANeck(CHANNELS, kind="plain")
    with torch.no_grad():  # non-trivial BN statistics and biases make the check sharper
        for name, t in dcn.state_dict().items():
            if name.endswith(("running_mean", "bias")) and "offset_mask" not in name:
                t.uniform_(-0.5, 0.5)
            elif name.endswith(("running_var", "bn.weight")):
                t.uniform_(0.5, 1.5)
    state = {}
    for name, t in dcn.state_dict().items():
        if ".offset_mask." in name:
            continue
        state[name] = t * 0.5 if name.endswith("conv.weight") else t
    plain.load_state_dict(state, strict=True)
    dcn.eval()
    plain.eval()
    levels = _levels(1, 64, 64, seed=3)
    with torch.no_grad():
        torch.testing.assert_close(dcn(levels), plain(levels), atol=1e-4, rtol=1e-4)


def test_bad_kind() -> None:
    with pytest.raises(MonocdError, match="neck"):
        DLANeck(CHANNELS, kind="fpn")
