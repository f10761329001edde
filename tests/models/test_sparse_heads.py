"""Heads computed only where they are read (the exported graph's per-object heads, ``monocd export``):
``FusedStems.at`` / ``patches_at`` against a hand-written convolution, ``MonoFlexHead.dense_maps`` /
``maps_at`` against the dense forward read at the same pixels (edge fusion on the border loop included),
and the FLOPs they save, counted against the convolution formula."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from monocd.errors import MonocdError
from monocd.models.complementary import ComplementaryBranch
from monocd.models.decode import gather_at
from monocd.models.heads import FusedStems, patches_at
from monocd.models.hosts.monoflex import MonoFlexHead
from tests.models.test_heads import _edges, _randomize_bn


def test_patches_are_the_zero_padded_3x3_windows():
    x = torch.arange(2 * 2 * 3 * 4, dtype=torch.float32).reshape(2, 2, 3, 4)
    pix = torch.tensor([[0, 6], [11, 5]])  # (x, y) = (0, 0), (2, 1); (3, 2), (1, 1)
    p = patches_at(x, pix)  # [2, 2, 2 * 9]
    assert p.shape == (2, 2, 18)
    # image 0, pixel (0, 0), channel 0: the window rows -1..1, cols -1..1, zero outside
    assert p[0, 0, :9].tolist() == [0, 0, 0, 0, 0, 1, 0, 4, 5]
    # image 0, pixel (2, 1), channel 1 (values 12 + y * 4 + x)
    assert p[0, 1, 9:].tolist() == [13, 14, 15, 17, 18, 19, 21, 22, 23]
    # image 1, pixel (3, 2), channel 0 (values 24 + y * 4 + x): right and bottom borders padded
    assert p[1, 0, :9].tolist() == [30, 31, 0, 34, 35, 0, 0, 0, 0]
    assert p[1, 1, 9:].tolist() == [36 + v for v in [0, 1, 2, 4, 5, 6, 8, 9, 10]]


def test_stems_at_pixels_equal_the_dense_stems_there():
    torch.manual_seed(0)
    stems = FusedStems(6, 4, ("a", "b", "c")).eval()
    _randomize_bn(stems)
    x = torch.randn(2, 6, 5, 7)
    pix = torch.tensor([[0, 34, 17, 6], [8, 28, 13, 2]])  # corners, borders, interior
    dense = stems(x)
    at = stems.at(x, pix, ("c", "a"))
    assert list(at) == ["c", "a"]
    for name in ("c", "a"):
        assert at[name].shape == (2, 4, 4)
        torch.testing.assert_close(at[name], gather_at(dense[name], pix), atol=1e-5, rtol=1e-5)
    # one pixel by hand: conv + BN (running statistics) + LeakyReLU(0.01) of block "b"
    s = stems.index("b")
    bn = stems.bn
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1))
    y, xx = 2, 3  # pix 17 of image 0
    conv = (stems.conv.weight[s] * xp[0, :, y:y + 3, xx:xx + 3]).sum((1, 2, 3))
    z = (conv - bn.running_mean[s]) / torch.sqrt(bn.running_var[s] + bn.eps) * bn.weight[s] + bn.bias[s]
    expected = torch.where(z > 0, z, 0.01 * z)
    torch.testing.assert_close(stems.at(x, pix, ("b",))["b"][0, 2], expected, atol=1e-5, rtol=1e-5)
    dense_b = stems.dense(x, ("b",))
    assert list(dense_b) == ["b"]
    torch.testing.assert_close(dense_b["b"], dense["b"], atol=1e-6, rtol=1e-6)
    with pytest.raises(MonocdError, match="eval mode"):
        stems.train().at(x, pix, ("a",))


def _head(profile: str, complementary: bool, edge_fusion: bool = True, own_stems: bool = False) -> MonoFlexHead:
    torch.manual_seed(1)
    branch = ComplementaryBranch(16, 8, profile, own_stems=own_stems) if complementary else None
    head = MonoFlexHead(16, num_classes=2, head_conv=8, edge_fusion=edge_fusion, complementary=branch)
    _randomize_bn(head)
    with torch.no_grad():  # edge corrections of the size of the maps (the release's init makes them small)
        for p in head.parameters():
            p.normal_(std=0.3)
    return head.eval()


@pytest.mark.parametrize(("profile", "complementary", "own_stems"),
                         [("released", True, False), ("paper", True, False), ("released", True, True),
                          ("paper", False, False)])
def test_heads_at_pixels_equal_the_dense_forward_read_there(profile, complementary, own_stems):
    head = _head(profile, complementary, own_stems=own_stems)
    b, h, w = 2, 5, 9
    x = torch.randn(b, 16, h, w)
    edges, lens = _edges(b, h, w, [24, 7])
    with torch.no_grad():
        full = head(x, edges, lens)
        dense = head.dense_maps(x, edges, lens)
        loop = edges[..., 1] * w + edges[..., 0]  # [B, E]
        # pixels on the loop (image 1 has 7 valid slots: slot 3 is one of them, the border pixel of image
        # 0's slot 20 is not on its loop), the pixel the padding slots point at ((0, 0): only its valid slot
        # counts) and interior pixels
        pix = torch.stack([torch.tensor([int(loop[0, 3]), int(loop[0, 20]), 0, 2 * w + 4, w + 1]),
                           torch.tensor([int(loop[1, 3]), int(loop[0, 20]), 0, 3 * w + 5, 2 * w + 2])])
        at = head.maps_at(x, pix, edges, lens)
        no_edges = head.maps_at(x, pix, edges, torch.zeros_like(lens))
    assert set(dense) == ({"heatmap", "horizon"} if complementary else {"heatmap"})
    for key, value in dense.items():
        assert torch.equal(value, full[key]), key
    assert set(at) == set(full) - set(dense)
    for key, value in at.items():
        torch.testing.assert_close(value, gather_at(full[key], pix), atol=1e-5, rtol=1e-5, msg=key)
    # the edge correction is there, and only where the dense forward puts it
    moved = (at["offset_3d"] - no_edges["offset_3d"]).abs().amax(-1)  # [B, K]
    assert (moved[0, :3] > 1e-3).all()  # image 0: slots 3, 20 and (0, 0) valid
    assert (moved[1, [0, 2]] > 1e-3).all() and moved[1, 1] == 0  # image 1: slot 20 beyond its 7
    assert (moved[:, 3:] == 0).all()  # interior
    for key in at:
        if key != "offset_3d":
            assert torch.equal(at[key], no_edges[key]), key


def test_heads_without_edge_fusion_and_errors():
    head = _head("released", True, edge_fusion=False)
    x = torch.randn(1, 16, 4, 6)
    pix = torch.tensor([[0, 7, 23]])
    with torch.no_grad():
        full = head(x)
        at = head.maps_at(x, pix)
        assert torch.equal(head.dense_maps(x)["heatmap"], full["heatmap"])
    for key, value in at.items():
        torch.testing.assert_close(value, gather_at(full[key], pix), atol=1e-5, rtol=1e-5, msg=key)
    with pytest.raises(MonocdError, match="edge_indices"):
        _head("released", True).maps_at(x, pix)


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return counter.get_total_flops()


def test_flops_saved_are_the_per_object_stems():
    """The released head layout (11 stems of width W on C channels): dense_maps convolves 2 of them over the
    map, maps_at all 9 others at K pixels only (plus the offset stem at the E loop slots): 2 C 9 W FLOPs per
    stem and pixel (a multiply-add counted as 2) by the convolution formula."""
    head = _head("released", True)
    b, c, h, w, width = 1, 16, 12, 20, 8
    x = torch.randn(b, c, h, w)
    edges, lens = _edges(b, h, w, [60], e=64)
    k = 5
    pix = torch.arange(k)[None] * 7
    per = 2 * c * 9 * width  # one stem at one pixel
    assert head.stems.names == ("cls", "box2d", "offset_3d", "keypoints", "keypoint_log_sigma", "dims",
                                "orientation", "depth", "depth_log_sigma", "comp_log_sigma", "horizon")
    full = _flops(lambda: head(x, edges, lens))
    dense = _flops(lambda: head.dense_maps(x, edges, lens))
    at = _flops(lambda: head.maps_at(x, pix, edges, lens))
    outs = 2 * width * (2 + 1)  # cls_out (2 classes) and horizon_out, per pixel
    edge_branch = 2 * (width * width * 3 + width * 2)  # heatmap branch Conv1d(3) + Conv1d(1) to 2 classes, per slot
    assert dense == h * w * (2 * per + outs) + 64 * edge_branch
    stems_at = k * 9 * per + 64 * per  # 9 stems at K pixels, the offset stem at the 64 loop slots
    out_channels = 4 + 2 + 20 + 3 + 3 + 8 + 8 + 1 + 1 + 3
    offset_branch = 2 * (width * width * 3 + width * 2)  # its Conv1d(3) + Conv1d(1) to 2, per slot
    assert at == stems_at + k * 2 * width * out_channels + 64 * offset_branch + b * k * 64 * 2 * 2
    assert full - dense > h * w * 9 * per  # the dense forward computes the 9 stems at every pixel
