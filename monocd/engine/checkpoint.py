"""Checkpoints written atomically, with everything needed to continue the same trajectory.

A checkpoint holds the model, optimizer, scheduler and grad-scaler states, the epoch / iteration counters,
the RNG states (python, numpy, torch CPU and CUDA) and the resolved config. It is written to a temporary file
in the same folder, flushed and fsync'ed, then moved over the old one with ``os.replace`` (atomic on POSIX):
a kill mid-write leaves the previous checkpoint intact (:func:`monocd.io.atomic_save`).
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from monocd.errors import MonocdError
from monocd.io import atomic_save

__all__ = ["atomic_save", "load_checkpoint", "model_state_from", "rng_state", "set_rng_state"]


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise MonocdError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means the same thing to the user
        raise MonocdError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from None


def model_state_from(ckpt: dict, path: str | Path = "<checkpoint>") -> dict:
    """The model weights of a checkpoint written by the trainer (or a bare state dict)."""
    if "model" in ckpt and isinstance(ckpt["model"], dict):
        return ckpt["model"]
    if all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        return ckpt
    raise MonocdError(f"{path}: no model weights found (expected a 'model' entry)")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _listed(items: list[str], limit: int = 6) -> str:
    more = f", ... ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def load_model_weights(model: torch.nn.Module, ckpt: dict, path: str | Path, *, cfg: Any = None,
                       config_name: str | None = None) -> None:
    """Load a checkpoint's weights into ``model``, or say in a few lines why they do not fit.

    The one loader of ``eval``, ``analyze``, ``predict`` and ``train --resume``. On a mismatch the
    :class:`MonocdError` names the missing / unexpected keys and the differing shapes (a few of each), the
    network settings (``model.*``, ``data.classes``) where the checkpoint's config and ``cfg`` differ, and the
    config the checkpoint was trained with (the ``config.yaml`` of its run folder, when there is one).
    """
    path = Path(path)
    state = model_state_from(ckpt, path)
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} in the checkpoint vs {tuple(own[k].shape)} here"
              for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or shapes):
        model.load_state_dict(state)
        return
    lines = [f"{path}: the checkpoint's weights do not fit the network of the config"
             f"{' ' + config_name if config_name else ''} ({len(missing)} missing, {len(unexpected)} unexpected, "
             f"{len(shapes)} differently shaped tensors)"]
    if missing:
        lines.append(f"  missing in the checkpoint: {_listed(missing, 4)}")
    if unexpected:
        lines.append(f"  not in this network: {_listed(unexpected, 4)}")
    if shapes:
        lines.append(f"  shapes differ: {_listed(shapes, 3)}")
    if cfg is not None and isinstance(ckpt.get("config"), dict):
        from monocd.engine.config import config_to_dict

        mine, theirs = _flat(config_to_dict(cfg)), _flat(ckpt["config"])
        keys = [k for k in mine if (k.startswith("model.") or k == "data.classes") and k in theirs
                and mine[k] != theirs[k] and not k.startswith("model.pretrained")]
        if keys:
            lines.append("  network settings that differ (checkpoint vs this config): "
                         + _listed([f"{k}={theirs[k]!r} vs {mine[k]!r}" for k in keys], 8))
    run_cfg = path.parent / "config.yaml"
    if run_cfg.is_file():
        lines.append(f"  the checkpoint was trained with {run_cfg} (pass that config)")
    elif isinstance(ckpt.get("config"), dict):
        lines.append("  pass the config the checkpoint was trained with (its settings are stored in it: "
                     "`monocd predict --ckpt` without --config reads them)")
    else:
        lines.append("  pass the config the checkpoint was trained with")
    raise MonocdError("\n".join(lines))
