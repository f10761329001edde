"""Shared bits of the drawing code: class colours, label arrays from plain inputs, image composition."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from monocd.data.kitti import KittiObject, LabelArrays, objects_to_arrays

#: BGR colour of every KITTI type (ground truth). Picked so that no two of these, the detection colour and the
#: horizon colour are alike (CIELAB distance >= 30, tests/viz/test_draw.py): legends stay readable.
CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "Car": (0, 200, 255),  # amber
    "Van": (0, 120, 255),  # orange
    "Truck": (20, 80, 150),  # brown
    "Pedestrian": (255, 120, 40),  # blue
    "Person_sitting": (255, 200, 150),  # light blue
    "Cyclist": (60, 220, 60),  # green
    "Tram": (210, 70, 190),  # purple
    "Misc": (0, 140, 120),  # olive
    "DontCare": (150, 150, 150),  # grey
}
DEFAULT_COLOUR: tuple[int, int, int] = (255, 0, 255)  # magenta: a type not listed above
#: Every picture draws detections in this one colour (red), thinner than the ground truth, with their scores.
DETECTION_COLOUR: tuple[int, int, int] = (30, 30, 255)
HORIZON_COLOUR: tuple[int, int, int] = (255, 255, 0)  # cyan


def class_colour(name: str) -> tuple[int, int, int]:
    return CLASS_COLOURS.get(name, DEFAULT_COLOUR)


def as_label_arrays(labels: LabelArrays | Sequence[KittiObject] | None) -> LabelArrays:
    """Accept :class:`LabelArrays`, a list of :class:`KittiObject` or ``None`` (no objects)."""
    if labels is None:
        return objects_to_arrays([])
    if isinstance(labels, LabelArrays):
        return labels
    return objects_to_arrays(list(labels))


def side_by_side(*images: np.ndarray, gap: int = 4, background: tuple[int, int, int] = (255, 255, 255)
                 ) -> np.ndarray:
    """Place BGR (or grey) images left to right, top-aligned, on a canvas as tall as the tallest (no resizing).

    The result is ``max(h) x (sum(w) + gap * (n - 1))``.
    """
    if not images:
        raise ValueError("side_by_side needs at least one image")
    ims = [im if im.ndim == 3 else cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) for im in images]
    height = max(im.shape[0] for im in ims)
    width = sum(im.shape[1] for im in ims) + gap * (len(ims) - 1)
    canvas = np.empty((height, width, 3), dtype=np.uint8)
    canvas[:] = background
    x = 0
    for im in ims:
        canvas[: im.shape[0], x: x + im.shape[1]] = im
        x += im.shape[1] + gap
    return canvas
