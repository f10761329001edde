"""Bird's-eye view: box footprints in the camera's (x, z) ground coordinates, x to the right, z up the
image, camera at the bottom centre; grid every ``grid`` metres with its distances written up the left edge
and its lateral offsets along the bottom (text sized to the panel, so that it stays legible when a wide
picture is shown scaled down) and, given ``P2`` and the image width, the camera's field of view. Ground truth
is drawn with thick class-coloured outlines and a heading tick, detections (``dt``) with thin outlines in
``dt_colour`` (one colour for all, :data:`~monocd.viz.common.DETECTION_COLOUR` by default) and their score.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from monocd.data.kitti import KittiObject, LabelArrays
from monocd.geometry import bev_corners
from monocd.viz.common import DETECTION_COLOUR, as_label_arrays, class_colour

FONT = cv2.FONT_HERSHEY_SIMPLEX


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
    score_scale = 0.8 * text_scale(min(canvas.shape[:2]))[0]
    for i in range(len(sub)):
        col = colour or class_colour(sub.types[i])
        pts = np.round(np.clip(poly[i], -1e5, 1e5)).astype(np.int32)
        cv2.polylines(canvas, [pts], True, col, thickness, cv2.LINE_AA)
        c, f = np.round(centre[i]).astype(int), np.round(front[i]).astype(int)
        cv2.line(canvas, (int(c[0]), int(c[1])), (int(f[0]), int(f[1])), col, thickness, cv2.LINE_AA)
        if scores:
            cv2.putText(canvas, f"{sub.score[i]:.2f}", (int(pts[:, 0].max()) + 3, int(pts[:, 1].min()) + 4),
                        FONT, score_scale, col, 1, cv2.LINE_AA)


def text_scale(side: int) -> tuple[float, int]:
    """OpenCV font scale and stroke of the axis and panel text of a ``side``-pixel panel: about 3.5 % of the
    side tall (14 px on a 400-px panel), so that a picture shown at half size still reads."""
    scale = float(np.clip(side / 650.0, 0.45, 1.4))
    return scale, 1 if scale < 0.8 else 2


def put_label(canvas: np.ndarray, text: str, org: tuple[int, int], *, scale: float, thickness: int,
              colour: tuple[int, int, int] = (235, 235, 235), align: str = "left") -> tuple[int, int, int, int]:
    """Write ``text`` with its baseline at ``org`` (``align``: which end of the text sits at ``org[0]``; kept
    inside the canvas) on a dark box, so grid and boxes never cross it; returns the box ``(x0, y0, x1, y1)``."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, thickness)
    x = {"left": org[0], "centre": org[0] - tw // 2, "right": org[0] - tw}[align]
    x = int(np.clip(x, 2, max(canvas.shape[1] - tw - 2, 2)))
    y = int(org[1])
    box = (x - 2, y - th - 2, x + tw + 2, y + base)
    cv2.rectangle(canvas, box[:2], box[2:], (30, 30, 30), -1)
    cv2.putText(canvas, text, (x, y), FONT, scale, colour, thickness, cv2.LINE_AA)
    return box


def _tick_step(grid: float, pixels_per_metre: float, label_px: float) -> float:
    """The smallest multiple of ``grid`` whose ticks lie at least ``label_px`` apart."""
    k = max(1, int(np.ceil(label_px / max(grid * pixels_per_metre, 1e-9))))
    return grid * k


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
    dt_colour: tuple[int, int, int] | None = DETECTION_COLOUR,
    scores: bool = True,
    background: tuple[int, int, int] = (30, 30, 30),
) -> np.ndarray:
    """A ``size = (W, H)`` BGR bird's-eye view of ground-truth and/or detected boxes (DontCare skipped).

    ``p2`` and ``image_width`` add the field-of-view lines ``x = (u - cx) z / fx`` at ``u = 0`` and ``W - 1``.
    Distance ticks (``"20 m"``) run up the left edge, lateral ticks (``"-20 m"`` left of the camera, ``"+20 m"``
    right of it) along the bottom, each at a multiple of ``grid`` spaced so that the labels do not touch.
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
    _draw_scales(canvas, m, x_range=x_range, z_range=z_range, grid=grid)
    return canvas


def _draw_scales(canvas: np.ndarray, m: _Mapper, *, x_range: tuple[float, float], z_range: tuple[float, float],
                 grid: float) -> None:
    """The distance ticks up the left edge and the lateral ticks along the bottom (over the boxes); the top
    row is left to the panel's title, and a label that would touch one already written is left out."""
    h, w = canvas.shape[:2]
    scale, thick = text_scale(min(w, h))
    (_, th), base = cv2.getTextSize("0", FONT, scale, thick)
    bottom = h - 5  # baseline of the lateral labels
    title_bottom = th + base + 6  # of title_panel's box
    step = _tick_step(grid, (h - 1) / (z_range[1] - z_range[0]), 2.5 * th)
    for z in np.arange(np.ceil(z_range[0] / step) * step, z_range[1] + 1e-9, step):
        py = int(round(float(m(0.0, z)[1])))
        if z <= z_range[0] or py - 3 - th - 2 <= title_bottom + 1 or py - 3 > bottom - 2 * th - 4:
            continue  # the bottom edge, the title's row and the lateral labels' row
        put_label(canvas, f"{z:.0f} m", (4, py - 3), scale=scale, thickness=thick)
    (lw, _), _ = cv2.getTextSize(f"-{max(abs(x_range[0]), abs(x_range[1])):.0f} m", FONT, scale, thick)
    step = _tick_step(grid, (w - 1) / (x_range[1] - x_range[0]), 1.4 * lw)
    placed: list[tuple[int, int]] = []  # column spans of the lateral labels written, nearest the camera first
    ticks = np.arange(np.ceil(x_range[0] / step) * step, x_range[1] + 1e-9, step)
    for x in sorted(ticks, key=lambda v: (abs(v), v)):
        if abs(x) < 1e-9:
            continue  # the camera dot marks 0
        text = f"{x:+.0f} m"
        px = int(round(float(m(x, z_range[0])[0])))
        (tw, _), _ = cv2.getTextSize(text, FONT, scale, thick)
        x0 = int(np.clip(px - tw // 2, 2, max(w - tw - 2, 2)))  # where put_label places it, centred
        if any(x0 - 8 < b and a < x0 + tw + 8 for a, b in placed):
            continue
        box = put_label(canvas, text, (x0, bottom), scale=scale, thickness=thick)
        placed.append((box[0], box[2]))


def title_panel(image: np.ndarray, text: str) -> np.ndarray:
    """Write a panel's title on a dark box in its top-left corner (in place, sized to the panel) and return it."""
    scale, thick = text_scale(min(image.shape[:2]))
    (_, th), _ = cv2.getTextSize(text, FONT, scale, thick)
    put_label(image, text, (6, th + 6), scale=scale, thickness=thick, colour=(255, 255, 255))
    return image
