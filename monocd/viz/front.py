"""Front (camera) view: projected 3D boxes with their front face marked, the 10 keypoints, 2D boxes and the
horizon line, drawn on a BGR image with OpenCV.

Boxes are projected with the full ``P2`` (:class:`monocd.geometry.Calibration`); edges that pass behind
the camera are clipped at a small depth in 3D before projection, so objects beside or behind the camera
never produce wild lines.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from monocd.data.kitti import KittiObject, LabelArrays
from monocd.geometry import Calibration, box_keypoints, plane_to_horizon
from monocd.viz.bev import put_label, text_scale
from monocd.viz.common import HORIZON_COLOUR, as_label_arrays, class_colour

# 12 box edges plus the two diagonals of the front face (corners 0, 1, 5, 4), which mark the heading.
_EDGES = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7),
                   (0, 5), (1, 4)])
_FRONT_EDGES = {0, 4, 8, 9, 12, 13}  # drawn thicker
_Z_NEAR = 0.1


def horizon_from_plane(plane: np.ndarray | Sequence[float], p2: np.ndarray) -> tuple[float, float]:
    """``(k, b)`` of the horizon ``v = k u + b`` of a ground plane ``(a, b, c, d)`` under ``P2``."""
    k, b = plane_to_horizon(torch.as_tensor(np.asarray(plane, dtype=np.float64)),
                            Calibration(torch.as_tensor(np.asarray(p2, dtype=np.float64))))
    return float(k), float(b)


def draw_horizon(image: np.ndarray, k: float, b: float, *, colour: tuple[int, int, int] = HORIZON_COLOUR,
                 thickness: int = 1, label: str | None = "horizon") -> np.ndarray:
    """Draw the line ``v = k u + b`` across ``image`` (in place) and return it."""
    w = image.shape[1]
    p0 = (0, int(round(b)))
    p1 = (w - 1, int(round(k * (w - 1) + b)))
    if abs(p0[1]) < 1e6 and abs(p1[1]) < 1e6:
        cv2.line(image, p0, p1, colour, thickness, cv2.LINE_AA)
        if label:
            cv2.putText(image, label, (4, int(round(b)) - 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.75 * text_scale(image.shape[0])[0], colour, 1, cv2.LINE_AA)
    return image


def _keypoints(labels: LabelArrays) -> np.ndarray:
    """The 10 keypoints ``[N, 10, 3]`` of the labelled boxes."""
    t = torch.as_tensor
    return box_keypoints(t(labels.location, dtype=torch.float64), t(labels.dims, dtype=torch.float64),
                         t(labels.ry, dtype=torch.float64)).numpy()


def _project(p2: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv, depth = Calibration(torch.as_tensor(np.asarray(p2, dtype=np.float64))).project(
        torch.as_tensor(points, dtype=torch.float64))
    return uv.numpy(), depth.numpy()


def _clipped_edges(kp: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box edges ``[N, E, 2, 2]`` in pixels after clipping at depth ``_Z_NEAR``, and ``[N, E]`` visibility."""
    a, b = kp[:, _EDGES[:, 0]], kp[:, _EDGES[:, 1]]  # [N, E, 3]
    za, zb = a[..., 2:3], b[..., 2:3]
    visible = (za[..., 0] > _Z_NEAR) | (zb[..., 0] > _Z_NEAR)
    t = np.clip((_Z_NEAR - za) / np.where(np.abs(zb - za) < 1e-12, 1e-12, zb - za), 0.0, 1.0)
    a2 = np.where(za < _Z_NEAR, a + t * (b - a), a)
    b2 = np.where(zb < _Z_NEAR, a + t * (b - a), b)
    uv, _ = _project(p2, np.stack((a2, b2), axis=2))  # [N, E, 2, 2]
    return uv, visible


def _pt(p: np.ndarray) -> tuple[int, int]:
    x, y = np.clip(p, -1e5, 1e5)
    return int(round(float(x))), int(round(float(y)))


def draw_front(
    image: np.ndarray,
    labels: LabelArrays | Sequence[KittiObject] | None,
    p2: np.ndarray,
    *,
    horizon: tuple[float, float] | None = None,
    keypoints: bool = True,
    box2d: bool = False,
    dontcare: bool = True,
    colour: tuple[int, int, int] | None = None,
    thickness: int = 2,
    scores: bool = False,
    copy: bool = True,
) -> np.ndarray:
    """Draw 3D boxes (front face crossed and thicker), keypoints and optionally 2D boxes and the horizon.

    Args:
        image: ``[H, W, 3]`` uint8 BGR (a grey image is converted).
        labels: the objects (:class:`LabelArrays` or KITTI objects); ``DontCare`` entries are drawn as
            grey 2D rectangles when ``dontcare``.
        p2: ``[3, 4]`` projection matrix of this image.
        horizon: ``(k, b)`` of ``v = k u + b`` to draw (see :func:`horizon_from_plane`).
        keypoints: draw the 8 corners (small dots), bottom centre (filled, white ring) and top centre.
        box2d: draw the labels' 2D boxes too (thin).
        colour: one colour for every box (e.g. predictions); default per class (``CLASS_COLOURS``).
        scores: write each object's class and score above its box (for detections).
        copy: draw on a copy (default) instead of in place.
    Returns:
        The drawn image.
    """
    out = image.copy() if copy else image
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    lab = as_label_arrays(labels)
    p2 = np.asarray(p2, dtype=np.float64).reshape(3, 4)
    if horizon is not None:
        draw_horizon(out, *horizon)
    is_dc = np.array([t == "DontCare" for t in lab.types], dtype=bool).reshape(len(lab))
    if dontcare:
        for i in np.flatnonzero(is_dc):
            x1, y1, x2, y2 = lab.box2d[i]
            cv2.rectangle(out, _pt((x1, y1)), _pt((x2, y2)), class_colour("DontCare"), 1, cv2.LINE_4)
    keep = np.flatnonzero(~is_dc)
    if len(keep) == 0:
        return out
    sub = LabelArrays(types=[lab.types[i] for i in keep], truncated=lab.truncated[keep],
                      occluded=lab.occluded[keep], alpha=lab.alpha[keep], box2d=lab.box2d[keep],
                      dims=lab.dims[keep], location=lab.location[keep], ry=lab.ry[keep],
                      score=lab.score[keep] if len(lab.score) == len(lab) else np.ones(len(keep)))
    kp = _keypoints(sub)  # [N, 10, 3]
    edges, visible = _clipped_edges(kp, p2)  # [N, E, 2, 2], [N, E]
    kuv, kdepth = _project(p2, kp)  # [N, 10, 2], [N, 10]
    order = np.argsort(-sub.location[:, 2])  # far first, so near boxes stay on top
    score_scale = 0.75 * text_scale(out.shape[0])[0]
    for i in order:
        col = colour or class_colour(sub.types[i])
        if box2d:
            x1, y1, x2, y2 = sub.box2d[i]
            cv2.rectangle(out, _pt((x1, y1)), _pt((x2, y2)), col, 1, cv2.LINE_AA)
        for e in np.flatnonzero(visible[i]):
            t = thickness + 1 if e in _FRONT_EDGES else thickness
            cv2.line(out, _pt(edges[i, e, 0]), _pt(edges[i, e, 1]), col, max(t - (e >= 12), 1), cv2.LINE_AA)
        if keypoints:
            for j in range(10):
                if kdepth[i, j] <= _Z_NEAR:
                    continue
                p = _pt(kuv[i, j])
                if j < 8:
                    cv2.circle(out, p, max(thickness, 2), col, -1, cv2.LINE_AA)
                else:  # bottom (8) and top (9) centres
                    cv2.circle(out, p, thickness + 2, (255, 255, 255), -1, cv2.LINE_AA)
                    cv2.circle(out, p, thickness + 1, col if j == 9 else (0, 0, 255), -1, cv2.LINE_AA)
        if scores:
            top = kuv[i][kdepth[i] > _Z_NEAR]
            if len(top):
                x, y = top[:, 0].min(), top[:, 1].min()
                put_label(out, f"{sub.types[i]} {sub.score[i]:.2f}", _pt((x, y - 4)), scale=score_scale, thickness=1,
                          colour=col)
    return out
