"""Non-finite sampling positions in the gather DCN: what torchvision does (NaN stays NaN, inf samples 0)."""

import pytest
import torch
from torchvision.ops import deform_conv2d

from monocd.models.dcn import deform_conv2d_gather


@pytest.mark.parametrize("out_channels", [3, 6])  # narrowing (projected table) and widening layers
def test_nan_and_inf_offsets_match_torchvision(out_channels):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 5, 6, generator=g)
    w = torch.randn(out_channels, 4, 3, 3, generator=g)
    off = torch.randn(2, 18, 5, 6, generator=g)
    off[0, 0, 2, 2] = float("nan")
    off[1, 5, 0, 3] = float("inf")
    off[1, 8, 4, 4] = -float("inf")
    m = torch.rand(2, 9, 5, 6, generator=g)
    ref = deform_conv2d(x, off, w, None, padding=1, mask=m)
    got = deform_conv2d_gather(x, off, m, w, None)
    assert torch.equal(got.isnan(), ref.isnan()) and int(ref.isnan().sum()) == out_channels
    torch.testing.assert_close(got.nan_to_num(0.0), ref.nan_to_num(0.0), atol=1e-5, rtol=1e-5)
