"""Checkpoints written atomically, with everything needed to continue the same trajectory.

A checkpoint holds the model, optimizer, scheduler and grad-scaler states, the epoch / iteration counters,
the RNG states (python, numpy, torch CPU and CUDA), the resolved config and the sizes of the run's
``metrics.jsonl`` and ``log.txt`` at that moment (``--resume`` cuts them back to those:
:func:`monocd.engine.rundir.rewind_logs`). It is written to a temporary file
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


def warm_start_weights(model: torch.nn.Module, ckpt: dict, path: str | Path, *,
                       source_stems: dict[str, tuple[str, ...]] | None = None,
                       only: tuple[str, ...] = ()) -> list[str]:
    """Start a fine-tuning from a checkpoint of a smaller network (``solver.init_weights``).

    Every tensor of the checkpoint must exist in ``model``: with the same shape it is copied; a fused stem
    (:class:`~monocd.models.heads.FusedStems`, whose output channels are blocks of ``width`` per branch name)
    that differs in size is copied block by block by branch name, ``source_stems[prefix]`` giving the
    checkpoint's branch order for the stem at ``prefix`` (``"heads.stems"``). Tensors of ``model`` the
    checkpoint lacks (the MonoFlex baseline -> MonoCD: the horizon head, the complementary depths' sigma head
    and its stem block) keep their fresh initialisation. Anything else that does not fit is an error naming it.
    ``only`` (module prefixes, e.g. ``("backbone", "neck")``: another host's features) restricts the copy to the
    checkpoint's tensors under them; each prefix must match at least one tensor (a typo is an error).

    Returns the names of ``model``'s state tensors (or ``name[block]`` stem blocks) left at their initialisation.
    """
    from monocd.models.heads import FusedStems

    path = Path(path)
    state = model_state_from(ckpt, path)
    if only:
        def under(k: str, prefix: str) -> bool:
            return k == prefix or k.startswith(prefix + ".")

        missing = [p for p in only if not any(under(k, p) for k in state)]
        if missing:
            raise MonocdError(f"{path}: solver.init_only names {_listed(missing, 4)}, which the checkpoint has no "
                              f"tensors under (its top-level modules: {', '.join(sorted({k.split('.')[0] for k in state}))})")
        state = {k: v for k, v in state.items() if any(under(k, p) for p in only)}
    own = model.state_dict()
    stems = {name: m for name, m in model.named_modules() if isinstance(m, FusedStems)}
    unexpected = [k for k in state if k not in own]
    fresh = [k for k in own if k not in state]
    new = {}
    bad = []
    for k, v in state.items():
        if k not in own:
            continue
        if tuple(v.shape) == tuple(own[k].shape):
            new[k] = v
            continue
        prefix, _, leaf = k.rpartition(".")
        prefix = prefix.rsplit(".", 1)[0] if prefix.endswith((".conv", ".bn")) else prefix
        stem = stems.get(prefix)
        names = (source_stems or {}).get(prefix)
        if stem is None or names is None or v.shape[0] != len(names) * stem.width \
                or tuple(v.shape[1:]) != tuple(own[k].shape[1:]):
            bad.append(f"{k} {tuple(v.shape)} in the checkpoint vs {tuple(own[k].shape)} here")
            continue
        out = own[k].clone()
        for i, name in enumerate(names):
            if name not in stem.names:
                bad.append(f"{k}: the checkpoint's stem block {name!r} is not a branch of this network")
                break
            out[stem.index(name)] = v[i * stem.width:(i + 1) * stem.width]
        new[k] = out
        fresh += [f"{k}[{name}]" for name in stem.names if name not in names]
    if unexpected or bad:
        raise MonocdError(f"{path}: cannot start from these weights: "
                          + "; ".join(filter(None, [unexpected and "not in this network: " + _listed(unexpected, 4),
                                                    bad and "do not fit: " + _listed(bad, 3)])))
    model.load_state_dict({**own, **new})
    return sorted(set(fresh))
