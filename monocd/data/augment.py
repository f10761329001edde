"""Training augmentation: the horizontal flip (spec §1.3), the only augmentation of the released config.

The flip happens on the original (unpadded) image, before padding and target encoding, and changes the
image, the calibration, the labels and the ground plane together, so every target (and the horizon)
follows from the flipped inputs. All formulas are :mod:`monocd.geometry`'s; :meth:`Calibration.flipped`
is exact (the flipped box projects exactly onto the flipped image).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from monocd.data.kitti import LabelArrays
from monocd.geometry import Calibration, flip_box2d, flip_location, flip_plane, flip_yaw


def flip_labels(objects: LabelArrays, width: int) -> LabelArrays:
    """Mirror the objects of an image ``width`` px wide: ``x -> -x``, ``ry, alpha -> pi - .``, boxes
    ``(x1, x2) -> (W-1-x2, W-1-x1)``. DontCare rows (location -1000) are mirrored the same way."""
    if len(objects) == 0:
        return dataclasses.replace(objects)
    t = torch.from_numpy
    return dataclasses.replace(
        objects,
        alpha=flip_yaw(t(np.asarray(objects.alpha, np.float64))).numpy(),
        box2d=flip_box2d(t(np.asarray(objects.box2d, np.float64)), width).numpy(),
        location=flip_location(t(np.asarray(objects.location, np.float64))).numpy(),
        ry=flip_yaw(t(np.asarray(objects.ry, np.float64))).numpy(),
    )


def flip_p2(P2: np.ndarray, width: int) -> np.ndarray:
    """The ``[3, 4]`` P2 of the mirrored image (exact; see :meth:`Calibration.flipped`)."""
    return Calibration(torch.from_numpy(np.asarray(P2, np.float64))).flipped(width).P.numpy()


def flip_plane_np(plane: np.ndarray) -> np.ndarray:
    """``(a, b, c, d) -> (-a, b, c, d)``."""
    return flip_plane(torch.from_numpy(np.asarray(plane, np.float64))).numpy()


def hflip_sample(image: np.ndarray, P2: np.ndarray, objects: LabelArrays, plane: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, LabelArrays, np.ndarray]:
    """Flip an ``[H, W, 3]`` image (returned as a mirrored view, no copy) with its ``P2``, labels and ground
    plane."""
    width = image.shape[1]
    return (image[:, ::-1], flip_p2(P2, width), flip_labels(objects, width),
            flip_plane_np(plane))
