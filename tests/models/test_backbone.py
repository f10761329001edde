"""DLA-34 backbone: six levels, and loading ImageNet weights from a local file (no downloads)."""

from __future__ import annotations

from pathlib import Path

import pytest
import timm
import torch

from monocd.errors import MonocdError
from monocd.models import backbone as backbone_module
from monocd.models.backbone import DLA34_CHANNELS, DLA34Backbone


def test_six_levels() -> None:
    net = DLA34Backbone(pretrained=False).eval()
    with torch.no_grad():
        levels = net(torch.randn(1, 3, 64, 96))
    assert [f.shape[1] for f in levels] == list(DLA34_CHANNELS)
    assert [f.shape[-2:] for f in levels] == [(64 // 2**i, 96 // 2**i) for i in range(6)]


def _random_timm_state(seed: int) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    return timm.create_model("dla34", pretrained=False).state_dict()  # includes the 'fc' classifier


def test_load_timm_state_dict_from_file(tmp_path: Path) -> None:
    state = _random_timm_state(1)
    path = tmp_path / "dla34.pth"
    torch.save(state, path)
    net = DLA34Backbone(pretrained_path=path)
    loaded = net.base.state_dict()
    assert set(loaded) == set(state) - {"fc.weight", "fc.bias"}
    for key in ("base_layer.0.weight", "level5.root.conv.weight", "level3.tree2.root.bn.running_var"):
        torch.testing.assert_close(loaded[key], state[key])


def test_load_original_dla_layout_from_file(tmp_path: Path) -> None:
    """The original DLA file has unused level3/level4 'project' layers; a wrapper and prefix are allowed."""
    state = _random_timm_state(2)
    state = {f"module.{k}": v for k, v in state.items()}
    state["module.level3.project.0.weight"] = torch.randn(128, 64, 1, 1)
    state["module.level4.project.0.weight"] = torch.randn(256, 128, 1, 1)
    path = tmp_path / "dla34-original.pth"
    torch.save({"state_dict": state}, path)
    net = DLA34Backbone(pretrained=True, pretrained_path=path)  # the file wins over the hub
    torch.testing.assert_close(net.base.state_dict()["level1.0.weight"], state["module.level1.0.weight"])


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(MonocdError, match="not found"):
        DLA34Backbone(pretrained_path=tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_text("not a checkpoint")
    with pytest.raises(MonocdError, match="junk.pth"):
        DLA34Backbone(pretrained_path=junk)
    partial = tmp_path / "partial.pth"
    torch.save({"base_layer.0.weight": torch.randn(16, 3, 7, 7)}, partial)
    with pytest.raises(MonocdError, match="missing keys"):
        DLA34Backbone(pretrained_path=partial)
    wrong = tmp_path / "wrong.pth"
    state = _random_timm_state(3)
    state["level0.0.weight"] = torch.randn(8, 8, 3, 3)
    torch.save(state, wrong)
    with pytest.raises(MonocdError, match="wrong.pth"):
        DLA34Backbone(pretrained_path=wrong)


def test_offline_hub_failure_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    real = timm.create_model

    def offline(name: str, pretrained: bool = False, **kwargs: object):
        if pretrained:
            raise OSError("no network")
        return real(name, pretrained=False, **kwargs)

    monkeypatch.setattr(backbone_module.timm, "create_model", offline)
    with pytest.raises(MonocdError, match="pretrained_path"):
        DLA34Backbone(pretrained=True)
