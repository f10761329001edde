"""Pictures of predictions: front view + bird's-eye view, per-branch BEV panels (paper Fig. 5), horizon maps.

Thin wrappers over :mod:`monocd.viz` that know about detections with per-branch depths.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from monocd.data.kitti import KittiObject
from monocd.engine.analysis import rebuild_objects
from monocd.engine.inference import DetectionRecords
from monocd.viz import class_colour, draw_bev, frame_view, side_by_side
from monocd.viz.common import HORIZON_COLOUR
from monocd.viz.legend import draw_legend


def with_depth(objects: Sequence[KittiObject], depths: np.ndarray, P2: np.ndarray) -> list[KittiObject]:
    """The detections with their 3D centres moved along the camera ray to ``depths`` (one branch)."""
    if not objects:
        return []
    arr = DetectionRecords(
        cls=np.zeros(len(objects), dtype=np.int64), score=np.array([o.score or 0.0 for o in objects]),
        heat=np.zeros(len(objects)), box2d=np.array([o.box2d for o in objects]),
        dims=np.array([o.dims for o in objects]), location=np.array([o.location for o in objects]),
        alpha=np.array([o.alpha for o in objects]), depths=np.zeros((len(objects), 1)),
        sigmas=np.ones((len(objects), 1)), z_match=np.full(len(objects), np.nan), P2=P2)
    lab = rebuild_objects(arr, np.asarray(depths, dtype=np.float64), ("_",))
    return [KittiObject(o.type, 0.0, 0, o.alpha, o.box2d, o.dims, tuple(map(float, lab.location[i])),
                        float(lab.ry[i]), o.score) for i, o in enumerate(objects)]


def prediction_view(image_bgr: np.ndarray, P2: np.ndarray, detections: Sequence[KittiObject], *,
                    gt=None, plane=None, title: str | None = None) -> np.ndarray:
    """Front view (ground truth if given, detections in red, the predicted horizon) beside the BEV."""
    scale = 2.0 if image_bgr.shape[0] < 300 else 1.0
    return frame_view(image_bgr, gt, P2, plane=plane, dt=list(detections),
                      keypoints=gt is not None, title=title, scale=scale)


def branch_panels(detections: Sequence[KittiObject], branch_depths: np.ndarray, branch_names: Sequence[str],
                  P2: np.ndarray, image_width: int, *, gt=None, side: int = 260,
                  dt_colour: tuple[int, int, int] | None = (60, 60, 255)) -> np.ndarray:
    """Bird's-eye views that differ only in the depth used: combined, then each branch (paper Fig. 5).
    ``dt_colour``: the detections' colour (``None``: their class colours)."""
    bev_args = dict(size=(side, side), p2=P2, image_width=image_width, dt_colour=dt_colour)
    panels = [_titled(draw_bev(gt, list(detections), **bev_args), "z_soft")]

    def columns(prefix: str) -> list[int]:  # the branches by name: any host's own and complementary ones
        return [j for j, n in enumerate(branch_names) if n.startswith(prefix)]

    groups = {"z_dir": columns("direct"), "z_key": columns("key_"), "z_comp": columns("comp_")}
    for name, cols in groups.items():
        name = f"{name} (mean of {len(cols)})" if len(cols) > 1 else name
        if not cols:  # (with no detections the panel still shows the ground truth)
            continue
        z = branch_depths[:, cols].mean(axis=1)
        bev = draw_bev(gt, with_depth(detections, z, P2), **bev_args)
        panels.append(_titled(bev, name))
    return side_by_side(*panels)


#: Height of a ``monocd predict`` picture: the image's, brought into this range (``picture_scale``).
PICTURE_HEIGHT_RANGE = (400, 720)
#: The front view's widest size, unless that would make it lower than the range allows (panoramas).
MAX_FRONT_WIDTH = 1920


def picture_scale(width: int, height: int) -> float:
    """Display scale of a ``width x height`` image in a predict picture: its height clamped to
    :data:`PICTURE_HEIGHT_RANGE`, then smaller if the front view would exceed :data:`MAX_FRONT_WIDTH` (never
    below the range's low end, so every panel keeps one height)."""
    lo, hi = PICTURE_HEIGHT_RANGE
    scale = min(max(height, lo), hi) / height
    if width * scale > MAX_FRONT_WIDTH:
        scale = max(MAX_FRONT_WIDTH / width, lo / height)
    return scale


def prediction_picture(image_bgr: np.ndarray, P2: np.ndarray, detections: Sequence[KittiObject], *,
                       classes: Sequence[str], plane=None, title: str | None = None,
                       branch_depths: np.ndarray | None = None, branch_names: Sequence[str] = ()) -> np.ndarray:
    """The picture of ``monocd predict`` (no ground truth): the front view with the detections in their class
    colours and the predicted horizon, the bird's-eye view, a legend of ``classes``, and with
    ``branch_names`` the per-branch bird's-eye views; every panel as tall as the (scaled) front view.

    The size depends only on the image size (and whether there are branch panels), so the pictures of a
    clip can make a video: a panel's height is the image height clamped to :data:`PICTURE_HEIGHT_RANGE`.
    """
    H, W = image_bgr.shape[:2]
    scale = picture_scale(W, H)
    view = frame_view(image_bgr, None, P2, plane=plane, dt=list(detections), keypoints=False, title=title,
                      scale=scale, dt_colour=None)
    entries = [(name, class_colour(name)) for name in classes]
    if plane is not None:
        entries.append(("horizon (predicted)", HORIZON_COLOUR))
    draw_legend(view, entries)
    if branch_names:
        depths = branch_depths if branch_depths is not None else np.zeros((len(detections), len(branch_names)))
        panels = branch_panels(detections, depths, branch_names, P2, W, side=view.shape[0], dt_colour=None)
        view = side_by_side(view, panels)
    return view


def _titled(image: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image
