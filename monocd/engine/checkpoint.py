"""Checkpoints written atomically, with everything needed to continue the same trajectory.

A checkpoint holds the model, optimizer, scheduler and grad-scaler states, the epoch / iteration counters,
the RNG states (python, numpy, torch CPU and CUDA) and the resolved config. It is written to a temporary file
in the same folder, flushed and fsync'ed, then moved over the old one with ``os.replace`` (atomic on POSIX):
a kill mid-write leaves the previous checkpoint intact (:func:`monocd.io.atomic_save`).
"""

from __future__ import annotations

import random
from pathlib import Path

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
