"""One frame's picture: the front view with ground truth (and detections) and the legend (class colours, the
detection colour, the horizon) in its top-right corner (sky: no box is drawn that high), next to the
bird's-eye view."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np
import torch

from monocd.data.kitti import KittiObject, LabelArrays
from monocd.geometry import Calibration
from monocd.viz.bev import draw_bev, title_panel
from monocd.viz.common import DETECTION_COLOUR, as_label_arrays, side_by_side
from monocd.viz.front import draw_front, horizon_from_plane
from monocd.viz.legend import draw_legend, legend_entries

#: The bird's-eye view is square, as tall as the front image but at least this many pixels.
MIN_BEV_SIZE = 400


def display_scale(image_height: int, min_height: int = 300) -> int:
    """Integer enlargement that makes a small image at least ``min_height`` rows tall for display (1 if it is)."""
    return max(1, -(-int(min_height) // max(int(image_height), 1)))


def bev_side(image_height: int) -> int:
    """Side of the square bird's-eye view placed next to an image of ``image_height`` rows."""
    return max(int(image_height), MIN_BEV_SIZE)


def _scaled(image: np.ndarray, p2: np.ndarray, gt, dt, scale: float):
    """The image resized by ``scale`` with its ``P2`` and the labels' 2D boxes (pixel centres kept aligned)."""
    h, w = image.shape[:2]
    nw, nh = max(int(round(w * scale)), 1), max(int(round(h * scale)), 1)
    sx, sy = nw / w, nh / h
    image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    p2 = Calibration(torch.as_tensor(np.asarray(p2, dtype=np.float64))).scaled(sx, sy).P.numpy()
    factor = np.array([sx, sy, sx, sy])
    offset = np.array([0.5 * sx - 0.5, 0.5 * sy - 0.5] * 2)
    out = []
    for lab in (gt, dt):
        if lab is None:
            out.append(None)
            continue
        lab = as_label_arrays(lab)
        out.append(replace(lab, box2d=lab.box2d * factor + offset))
    return image, p2, out[0], out[1]


def frame_view(
    image: np.ndarray,
    gt: LabelArrays | Sequence[KittiObject] | None,
    p2: np.ndarray,
    *,
    plane: np.ndarray | Sequence[float] | None = None,
    dt: LabelArrays | Sequence[KittiObject] | None = None,
    keypoints: bool = True,
    title: str | None = None,
    x_range: tuple[float, float] = (-40.0, 40.0),
    z_range: tuple[float, float] = (0.0, 80.0),
    gap: int = 4,
    scale: float = 1.0,
    dt_colour: tuple[int, int, int] = DETECTION_COLOUR,
    bev: bool = True,
    horizon_label: str = "horizon",
    bev_title: str = "bird's-eye view",
) -> np.ndarray:
    """Front view (gt boxes, keypoints, the horizon of ``plane`` when given, detections thinner in red with
    their class and score, the legend of :func:`~monocd.viz.legend.legend_entries` top right, the horizon
    named ``horizon_label``) beside a square bird's-eye view of side :func:`bev_side` titled ``bev_title``.

    ``scale`` enlarges the front view (image resized, ``P2`` and 2D boxes scaled to match), for small images.
    ``dt_colour``: the detections' one colour (default :data:`~monocd.viz.common.DETECTION_COLOUR`).
    The result is ``max(H', S)`` rows by ``W' + gap + S`` columns for the (scaled) ``H' x W'`` image and BEV
    side ``S = bev_side(H')``. ``bev=False``: the front view alone (``H' x W'``), for callers that draw their
    own bird's-eye panels.
    """
    if scale != 1.0:
        image, p2, gt, dt = _scaled(image, p2, gt, dt, scale)
    horizon = horizon_from_plane(plane, p2) if plane is not None else None
    front = draw_front(image, gt, p2, horizon=horizon, keypoints=keypoints)
    if dt is not None:
        front = draw_front(front, dt, p2, keypoints=False, colour=dt_colour, thickness=1, scores=True,
                           dontcare=False, copy=False)
    if title:
        title_panel(front, title)
    draw_legend(front, legend_entries(as_label_arrays(gt).types, detections=dt is not None, detection_colour=dt_colour,
                                      horizon=horizon_label if horizon is not None else None))
    if not bev:
        return front
    side = bev_side(image.shape[0])
    view = draw_bev(gt, dt, size=(side, side), x_range=x_range, z_range=z_range, p2=p2, image_width=image.shape[1],
                    dt_colour=dt_colour)
    title_panel(view, bev_title)
    return side_by_side(front, view, gap=gap)
