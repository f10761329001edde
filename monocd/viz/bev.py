"""Bird's-eye view: box footprints in the camera's (x, z) ground coordinates, x to the right, z up the
image, camera at the bottom centre; grid every ``grid`` metres and, given ``P2`` and the image width, the
camera's field of view. Ground truth is drawn with thick class-coloured outlines and a heading tick,
detections (``dt``) with thin outlines in ``dt_colour`` (or their class colour) and their score.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from monocd.data.kitti import KittiObject, LabelArrays
from monocd.geometry import bev_corners
from monocd.viz.common import as_label_arrays, class_colour


class _Mapper:
    def __init__(self, size: tuple[int, int], x_range: tuple[float, float], z_range: tuple[float, float]) -> None:
        self.w, self.h = size
        self.x0, self.x1 = x_range
        self.z0, self.z1 = z_range

    def __call__(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Metres -> pixel coordinates ``[..., 2]`` (float)."""
        px = (np.asarray(x) - self.x0) / (self.x1 - self.x0) * (self.w - 1)
        py = (self.z1 - np.asarray(z)) / (self.z1 - self.z0) * (self.h - 1)
        return np.stack((px, py), axis=-1)


def _footprints(lab: LabelArrays) -> np.ndarray:
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    return bev_corners(t(lab.location[:, 0]), t(lab.location[:, 2]), t(lab.dims[:, 1]), t(lab.dims[:, 2]),
                       t(lab.ry)).numpy()  # [N, 4, 2] (x, z)


def _draw_boxes(canvas: np.ndarray, lab: LabelArrays, m: _Mapper, *, thickness: int,
                colour: tuple[int, int, int] | None, scores: bool) -> None:
    keep = [i for i, t in enumerate(lab.types) if t != "DontCare"]
    if not keep:
        return
    idx = np.array(keep)
    sub = LabelArrays(types=[lab.types[i] for i in keep], truncated=lab.truncated[idx],
                      occluded=lab.occluded[idx], alpha=lab.alpha[idx], box2d=lab.box2d[idx],
                      dims=lab.dims[idx], location=lab.location[idx], ry=lab.ry[idx],
                      score=lab.score[idx] if len(lab.score) == len(lab) else np.ones(len(keep)))
    poly = m(*_footprints(sub).transpose(2, 0, 1))  # [N, 4, 2] px
    x, z, l, ry = sub.location[:, 0], sub.location[:, 2], sub.dims[:, 2], sub.ry
    centre = m(x, z)  # [N, 2]
    front = m(x + np.cos(ry) * l / 2, z - np.sin(ry) * l / 2)  # heading: object +x is (cos ry, -sin ry) in (x, z)
    for i in range(len(sub)):
        col = colour or class_colour(sub.types[i])
        pts = np.round(np.clip(poly[i], -1e5, 1e5)).astype(np.int32)
        cv2.polylines(canvas, [pts], True, col, thickness, cv2.LINE_AA)
        c, f = np.round(centre[i]).astype(int), np.round(front[i]).astype(int)
        cv2.line(canvas, (int(c[0]), int(c[1])), (int(f[0]), int(f[1])), col, thickness, cv2.LINE_AA)
        if scores:
            cv2.putText(canvas, f"{sub.score[i]:.2f}", (int(pts[:, 0].max()) + 2, int(pts[:, 1].min())),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)


def draw_bev(
    gt: LabelArrays | Sequence[KittiObject] | None = None,
    dt: LabelArrays | Sequence[KittiObject] | None = None,
    *,
    size: tuple[int, int] = (400, 400),
    x_range: tuple[float, float] = (-40.0, 40.0),
    z_range: tuple[float, float] = (0.0, 80.0),
    grid: float = 10.0,
    p2: np.ndarray | None = None,
    image_width: int | None = None,
    dt_colour: tuple[int, int, int] | None = (60, 60, 255),
    scores: bool = True,
    background: tuple[int, int, int] = (30, 30, 30),
) -> np.ndarray:
    """A ``size = (W, H)`` BGR bird's-eye view of ground-truth and/or detected boxes (DontCare skipped).

    ``p2`` and ``image_width`` add the field-of-view lines ``x = (u - cx) z / fx`` at ``u = 0`` and ``W - 1``.
    """
    w, h = int(size[0]), int(size[1])
    canvas = np.empty((h, w, 3), dtype=np.uint8)
    canvas[:] = background
    m = _Mapper((w, h), x_range, z_range)
    grid_col = (70, 70, 70)
    for x in np.arange(np.ceil(x_range[0] / grid) * grid, x_range[1] + 1e-9, grid):
        px = int(round(float(m(x, z_range[0])[0])))
        cv2.line(canvas, (px, 0), (px, h - 1), (110, 110, 110) if abs(x) < 1e-9 else grid_col, 1)
    for z in np.arange(np.ceil(z_range[0] / grid) * grid, z_range[1] + 1e-9, grid):
        py = int(round(float(m(0.0, z)[1])))
        cv2.line(canvas, (0, py), (w - 1, py), grid_col, 1)
        if z > z_range[0]:
            cv2.putText(canvas, f"{z:.0f}m", (2, py - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (140, 140, 140), 1,
                        cv2.LINE_AA)
    cam = m(0.0, 0.0)
    if p2 is not None and image_width is not None:
        p2 = np.asarray(p2, dtype=np.float64).reshape(3, 4)
        fx, cx = p2[0, 0], p2[0, 2]
        for u in (0.0, image_width - 1.0):
            end = m((u - cx) * z_range[1] / fx, z_range[1])
            cv2.line(canvas, (int(round(cam[0])), int(round(cam[1]))), (int(round(end[0])), int(round(end[1]))),
                     (100, 100, 160), 1, cv2.LINE_AA)
    cv2.circle(canvas, (int(round(cam[0])), int(round(cam[1]))), 4, (255, 255, 255), -1)
    if gt is not None:
        _draw_boxes(canvas, as_label_arrays(gt), m, thickness=2, colour=None, scores=False)
    if dt is not None:
        _draw_boxes(canvas, as_label_arrays(dt), m, thickness=1, colour=dt_colour, scores=scores)
    legend = "BEV" + (" gt: thick" if gt is not None else "") + (" pred: thin" if dt is not None else "")
    cv2.putText(canvas, legend, (4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (220, 220, 220), 1, cv2.LINE_AA)
    return canvas
