"""Heads: fused stems equal separate ones, release init, horizon profiles, edge fusion, baseline switch."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from monocd.errors import MonocdError
from monocd.models.heads import ComplementaryBranch, FusedStems
from monocd.models.hosts.monoflex import EdgeFusion, MonoFlexHead

NET_KEYS = {"heatmap", "box2d", "offset_3d", "keypoints", "keypoint_log_sigma", "dims", "ori_cls", "ori_offset",
            "depth", "depth_log_sigma"}
CHANNELS = {"heatmap": 3, "box2d": 4, "offset_3d": 2, "keypoints": 20, "keypoint_log_sigma": 3, "dims": 3,
            "ori_cls": 8, "ori_offset": 8, "depth": 1, "depth_log_sigma": 1, "horizon": 1, "comp_log_sigma": 3}


def _edges(b: int, h: int, w: int, lens: list[int], e: int = 40) -> tuple[torch.Tensor, torch.Tensor]:
    """The border loop of the whole map, zero padded to ``e`` slots, truncated to ``lens``."""
    loop = [(0, y) for y in range(h - 1)] + [(x, h - 1) for x in range(w - 1)]
    loop += [(w - 1, y) for y in range(h - 1, 0, -1)] + [(x, 0) for x in range(w - 1, 0, -1)]
    idx = torch.zeros(b, e, 2, dtype=torch.long)
    for i, n in enumerate(lens):
        idx[i, :n] = torch.tensor(loop[:n])
    return idx, torch.tensor(lens)


def _randomize_bn(module: torch.nn.Module) -> None:
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if name.endswith(("running_mean", "bn.bias")):
                t.uniform_(-0.5, 0.5)
            elif name.endswith(("running_var", "bn.weight")):
                t.uniform_(0.5, 1.5)


@pytest.mark.parametrize("train", [False, True])
def test_fused_stems_equal_separate_convs(train: bool) -> None:
    torch.manual_seed(0)
    stems = FusedStems(8, 5, ("a", "b", "c"))
    _randomize_bn(stems)
    x = torch.randn(2, 8, 6, 7)
    stems.train(train)
    fused = stems(x)
    mean_after_fused = stems.bn.running_mean.clone()
    stems.fused = False
    if train:
        stems.bn.running_mean.copy_(mean_after_fused)  # both paths update the same buffers the same way
    separate = stems(x)
    for name in ("a", "b", "c"):
        torch.testing.assert_close(fused[name], separate[name], atol=1e-5, rtol=1e-5)
        assert fused[name].shape == (2, 5, 6, 7)
    # Branch "b" is an ordinary conv + BN + LeakyReLU on its slice of the parameters.
    s = stems.index("b")
    ref = F.leaky_relu(F.batch_norm(F.conv2d(x, stems.conv.weight[s], padding=1), stems.bn.running_mean[s].clone(),
                                    stems.bn.running_var[s].clone(), stems.bn.weight[s], stems.bn.bias[s], train),
                       0.01)
    torch.testing.assert_close(separate["b"], ref, atol=1e-5, rtol=1e-5)


def test_release_initialisation() -> None:
    torch.manual_seed(0)
    head = MonoFlexHead(16, num_classes=2, head_conv=32, complementary=ComplementaryBranch(16, 32, "released"))
    assert head.cls_out.bias.tolist() == pytest.approx([-math.log(99)] * 2)
    assert head.complementary.horizon_out.bias.item() == pytest.approx(-math.log(99))
    for key in ("keypoint_log_sigma", "depth_log_sigma"):
        assert head.outputs[key].weight.std() < 0.01  # xavier_normal gain 0.01
        assert torch.all(head.outputs[key].bias == 0)
    assert head.complementary.comp_out.weight.std() < 0.01
    assert head.outputs["depth"].weight.std() > 0.01
    assert all(torch.all(conv.bias == 0) for conv in head.outputs.values())
    assert head.stems.names == ("cls", "box2d", "offset_3d", "keypoints", "keypoint_log_sigma", "dims",
                                "orientation", "depth", "depth_log_sigma", "comp_log_sigma", "horizon")
    assert head.stems.conv.weight.shape == (11 * 32, 16, 3, 3)


@pytest.mark.parametrize("profile", ["paper", "released"])
@pytest.mark.parametrize("complementary", [True, False])
def test_head_outputs(profile: str, complementary: bool) -> None:
    branch = ComplementaryBranch(16, 8, profile) if complementary else None
    head = MonoFlexHead(16, num_classes=3, head_conv=8, complementary=branch).eval()
    edges, lens = _edges(2, 5, 9, [24, 10])
    with torch.no_grad():
        out = head(torch.randn(2, 16, 5, 9), edges, lens)
    expected = NET_KEYS | ({"horizon", "comp_log_sigma"} if complementary else set())
    assert set(out) == expected
    for key, value in out.items():
        assert value.shape == (2, CHANNELS[key], 5, 9), key
    n_stems = 9 + (1 if complementary else 0) + (1 if complementary and profile == "released" else 0)
    assert len(head.stems.names) == n_stems


def test_paper_horizon_head_is_two_dilated_convs() -> None:
    branch = ComplementaryBranch(16, 8, "paper")
    convs = [m for m in branch.paper_horizon.body if isinstance(m, torch.nn.Conv2d)]
    assert [c.dilation for c in convs] == [(2, 2), (2, 2)]
    assert any(isinstance(m, torch.nn.ReLU) for m in branch.paper_horizon.body)
    assert branch.paper_horizon.out.bias.item() == pytest.approx(-math.log(99))
    assert branch.stem_names == ("comp_log_sigma",)


def test_complementary_branch_with_own_stems() -> None:
    branch = ComplementaryBranch(16, 8, "released", own_stems=True).eval()
    with torch.no_grad():
        out = branch(torch.randn(1, 16, 4, 6))
    assert out["horizon"].shape == (1, 1, 4, 6) and out["comp_log_sigma"].shape == (1, 3, 4, 6)
    with pytest.raises(MonocdError):
        ComplementaryBranch(16, 8, "released")(torch.randn(1, 16, 4, 6))
    with pytest.raises(MonocdError, match="horizon_profile"):
        ComplementaryBranch(16, 8, "dilated")


def _reference_edge_fusion(fusion: EdgeFusion, cls_f, off_f, heat, offset, edges, lens):
    """The release's formulation (spec §3.4): grid_sample at the normalised loop, per-image write-back."""
    b, _, h, w = cls_f.shape
    grid = edges.view(b, -1, 1, 2).float()
    grid = torch.stack((grid[..., 0] / (w - 1) * 2 - 1, grid[..., 1] / (h - 1) * 2 - 1), dim=-1)
    feats = F.grid_sample(torch.cat((cls_f, off_f), 1), grid, align_corners=True).squeeze(-1)
    c = cls_f.shape[1]
    d_heat, d_off = fusion.heatmap(feats[:, :c]), fusion.offset(feats[:, c:])
    heat, offset = heat.clone(), offset.clone()
    for k in range(b):
        n = int(lens[k])
        xs, ys = edges[k, :n, 0], edges[k, :n, 1]
        heat[k][:, ys, xs] += d_heat[k, :, :n]
        offset[k][:, ys, xs] += d_off[k, :, :n]
    return heat, offset


@pytest.mark.parametrize("train", [False, True])
def test_edge_fusion_matches_release_formulation(train: bool) -> None:
    torch.manual_seed(0)
    fusion = EdgeFusion(6, 2)
    _randomize_bn(fusion)
    fusion.train(train)
    cls_f, off_f = torch.randn(2, 6, 5, 9), torch.randn(2, 6, 5, 9)
    heat, offset = torch.randn(2, 2, 5, 9), torch.randn(2, 2, 5, 9)
    edges, lens = _edges(2, 5, 9, [24, 7])
    ours = fusion(cls_f, off_f, heat, offset, edges, lens)
    ref = _reference_edge_fusion(fusion, cls_f, off_f, heat, offset, edges, lens)
    torch.testing.assert_close(ours[0], ref[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ours[1], ref[1], atol=1e-5, rtol=1e-5)
    # Image 1 uses only 7 loop slots: the rest of its border is untouched.
    touched = (ours[0][1] != heat[1]).any(0)
    assert int(touched.sum()) == 7
    assert not (ours[0][:, :, 2, 2] != heat[:, :, 2, 2]).any()  # interior pixel


def test_edge_fusion_needs_edges() -> None:
    head = MonoFlexHead(16, head_conv=8)
    with pytest.raises(MonocdError, match="edge_indices"):
        head(torch.randn(1, 16, 4, 4))
    no_fusion = MonoFlexHead(16, head_conv=8, edge_fusion=False).eval()
    assert set(no_fusion(torch.randn(1, 16, 4, 4))) == NET_KEYS
