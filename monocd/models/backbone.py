"""DLA-34 backbone (timm ``dla34``, all six levels, strides 1..32; spec §3.1).

timm's DLA-34 has the architecture and the parameter names of the original DLA code used by the release
(``base_layer``, ``level0`` .. ``level5``), except that timm drops two never-used ``project`` layers of
levels 3 and 4, so a released checkpoint maps onto ``backbone.base.*`` by name.

ImageNet weights come from timm's hub when the machine is online (``pretrained=True``) or from a local
file (``pretrained_path``): a timm ``dla34`` state dict, the original DLA ``dla34-ba72cf86.pth`` or
any checkpoint holding them under ``state_dict`` / ``model`` (with a ``backbone.base.`` or ``module.``
prefix). Anything that does not fit raises :class:`MonocdError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import timm
import torch
from torch import nn

from monocd.errors import MonocdError

DLA34_CHANNELS: tuple[int, ...] = (16, 32, 64, 128, 256, 512)
# Keys of the original DLA-34 checkpoint that timm's model does not have and that the original forward
# computes but never uses (levels 3 and 4 with two tree levels), plus the ImageNet classifier.
_UNUSED_KEY_PREFIXES = ("fc.", "level3.project.", "level4.project.")
_WRAPPER_PREFIXES = ("module.", "backbone.base.", "base.")


def _load_backbone_state(path: Path) -> dict[str, torch.Tensor]:
    """Reads a DLA-34 state dict from ``path`` and returns it with timm's key names."""
    if not path.is_file():
        raise MonocdError(f"{path}: pretrained DLA-34 weights file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several unrelated types for unreadable files
        raise MonocdError(f"{path}: cannot read as a PyTorch checkpoint ({err})") from err
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise MonocdError(f"{path}: expected a state dict of tensors (optionally under 'state_dict' or 'model')")
    out: dict[str, torch.Tensor] = {}
    for key, value in obj.items():
        for prefix in _WRAPPER_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix) :]
                break
        if key.startswith(_UNUSED_KEY_PREFIXES):
            continue
        out[key] = value
    return out


class DLA34Backbone(nn.Module):
    """timm DLA-34 returning all six levels ``[16@s1, 32@s2, 64@s4, 128@s8, 256@s16, 512@s32]``."""

    channels: tuple[int, ...] = DLA34_CHANNELS

    def __init__(self, pretrained: bool = False, pretrained_path: str | Path | None = None) -> None:
        super().__init__()
        kwargs = {"features_only": True, "out_indices": (0, 1, 2, 3, 4, 5)}
        if pretrained_path is not None:
            self.base = timm.create_model("dla34", pretrained=False, **kwargs)
            self.load_pretrained(Path(pretrained_path))
        elif pretrained:
            try:
                self.base = timm.create_model("dla34", pretrained=True, **kwargs)
            except Exception as err:  # network, hub and cache errors come in many types
                raise MonocdError(
                    "could not fetch the ImageNet DLA-34 weights through timm "
                    f"({type(err).__name__}: {err}); download them where you are online and pass "
                    "pretrained_path=<file>, or train from scratch with pretrained=False"
                ) from err
        else:
            self.base = timm.create_model("dla34", pretrained=False, **kwargs)
        if tuple(self.base.feature_info.channels()) != DLA34_CHANNELS:
            raise MonocdError(f"unexpected timm dla34 feature channels {self.base.feature_info.channels()}")

    def load_pretrained(self, path: Path) -> None:
        state = _load_backbone_state(path)
        try:
            result = self.base.load_state_dict(state, strict=False)
        except RuntimeError as err:  # shape mismatches
            raise MonocdError(f"{path}: not a DLA-34 state dict ({err})") from err
        if result.missing_keys or result.unexpected_keys:
            raise MonocdError(
                f"{path}: not a DLA-34 state dict: {len(result.missing_keys)} missing keys "
                f"(e.g. {result.missing_keys[:3]}), {len(result.unexpected_keys)} unexpected "
                f"(e.g. {result.unexpected_keys[:3]})"
            )

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:  # [B, 3, H, W] -> 6 maps
        return list(self.base(image))


class TimmBackbone(nn.Module):
    """Any timm ``features_only`` model with maps at strides 4, 8, 16 and 32, as a stand-in for DLA-34.

    The neck only reads levels 2..5 (strides 4..32), so levels 0 and 1 are returned as ``None`` (width 0 in
    ``channels``). This exists for CPU work: e.g. ``resnet18`` has DLA-34's widths at those strides
    (64, 128, 256, 512) and trains about 10x faster on a CPU, because DLA-34 runs its first three blocks at
    full and half resolution. The paper's model is DLA-34 (:class:`DLA34Backbone`).
    """

    def __init__(self, name: str, pretrained: bool = False, pretrained_path: str | Path | None = None) -> None:
        super().__init__()
        try:
            probe = timm.create_model(name, features_only=True, pretrained=False)
        except Exception as err:  # unknown names raise RuntimeError; bad kwargs others
            raise MonocdError(f"backbone {name!r}: not a timm model with features_only support ({err})") from err
        reductions = list(probe.feature_info.reduction())
        missing = [s for s in (4, 8, 16, 32) if s not in reductions]
        if missing:
            raise MonocdError(f"backbone {name!r} has no feature maps at strides {missing} (it has {reductions})")
        indices = tuple(reductions.index(s) for s in (4, 8, 16, 32))
        kwargs = {"features_only": True, "out_indices": indices}
        if pretrained and pretrained_path is None:
            try:
                self.base = timm.create_model(name, pretrained=True, **kwargs)
            except Exception as err:  # network, hub and cache errors come in many types
                raise MonocdError(f"could not fetch ImageNet weights for {name!r} through timm ({err}); pass "
                                  "pretrained_path=<file> or pretrained=False") from err
        else:
            self.base = timm.create_model(name, pretrained=False, **kwargs)
            if pretrained_path is not None:
                state = _load_backbone_state(Path(pretrained_path))
                result = self.base.load_state_dict(state, strict=False)
                if result.missing_keys:
                    raise MonocdError(f"{pretrained_path}: {len(result.missing_keys)} weights of {name} missing "
                                      f"(e.g. {result.missing_keys[:3]})")
        self.channels = (0, 0, *self.base.feature_info.channels())

    def forward(self, image: torch.Tensor) -> list[torch.Tensor | None]:  # [B, 3, H, W] -> 6 slots
        return [None, None, *self.base(image)]


def make_backbone(name: str = "dla34", pretrained: bool = False,
                  pretrained_path: str | Path | None = None) -> nn.Module:
    """``dla34`` (the paper's backbone) or any timm model with stride 4..32 features (:class:`TimmBackbone`)."""
    if name == "dla34":
        return DLA34Backbone(pretrained=pretrained, pretrained_path=pretrained_path)
    return TimmBackbone(name, pretrained=pretrained, pretrained_path=pretrained_path)
