"""Pictures of predictions: front view + bird's-eye view, per-branch BEV panels (paper Fig. 5), horizon maps.

Thin wrappers over :mod:`monocd.viz` that know about detections with per-branch depths.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from monocd.data.kitti import KittiObject
from monocd.viz import draw_bev, frame_view, side_by_side


def with_depth(objects: Sequence[KittiObject], depths: np.ndarray, P2: np.ndarray) -> list[KittiObject]:
    """The detections with their 3D centres moved along the camera ray to ``depths`` (one branch)."""
    from monocd.engine.analysis import rebuild_objects
    from monocd.engine.inference import DetectionRecords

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
    return frame_view(image_bgr, gt if gt is not None else [], P2, plane=plane, dt=list(detections),
                      keypoints=gt is not None, title=title, scale=scale)


def branch_panels(detections: Sequence[KittiObject], branch_depths: np.ndarray, branch_names: Sequence[str],
                  P2: np.ndarray, image_width: int, *, gt=None, side: int = 260) -> np.ndarray:
    """Bird's-eye views that differ only in the depth used: combined, then each branch (paper Fig. 5)."""
    panels = [_titled(draw_bev(gt, list(detections), size=(side, side), p2=P2, image_width=image_width), "z_soft")]
    groups = {"z_dir": [0], "z_key (mean of 3)": [1, 2, 3], "z_comp (mean of 3)": [4, 5, 6]}
    for name, cols in groups.items():
        cols = [c for c in cols if c < len(branch_names)]
        if not cols:  # (with no detections the panel still shows the ground truth)
            continue
        z = branch_depths[:, cols].mean(axis=1)
        bev = draw_bev(gt, with_depth(detections, z, P2), size=(side, side), p2=P2, image_width=image_width)
        panels.append(_titled(bev, name))
    return side_by_side(*panels)


def _titled(image: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image
