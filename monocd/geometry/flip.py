"""Horizontal (left-right) flip of an image of width ``W`` and everything attached to it (spec §1.3).

Pixel ``u`` maps to ``W - 1 - u``; camera point ``(x, y, z)`` maps to ``(-x, y, z)``. With
:meth:`Calibration.flipped` the flipped box projects exactly onto the flipped image, and every function here
is its own inverse.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from monocd.geometry.boxes import wrap_angle
from monocd.geometry.camera import Calibration


def flip_calibration(calib: Calibration, width: int | float | Tensor) -> Calibration:
    return calib.flipped(width)


def flip_location(location: Tensor) -> Tensor:
    """``(x, y, z) -> (-x, y, z)`` for ``[..., 3]``."""
    return location * torch.tensor([-1.0, 1.0, 1.0], dtype=location.dtype, device=location.device)


def flip_yaw(angle: Tensor) -> Tensor:
    """``ry -> pi - ry`` (and likewise ``alpha -> pi - alpha``), wrapped to [-pi, pi)."""
    return wrap_angle(math.pi - angle)


def flip_box2d(box: Tensor, width: int | float | Tensor) -> Tensor:
    """``(x1, y1, x2, y2) -> (W - 1 - x2, y1, W - 1 - x1, y2)`` for ``[..., 4]``."""
    x1, y1, x2, y2 = box.unbind(-1)
    return torch.stack((width - 1 - x2, y1, width - 1 - x1, y2), dim=-1)


def flip_plane(plane: Tensor) -> Tensor:
    """``(a, b, c, d) -> (-a, b, c, d)`` for ``[..., 4]``."""
    return plane * torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=plane.dtype, device=plane.device)


def flip_horizon(k: Tensor, b_h: Tensor, width: int | float | Tensor) -> tuple[Tensor, Tensor]:
    """The mirrored line: ``v = k u + b`` becomes ``v = -k u' + (k (W - 1) + b)``."""
    return -k, k * (width - 1) + b_h
