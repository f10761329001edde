"""Released checkpoint -> our model: a state dict with the official names and shapes converts, loads
strictly, and puts known tensors in the right place (and the converted heads compute what the release's
separate branches compute)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from monocd.cli import main
from monocd.errors import MonocdError
from monocd.models.convert import convert_official_state_dict, official_model_kwargs
from monocd.models.detector import MonoCD

FIXTURE = Path(__file__).parents[1] / "fixtures" / "official_state_dict.txt"
H = "heads.predictor."


def official_state(seed: int = 0, with_tracked: bool = True) -> dict[str, torch.Tensor]:
    """Random tensors under every released name and shape of ``official_state_dict.txt``."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for n, line in enumerate(FIXTURE.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split()
        if shape == "scalar":
            if with_tracked:
                state[name] = torch.tensor(1000 + n)
            continue
        dims = tuple(int(s) for s in shape.split("x"))
        value = torch.randn(dims, generator=g)
        state[name] = value.abs() + 0.5 if name.endswith("running_var") else value
    return state


@pytest.fixture(scope="module")
def model() -> MonoCD:
    return MonoCD(horizon_profile="released", head_conv=256, num_classes=1)


def test_fixture_lists_the_release() -> None:
    state = official_state()
    assert len(state) == 494 and "backbone.base.level3.project.0.weight" in state
    assert official_model_kwargs(state) == {"num_classes": 1, "head_conv": 256, "neck": "dcn",
                                            "horizon_profile": "released", "complementary": True,
                                            "host_options": {"edge_fusion": True}}


@pytest.mark.parametrize("with_tracked", [True, False])
def test_converts_and_loads_strictly(model: MonoCD, with_tracked: bool) -> None:
    state = convert_official_state_dict(official_state(with_tracked=with_tracked), model.heads.stems.names)
    result = model.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys


def test_known_tensors_land_in_place(model: MonoCD) -> None:
    off = official_state(seed=1)
    ours = convert_official_state_dict(off, model.heads.stems.names)
    eq = torch.testing.assert_close
    eq(ours["backbone.base.level5.root.conv.weight"], off["backbone.base.level5.root.conv.weight"])
    eq(ours["neck.dla_up.ida_1.proj_2.bn.running_var"], off["backbone.dla_up.ida_1.proj_2.actf.0.running_var"])
    eq(ours["neck.ida_up.node_2.conv.offset_mask.weight"],
       off["backbone.ida_up.node_2.conv.conv_offset_mask.weight"])
    eq(ours["neck.ida_up.up_2.weight"], off["backbone.ida_up.up_2.weight"])
    stems = model.heads.stems
    s = stems.index("dims")
    eq(ours["heads.stems.conv.weight"][s], off[H + "reg_features.4.0.weight"])
    eq(ours["heads.stems.bn.weight"][s], off[H + "reg_features.4.1.weight"].abs() + 1e-5)  # InPlaceABN scale
    eq(ours["heads.stems.bn.bias"][stems.index("horizon")], off[H + "horizon_head.1.bias"])
    eq(ours["heads.stems.bn.running_mean"][stems.index("cls")], off[H + "class_head.1.running_mean"])
    # Dimensions: released rows (l, h, w) -> ours (h, w, l).
    eq(ours["heads.outputs.dims.weight"][0], off[H + "reg_heads.4.0.weight"][1])
    eq(ours["heads.outputs.dims.bias"], off[H + "reg_heads.4.0.bias"][[1, 2, 0]])
    eq(ours["heads.outputs.ori_offset.weight"], off[H + "reg_heads.5.1.weight"])
    eq(ours["heads.complementary.comp_out.bias"], off[H + "reg_heads.8.0.bias"])
    eq(ours["heads.edge_fusion.offset.3.weight"], off[H + "trunc_offset_conv.3.weight"])
    assert "backbone.base.level3.project.0.weight" not in ours  # never used by DLA's forward


def _release_branch(off: dict, stem: str, out: str, x: torch.Tensor) -> torch.Tensor:
    """One released branch: conv3x3 -> InPlaceABN(leaky 0.01, scale |w| + 1e-5) -> conv1x1."""
    y = F.conv2d(x, off[f"{H}{stem}.0.weight"], padding=1)
    y = F.batch_norm(y, off[f"{H}{stem}.1.running_mean"], off[f"{H}{stem}.1.running_var"],
                     off[f"{H}{stem}.1.weight"].abs() + 1e-5, off[f"{H}{stem}.1.bias"], False, 0.1, 1e-5)
    y = F.leaky_relu(y, 0.01)
    return F.conv2d(y, off[f"{H}{out}.weight"], off[f"{H}{out}.bias"])


def test_converted_heads_compute_the_release(model: MonoCD) -> None:
    off = official_state(seed=2)
    model.load_state_dict(convert_official_state_dict(off, model.heads.stems.names))
    model.eval()
    x = torch.randn(1, 64, 5, 7)
    with torch.no_grad():
        ours = model.heads(x, torch.zeros(1, 0, 2, dtype=torch.long), torch.zeros(1, dtype=torch.long))
        checks = {
            "dims": _release_branch(off, "reg_features.4", "reg_heads.4.0", x)[:, [1, 2, 0]],
            "ori_offset": _release_branch(off, "reg_features.5", "reg_heads.5.1", x),
            "comp_log_sigma": _release_branch(off, "reg_features.8", "reg_heads.8.0", x),
            "horizon": _release_branch(off, "horizon_head", "horizon_head.2", x),
            "heatmap": _release_branch(off, "class_head", "class_head.2", x),
        }
    for key, ref in checks.items():
        torch.testing.assert_close(ours[key], ref, atol=1e-3, rtol=1e-4, msg=key)


def test_unknown_or_missing_keys_are_errors(model: MonoCD) -> None:
    off = official_state()
    off["heads.predictor.extra_head.0.weight"] = torch.zeros(1)
    with pytest.raises(MonocdError, match="extra_head"):
        convert_official_state_dict(off, model.heads.stems.names)
    off = official_state()
    del off[H + "reg_heads.6.0.bias"]
    with pytest.raises(MonocdError, match="reg_heads.6.0.bias"):
        convert_official_state_dict(off, model.heads.stems.names)


def test_command_line(tmp_path: Path) -> None:
    src, dst = tmp_path / "model_moderate_best_soft.pth", tmp_path / "ours.pth"
    torch.save({"model": official_state(seed=3)}, src)
    assert main(["convert-official", str(src), str(dst)]) == 0
    ckpt = torch.load(dst, weights_only=True)
    assert ckpt["model_config"]["horizon_profile"] == "released"
    net = MonoCD(**ckpt["model_config"])
    net.load_state_dict(ckpt["model"], strict=True)
    assert main(["convert-official", str(tmp_path / "missing.pth"), str(dst)]) == 2
