"""The composed network: output contract (docs/reference/interfaces.md), profiles, baseline switch, gradients."""

from __future__ import annotations

import pytest
import torch

from monocd.errors import MonocdError
from monocd.models.detector import MonoCD, build_model

LOCAL = {"heatmap": 1, "box2d": 4, "offset_3d": 2, "keypoints": 20, "keypoint_log_sigma": 3, "dims": 3,
         "ori_cls": 8, "ori_offset": 8, "depth": 1, "depth_log_sigma": 1}
COMPLEMENTARY = {"horizon": 1, "comp_log_sigma": 3}


def edge_loop(b: int, ho: int, wo: int, x_min: int = 1, y_min: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """A valid-region border loop like spec §2.6 (``x_max = wo - 2``, ``y_max = ho - 2``), zero padded."""
    x_max, y_max = wo - 2, ho - 2
    loop = [(x_min, y) for y in range(y_min, y_max)] + [(x, y_max) for x in range(x_min, x_max)]
    loop += [(x_max, y) for y in range(y_max, y_min, -1)] + [(x, y_min) for x in range(x_max, x_min - 1, -1)]
    e = 2 * (ho + wo)
    idx = torch.zeros(b, e, 2, dtype=torch.long)
    n = len(loop) - 1  # the last point repeats the first
    idx[:, :n] = torch.tensor(loop[:n])
    return idx, torch.full((b,), n, dtype=torch.long)


def _check(out: dict[str, torch.Tensor], b: int, ho: int, wo: int, complementary: bool) -> None:
    expected = LOCAL | (COMPLEMENTARY if complementary else {})
    assert set(out) == set(expected)
    for key, ch in expected.items():
        assert out[key].shape == (b, ch, ho, wo), key
        assert out[key].dtype == torch.float32
        assert torch.isfinite(out[key]).all(), key


@pytest.mark.parametrize("profile", ["paper", "released"])
@pytest.mark.parametrize("complementary", [True, False])
@pytest.mark.parametrize("b", [1, 2])
def test_small_canvas_shapes(profile: str, complementary: bool, b: int) -> None:
    model = build_model(head_conv=8, horizon_profile=profile, complementary=complementary).eval()
    edges, lens = edge_loop(b, 16, 24)
    with torch.no_grad():
        out = model(torch.randn(b, 3, 64, 96), edges, lens)
    _check(out, b, 16, 24, complementary)
    assert (model.heads.complementary is not None) == complementary


@pytest.mark.parametrize("b", [1, 2])
def test_full_canvas_shapes(b: int) -> None:
    """The released canvas 1280 x 384 -> 320 x 96 maps (one forward per batch size: slow on CPU)."""
    model = build_model(head_conv=4, neck="plain").eval()
    edges, lens = edge_loop(b, 96, 320, x_min=5, y_min=1)
    with torch.no_grad():
        out = model(torch.randn(b, 3, 384, 1280), edges, lens)
    _check(out, b, 96, 320, True)


def test_released_size_and_parameters() -> None:
    model = MonoCD(horizon_profile="released")
    n = sum(p.numel() for p in model.parameters())
    assert abs(n - 21.2e6) < 0.05e6  # spec / DESIGN §7: 21.2 M parameters
    assert model.heads.stems.conv.weight.shape == (11 * 256, 64, 3, 3)


def test_initial_outputs_follow_release_init() -> None:
    model = build_model(head_conv=8, horizon_profile="released").eval()
    edges, lens = edge_loop(1, 16, 24)
    with torch.no_grad():
        out = model(torch.randn(1, 3, 64, 96), edges, lens)
    # Heat prior 0.01 away from the border (edge fusion adds its corrections on the border only).
    interior = torch.sigmoid(out["heatmap"][..., 3:-3, 3:-3])
    assert interior.mean().item() == pytest.approx(0.01, abs=0.01)
    assert torch.sigmoid(out["horizon"]).mean().item() == pytest.approx(0.01, abs=0.01)
    for key in ("keypoint_log_sigma", "depth_log_sigma", "comp_log_sigma"):
        assert out[key].abs().max() < 0.2  # sigma ~ 1 at init


@pytest.mark.parametrize(("complementary", "profile"), [(True, "paper"), (True, "released"), (False, "paper")])
def test_gradients_reach_every_parameter(complementary: bool, profile: str) -> None:
    torch.manual_seed(0)
    model = build_model(head_conv=4, complementary=complementary, horizon_profile=profile, neck="dcn").train()
    edges, lens = edge_loop(2, 16, 16)
    out = model(torch.randn(2, 3, 64, 64), edges, lens)
    sum(v.square().mean() for v in out.values()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    # Zero-initialised offset convs receive a (non-zero) gradient too, so nothing is frozen by accident.
    assert missing == []


def test_channels_last_and_fast_paths_give_equal_outputs() -> None:
    torch.manual_seed(0)
    model = build_model(head_conv=8, horizon_profile="released", dcn_impl="torchvision").eval()
    with torch.no_grad():  # leave the identity-like init so that the deformable path is exercised
        for name, p in model.named_parameters():
            if "offset_mask" in name:
                p.normal_(std=0.05)
    image = torch.randn(1, 3, 64, 96)
    edges, lens = edge_loop(1, 16, 24)
    with torch.no_grad():
        model.set_fused_stems(False)
        ref = model(image, edges, lens)
        model.set_fused_stems(True)
        model.set_dcn_impl("grid_sample")
        fast = {"grid_sample": model(image, edges, lens)}
        model.set_dcn_impl("auto")  # gather on CPU
        fast["gather"] = model(image, edges, lens)
        model = model.to(memory_format=torch.channels_last)
        fast["channels_last"] = model(image.contiguous(memory_format=torch.channels_last), edges, lens)
    for name, out in fast.items():
        for key in ref:
            torch.testing.assert_close(out[key], ref[key], atol=1e-4, rtol=1e-4, msg=f"{name} {key}")
    with pytest.raises(MonocdError):
        model.set_dcn_impl("nope")


def test_autocast_bfloat16_runs() -> None:
    model = build_model(head_conv=4, neck="dcn").eval()
    edges, lens = edge_loop(1, 16, 16)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.randn(1, 3, 64, 64), edges, lens)
    assert all(torch.isfinite(v.float()).all() for v in out.values())


def test_bad_options() -> None:
    with pytest.raises(MonocdError, match="neck"):
        build_model(head_conv=4, neck="fpn")
    with pytest.raises(MonocdError, match="horizon_profile"):
        build_model(head_conv=4, horizon_profile="dilated")
