"""The MonoFlex host behind the host contract: registry, shapes, HostObjects (D/S/groups) against the
decoder, the complementary switch."""

from __future__ import annotations

import pytest
import torch

from monocd.errors import MonocdError
from monocd.models.detector import MonoCD
from monocd.models.hosts import HOSTS, Host, MonoConHost, MonoDLEHost, MonoFlexHost, host_class
from monocd.models.hosts.base import DecodeOptions
from tests.models.helpers import DIM_MEAN, SCENE_BOXES, SCENE_BOXES_2, make_scene, targets_to_outputs


def test_registry_holds_the_three_table2_hosts():
    assert {"monoflex": MonoFlexHost, "monodle": MonoDLEHost, "monocon": MonoConHost}.items() <= HOSTS.items()
    assert host_class("monoflex") is MonoFlexHost
    with pytest.raises(MonocdError, match=f"model.host must be one of {', '.join(HOSTS)}, got 'centernet'"):
        host_class("centernet")


def test_monoflex_host_contract():
    net = MonoCD(backbone="resnet18", pretrained=False, neck="plain", head_conv=8, host_options={"edge_fusion": False}).eval()
    assert isinstance(net.host, MonoFlexHost) and isinstance(net.host, Host)
    assert net.host is net.heads and not any(k.startswith("host.") for k in net.state_dict())
    assert net.heads.complementary.num_depths == MonoFlexHost.num_comp_depths == 3
    with torch.no_grad():
        out = net(torch.randn(1, 3, 64, 128))
    assert out["comp_log_sigma"].shape == (1, 3, 16, 32)


def test_host_objects_match_the_decoder():
    scene = make_scene([SCENE_BOXES, SCENE_BOXES_2])
    mean = DIM_MEAN[:1]
    out = targets_to_outputs(scene, dim_mean=mean)
    Wo = out["heatmap"].shape[-1]
    idx = scene["center"][..., 1] * Wo + scene["center"][..., 0]  # [B, M]
    obj = MonoFlexHost.host_objects(out, index=idx, classes=scene["cls"], pad=scene["pad"], P2=scene["P2"],
                                    image_size=scene["image_size"], options=DecodeOptions(dim_mean=mean, down_ratio=4))
    B, M = idx.shape
    assert obj.depths.shape == (B, M, 4) and obj.log_sigmas.shape == (B, M, 4)
    assert obj.seg_v.shape == (B, M, 5, 2) and obj.groups == ((0,), (1, 2), (3, 4))
    assert obj.ground_uv.shape == (B, M, 2) and obj.height.shape == (B, M) and obj.seg_valid.shape == (B, M, 3)
    dec = MonoFlexHost.decode(out, P2=scene["P2"], pad=scene["pad"], image_size=scene["image_size"],
                              options=DecodeOptions(dim_mean=mean, complementary=True), indices=idx,
                              index_cls=scene["cls"])
    m = scene["mask"]
    torch.testing.assert_close(obj.depths[m], dec["depths"][..., :4][m])
    torch.testing.assert_close(obj.ground_uv[m], dec["keypoints"][..., 8, :][m])
    # the perfect outputs give the true depth in every host branch
    torch.testing.assert_close(obj.depths[m], scene["depth"][m][:, None].expand(-1, 4), atol=2e-3, rtol=1e-4)
    # segment rows: keypoints (8, 9), (0, 4), (2, 6), (1, 5), (3, 7)
    torch.testing.assert_close(obj.seg_v[..., 1, 1][m], dec["keypoints"][..., 4, 1][m])


def test_complementary_off_changes_only_the_branch():
    torch.manual_seed(0)
    on = MonoCD(backbone="resnet18", pretrained=False, neck="plain", head_conv=8, host_options={"edge_fusion": False}).eval()
    torch.manual_seed(0)
    off = MonoCD(backbone="resnet18", pretrained=False, neck="plain", head_conv=8, host_options={"edge_fusion": False},
                 complementary=False).eval()
    extra = set(on.state_dict()) - set(off.state_dict())
    assert extra and all(k.startswith("heads.complementary.") for k in extra)
    # the host's parameters are shared; the fused stem only grows by the branch's stems
    for k, v in off.state_dict().items():
        if k.startswith("heads.stems."):
            continue
        assert on.state_dict()[k].shape == v.shape, k
    off.load_state_dict({k: v for k, v in on.state_dict().items() if k in off.state_dict()
                         and not k.startswith("heads.stems.")}, strict=False)
    n = off.heads.stems.conv.weight.shape[0]
    with torch.no_grad():
        off.heads.stems.conv.weight.copy_(on.heads.stems.conv.weight[:n])
        for name in ("weight", "bias", "running_mean", "running_var"):
            getattr(off.heads.stems.bn, name).copy_(getattr(on.heads.stems.bn, name)[:n])
    x = torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        a, b = on(x), off(x)
    assert set(a) - set(b) == {"horizon", "comp_log_sigma"}
    for k in b:  # every host map is unchanged by carrying the branch
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
