"""Maps the released MonoCD checkpoint onto our ``released``-profile :class:`~monocd.models.detector.MonoCD`.

The release's parameter names and shapes are listed in ``shared/reference/official_state_dict.txt``
(a copy is in ``tests/fixtures/official_state_dict.txt``). What changes on the way:

- ``backbone.base.*`` -> ``backbone.base.*`` (timm's DLA-34 uses the same names) except the two
  ``level{3,4}.project`` layers that the original DLA code builds but never uses: dropped.
- ``backbone.{dla_up,ida_up}.*`` -> ``neck.{dla_up,ida_up}.*``; ``actf.0`` -> ``bn``,
  ``conv.conv_offset_mask`` -> ``conv.offset_mask``.
- The 3x3 stems of ``class_head``, ``reg_features.0..8`` and ``horizon_head`` are stacked into the
  fused stem (``heads.stems.conv`` / ``heads.stems.bn``) in the order of ``heads.stems.names``. Their
  InPlaceABN layers become BatchNorm with weight ``|w| + 1e-5`` (InPlaceABN scales by that).
- ``reg_heads.i.j`` -> ``heads.outputs.<key>`` (``reg_heads.8.0`` -> the complementary branch);
  ``reg_heads.4.0`` (dimensions) has rows (l, h, w): permuted to our (h, w, l).
- ``trunc_{heatmap,offset}_conv`` -> ``heads.edge_fusion.{heatmap,offset}`` (plain BN1d there).

A checkpoint without ``horizon_head`` / ``reg_features.8`` (a MonoFlex-style release) converts to
``complementary=False``. Anything unexpected raises :class:`MonocdError`: no key is silently skipped.
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from monocd.errors import MonocdError

INPLACE_ABN_EPS = 1e-5
# Released regression branch i -> our stem name, and its output convs j -> our output keys.
_REG_BRANCHES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("box2d", ("box2d",)),
    ("offset_3d", ("offset_3d",)),
    ("keypoints", ("keypoints",)),
    ("keypoint_log_sigma", ("keypoint_log_sigma",)),
    ("dims", ("dims",)),
    ("orientation", ("ori_cls", "ori_offset")),
    ("depth", ("depth",)),
    ("depth_log_sigma", ("depth_log_sigma",)),
    ("comp_log_sigma", ("comp_log_sigma",)),
)
DIMS_LHW_TO_HWL = [1, 2, 0]
_DROPPED_PREFIXES = ("backbone.base.level3.project.", "backbone.base.level4.project.", "backbone.base.fc.")
_BN_KEYS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_HEAD = "heads.predictor."


def _strip(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for key, value in state.items():
        if key.startswith("module."):
            key = key[len("module.") :]
        out[key] = value
    return out


def official_model_kwargs(official: Mapping[str, torch.Tensor]) -> dict[str, object]:
    """The :class:`MonoCD` arguments that reproduce the network a released state dict belongs to."""
    official = _strip(official)
    try:
        num_classes = int(official[_HEAD + "class_head.2.weight"].shape[0])
        head_conv = int(official[_HEAD + "class_head.0.weight"].shape[0])
    except KeyError as err:
        raise MonocdError(f"not a MonoCD/MonoFlex state dict: no {err.args[0]!r}") from None
    complementary = _HEAD + "horizon_head.0.weight" in official
    if complementary != (_HEAD + "reg_features.8.0.weight" in official):
        raise MonocdError("state dict has only one of horizon_head / reg_features.8 (compensated uncertainty)")
    return {
        "num_classes": num_classes,
        "head_conv": head_conv,
        "neck": "dcn",
        "horizon_profile": "released",
        "complementary": complementary,
        "host_options": {"edge_fusion": _HEAD + "trunc_heatmap_conv.0.weight" in official},
    }


def convert_official_state_dict(
    official: Mapping[str, torch.Tensor], stem_names: tuple[str, ...] | None = None
) -> dict[str, torch.Tensor]:
    """Released ``model`` state dict -> state dict of ``MonoCD(**official_model_kwargs(official))``.

    ``stem_names`` is the fused-stem order of the target model (``model.heads.stems.names``); by default
    the order our heads use for the inferred configuration.
    """
    src = _strip(official)
    used: set[str] = set()
    out: dict[str, torch.Tensor] = {}

    def take(key: str) -> torch.Tensor:
        if key not in src:
            raise MonocdError(f"released state dict lacks {key!r}")
        used.add(key)
        return src[key]

    # Backbone and neck: renames.
    for key in src:
        if key.startswith(_DROPPED_PREFIXES):
            used.add(key)
        elif key.startswith("backbone.base."):
            out[key] = take(key)
        elif key.startswith(("backbone.dla_up.", "backbone.ida_up.")):
            new = "neck." + key[len("backbone.") :]
            new = new.replace(".actf.0.", ".bn.").replace(".conv.conv_offset_mask.", ".conv.offset_mask.")
            out[new] = take(key)

    kwargs = official_model_kwargs(src)
    complementary = bool(kwargs["complementary"])
    branches = _REG_BRANCHES if complementary else _REG_BRANCHES[:-1]
    stem_source = {"cls": "class_head"}
    stem_source.update({name: f"reg_features.{i}" for i, (name, _) in enumerate(branches)})
    if complementary:
        stem_source["horizon"] = "horizon_head"
    if stem_names is None:
        stem_names = ("cls",) + tuple(name for name, _ in branches[:8]) + (
            ("comp_log_sigma", "horizon") if complementary else ()
        )
    if set(stem_names) != set(stem_source):
        raise MonocdError(f"target stems {stem_names} do not match the released branches {tuple(stem_source)}")

    # Fused stem: 3x3 conv weights and InPlaceABN -> BN, stacked in the target order.
    weights, bn = [], {k: [] for k in _BN_KEYS[:4]}
    tracked = []
    for name in stem_names:
        prefix = _HEAD + stem_source[name]
        weights.append(take(f"{prefix}.0.weight"))
        for k in bn:
            value = take(f"{prefix}.1.{k}")
            bn[k].append(value.abs() + INPLACE_ABN_EPS if k == "weight" else value)
        if f"{prefix}.1.num_batches_tracked" in src:
            tracked.append(take(f"{prefix}.1.num_batches_tracked"))
    out["heads.stems.conv.weight"] = torch.cat(weights)
    for k, values in bn.items():
        out[f"heads.stems.bn.{k}"] = torch.cat(values)
    out["heads.stems.bn.num_batches_tracked"] = (
        torch.stack(tracked).max() if tracked else torch.tensor(0, dtype=torch.long)
    )

    # 1x1 output convs.
    for p in ("weight", "bias"):
        out[f"heads.cls_out.{p}"] = take(f"{_HEAD}class_head.2.{p}")
        for i, (_, keys) in enumerate(branches):
            for j, key in enumerate(keys):
                value = take(f"{_HEAD}reg_heads.{i}.{j}.{p}")
                if key == "dims":
                    value = value[DIMS_LHW_TO_HWL]
                if key == "comp_log_sigma":
                    out[f"heads.complementary.comp_out.{p}"] = value
                else:
                    out[f"heads.outputs.{key}.{p}"] = value
        if complementary:
            out[f"heads.complementary.horizon_out.{p}"] = take(f"{_HEAD}horizon_head.2.{p}")

    # Edge fusion: same layout, plain BN1d.
    if kwargs["host_options"]["edge_fusion"]:  # type: ignore[index]
        for ours, theirs in (("heatmap", "trunc_heatmap_conv"), ("offset", "trunc_offset_conv")):
            for key in src:
                if key.startswith(f"{_HEAD}{theirs}."):
                    out[f"heads.edge_fusion.{ours}." + key[len(f"{_HEAD}{theirs}.") :]] = take(key)

    # num_batches_tracked entries may be absent from a release: fill with 0.
    for key in list(out):
        if key.endswith(".running_var"):
            nbt = key[: -len("running_var")] + "num_batches_tracked"
            out.setdefault(nbt, torch.tensor(0, dtype=torch.long))

    unused = sorted(set(src) - used)
    if unused:
        raise MonocdError(f"released state dict has {len(unused)} keys the converter does not know: {unused[:5]}")
    return out


#: The first bytes of a legacy (pre-zip) ``torch.save`` file: pickle protocol 2, then torch's magic number as
#: a 10-byte long (``0x1950a86a20f9469cfc6c``, little-endian).
_LEGACY_TORCH_HEAD = b"\x80\x02\x8a\x0a" + (0x1950A86A20F9469CFC6C).to_bytes(10, "little")


def is_torch_file(path: str | Path) -> bool:
    """Whether ``path`` is something ``torch.save`` wrote: a zip archive holding ``<name>/data.pkl``, or a legacy
    pickle starting with torch's magic number. (A text file or an arbitrary zip is neither, and no loader
    option will read it.)"""
    path = Path(path)
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                return any(n.endswith("/data.pkl") or n == "data.pkl" for n in z.namelist())
        except (OSError, zipfile.BadZipFile):
            return False
    with path.open("rb") as f:
        return f.read(len(_LEGACY_TORCH_HEAD)) == _LEGACY_TORCH_HEAD


def load_official_checkpoint(path: str | Path, unsafe_load: bool = False) -> dict[str, torch.Tensor]:
    """The model state dict of a released checkpoint file (held under ``'model'`` there)."""
    path = Path(path)
    if not path.is_file():
        raise MonocdError(f"{path}: checkpoint not found")
    if not is_torch_file(path):
        raise MonocdError(f"{path}: not a PyTorch checkpoint (neither the zip archive nor the legacy pickle that "
                          "torch.save writes)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not unsafe_load)
    except Exception as err:  # unpickling failures come in many types
        # only the safe loader's refusal of a real checkpoint's objects can be helped by --unsafe-load
        refused = not unsafe_load and isinstance(err, pickle.UnpicklingError)
        if refused:  # torch's message is a page long; its line naming the refused object says it all
            why = next((ln.strip() for ln in str(err).splitlines() if "WeightsUnpickler error" in ln), str(err))
            why = why.split(" Please use")[0].rstrip(".")
            raise MonocdError(f"{path}: the safe loader refuses an object stored in the checkpoint ({why}); if you "
                              "trust the file, retry with --unsafe-load") from None
        raise MonocdError(f"{path}: cannot read the checkpoint: {type(err).__name__}: {err}") from None
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise MonocdError(f"{path}: expected a state dict of tensors, optionally under 'model'")
    return obj


def convert_official_checkpoint(in_path: str | Path, out_path: str | Path, unsafe_load: bool = False,
                                config_for: Callable[[dict], dict] | None = None) -> dict:
    """Reads a released checkpoint, converts it, checks it loads into our model, writes ``out_path``.

    The written file is ``{'model': state_dict, 'model_config': MonoCD kwargs, 'config': resolved config,
    'source': in_path}``; the config is ``config_for(model_config)`` (the command passes
    :func:`monocd.engine.build.converted_config`; this module never imports the engine), left out when
    ``config_for`` is None.
    """
    from monocd.io import atomic_save
    from monocd.models.detector import MonoCD

    official = load_official_checkpoint(in_path, unsafe_load=unsafe_load)
    kwargs = official_model_kwargs(official)
    model = MonoCD(**kwargs)  # type: ignore[arg-type]
    state = convert_official_state_dict(official, stem_names=model.heads.stems.names)
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise MonocdError(
            f"{in_path}: converted weights do not fit the model: missing {result.missing_keys[:5]}, "
            f"unexpected {result.unexpected_keys[:5]}"
        )
    ckpt = {"model": model.state_dict(), "model_config": kwargs, "source": str(in_path)}
    if config_for is not None:
        ckpt["config"] = config_for(kwargs)
    atomic_save(ckpt, out_path)
    return ckpt
