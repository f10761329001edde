"""MonoCon host layers: the head stems' normalisation (BatchNorm momentum 0.03 / eps 1e-3, checked through the
running statistics and the output of one training-mode forward computed by hand), the attentive norm's
parameters and their initial distributions, and the head layout of the module docstring (each head a
``3x3 conv (bias) + norm + ReLU + 1x1 conv``, 64 channels by default)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from monocd.errors import MonocdError
from monocd.models.hosts import monocon as mc

MOMENTUM, EPS, EPS_VAR = 0.03, 1e-3, 1e-3  # the release's head norms


def _small_variance_input(C: int = 3) -> torch.Tensor:
    """``[2, C, 3, 4]`` with per-channel means 1, 2, ... and variances ~1e-3 (where eps 1e-3 vs 1e-5 shows)."""
    g = torch.Generator().manual_seed(0)
    x = 0.03 * torch.randn(2, C, 3, 4, generator=g)
    return x + torch.arange(1, C + 1, dtype=torch.float32)[None, :, None, None]


def _check_running_stats_after_one_step(bn: nn.BatchNorm2d, x: torch.Tensor) -> None:
    mean = x.mean((0, 2, 3))
    var_unbiased = x.var((0, 2, 3), unbiased=True)
    # running_mean starts at 0, running_var at 1: one step moves them by the momentum
    assert torch.allclose(bn.running_mean, MOMENTUM * mean, rtol=1e-5, atol=1e-7)
    assert torch.allclose(bn.running_var, (1 - MOMENTUM) * 1.0 + MOMENTUM * var_unbiased, rtol=1e-5, atol=1e-7)


def _batch_normalised(x: torch.Tensor) -> torch.Tensor:
    mean = x.mean((0, 2, 3), keepdim=True)
    var = x.var((0, 2, 3), unbiased=False, keepdim=True)
    return (x - mean) / torch.sqrt(var + EPS)


def test_plain_batchnorm_stem_momentum_and_eps_by_hand():
    head = mc.MonoConHead(3, 1, head_conv=3, norm="bn").train()
    bn = head.heads["wh"][1]
    assert type(bn) is nn.BatchNorm2d
    x = _small_variance_input()
    with torch.no_grad():
        y = bn(x)
    _check_running_stats_after_one_step(bn, x)
    ref = _batch_normalised(x) * bn.weight.detach()[None, :, None, None] + bn.bias.detach()[None, :, None, None]
    assert torch.allclose(y, ref, atol=1e-4)
    # the eps matters at this scale: 1e-5 would give outputs ~ 1.4 x larger
    assert float(ref.abs().max()) > 1.0


def test_attentive_norm_momentum_and_eps_by_hand():
    torch.manual_seed(0)
    an = mc.AttentiveBatchNorm2d(3, 2).train()
    x = _small_variance_input()
    with torch.no_grad():
        y = an(x)
    _check_running_stats_after_one_step(an, x)
    stat = x.mean((2, 3)) / torch.sqrt(x.var((2, 3), unbiased=True) + EPS_VAR)  # [B, C]
    t = stat @ an.attn_conv.weight.detach()[:, :, 0, 0].T  # [B, K]
    t = (t - t.mean(0)) / torch.sqrt(t.var(0, unbiased=False) + 1e-5)  # the attention BN: torch defaults
    a = torch.clamp(t + 3, 0, 6) / 6
    W, Bv = an.mix_weight.detach(), an.mix_bias.detach()
    ref = (a @ W)[..., None, None] * _batch_normalised(x) + (a @ Bv)[..., None, None]
    assert torch.allclose(y, ref, atol=1e-4)


def test_attentive_norm_parameters_are_the_mixed_affines_only():
    an = mc.AttentiveBatchNorm2d(5, 3)
    # no affine of the BatchNorm itself: the K mixed affines replace it
    assert an.weight is None and an.bias is None
    assert an.mix_weight.shape == (3, 5) and an.mix_bias.shape == (3, 5)
    assert an.attn_conv.kernel_size == (1, 1) and an.attn_conv.bias is None
    assert (an.attn_conv.in_channels, an.attn_conv.out_channels) == (5, 3)
    assert sorted(n for n, _ in an.named_parameters()) == [
        "attn_bn.bias", "attn_bn.weight", "attn_conv.weight", "mix_bias", "mix_weight"]
    assert mc.AttentiveBatchNorm2d(4).mix_weight.shape == (mc.AN_AFFINE, 4) == (10, 4)


def test_attentive_norm_initial_distributions():
    torch.manual_seed(0)
    C, K = 400, 10
    an = mc.AttentiveBatchNorm2d(C, K)
    n = C * K  # 4000 draws: mean to ~0.005, std to ~2 %
    assert float(an.mix_weight.detach().mean()) == pytest.approx(1.0, abs=0.01)
    assert float(an.mix_weight.detach().std()) == pytest.approx(0.1, rel=0.05)
    assert float(an.mix_bias.detach().mean()) == pytest.approx(0.0, abs=0.01)
    assert float(an.mix_bias.detach().std()) == pytest.approx(0.1, rel=0.05)
    # Kaiming normal, fan_out (= K for a 1x1 conv), ReLU gain: std sqrt(2 / K), not sqrt(2 / C) (fan_in)
    w = an.attn_conv.weight.detach()
    assert w.numel() == n
    assert float(w.mean()) == pytest.approx(0.0, abs=0.03)
    assert float(w.std()) == pytest.approx(math.sqrt(2.0 / K), rel=0.05)


@pytest.mark.parametrize("norm, norm_type", [("an", mc.AttentiveBatchNorm2d), ("bn", nn.BatchNorm2d)])
def test_head_layout(norm, norm_type):
    head = mc.MonoConHead(16, 3, norm=norm)
    assert head.num_classes == 3
    names = [n for n, _ in mc.HEAD_CHANNELS]
    assert list(head.heads) == names
    outs = {"heatmap": 3, "wh": 2, "offset_2d": 2, "keypoints": 18, "kpt_heatmap": 9, "kpt_offset": 2, "dims": 3,
            "depth": 2}
    stems = [head.heads[n][:3] for n in names] + [head.dir_stem]
    for stem in stems:
        conv, bn, relu = stem
        assert isinstance(conv, nn.Conv2d) and type(bn) is norm_type and isinstance(relu, nn.ReLU)
        # 3x3 conv with bias, 64 channels by default (the release's head_conv)
        assert (conv.in_channels, conv.out_channels) == (16, 64)
        assert conv.kernel_size == (3, 3) and conv.padding == (1, 1) and conv.bias is not None
        assert bn.num_features == 64
    for n in names:
        last = head.heads[n][3]
        assert len(head.heads[n]) == 4 and last.kernel_size == (1, 1)
        assert (last.in_channels, last.out_channels) == (64, outs[n])
    for conv in (head.dir_cls, head.dir_reg):
        assert (conv.in_channels, conv.out_channels, conv.kernel_size) == (64, mc.NUM_BINS, (1, 1))


def test_stem_conv_bias_is_trained_and_zero_initialised_in_regression_heads():
    head = mc.MonoConHead(4, 1, head_conv=6)
    for name in ("wh", "dims", "depth"):
        conv = head.heads[name][0]
        assert conv.bias is not None and conv.bias.requires_grad
        assert torch.equal(conv.bias, torch.zeros(6))
        assert float(conv.weight.detach().std()) == pytest.approx(0.001, rel=0.3)
    assert head.dir_stem[0].bias is not None


def test_unknown_norm_is_an_error_naming_the_choices():
    with pytest.raises(MonocdError, match=r"'an' or 'bn', got 'gn'"):
        mc.MonoConHead(4, 1, norm="gn")
