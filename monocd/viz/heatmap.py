"""Heatmap overlays: an output-map heatmap (class or horizon, ``[Ho, Wo]`` at stride ``down_ratio`` of the
padded canvas) drawn over the original image.

Output pixel ``(x, y)`` sits at padded pixel ``(down_ratio x, down_ratio y)`` and so at image pixel
``(down_ratio x - pad_x, down_ratio y - pad_y)`` (the convention of the targets, docs/reference/interfaces.md); the map
is upsampled with exactly that affine map before cropping away the padding.
"""

from __future__ import annotations

import cv2
import numpy as np

from monocd.viz.bev import FONT, text_scale


def heatmap_to_image(heat: np.ndarray, image_size: tuple[int, int], *, pad: tuple[int, int] = (0, 0),
                     down_ratio: int = 4) -> np.ndarray:
    """Resample ``heat [Ho, Wo]`` (float) onto the ``image_size = (W, H)`` pixels of the original image."""
    w, h = int(image_size[0]), int(image_size[1])
    m = np.array([[down_ratio, 0.0, -pad[0]], [0.0, down_ratio, -pad[1]]], dtype=np.float64)
    return cv2.warpAffine(np.asarray(heat, dtype=np.float32), m, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def overlay_heatmap(image: np.ndarray, heat: np.ndarray, *, pad: tuple[int, int] = (0, 0), down_ratio: int = 4,
                    alpha: float = 0.5, colormap: int = cv2.COLORMAP_JET) -> np.ndarray:
    """Blend a colour-mapped heatmap (values in [0, 1]) over a BGR image; zero heat leaves the image as is."""
    h, w = image.shape[:2]
    up = np.clip(heatmap_to_image(heat, (w, h), pad=pad, down_ratio=down_ratio), 0.0, 1.0)  # [H, W]
    colour = cv2.applyColorMap((up * 255).astype(np.uint8), colormap).astype(np.float32)
    a = (alpha * up)[..., None]
    return np.clip(image.astype(np.float32) * (1 - a) + colour * a, 0, 255).astype(np.uint8)


def colour_bar(height: int, *, colormap: int = cv2.COLORMAP_JET, label: str = "value",
               ticks: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0), width: int = 90,
               background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """A vertical ``height x width`` (wider if ``label`` needs it) BGR colour bar of ``colormap`` over [0, 1] (1 at the top) with ``ticks``
    written beside it and ``label`` above, to place next to :func:`overlay_heatmap` pictures (which blend the
    same colours, the more opaque the higher the value)."""
    scale, thick = text_scale(max(height, 300))
    scale *= 0.85
    (_, th), _ = cv2.getTextSize("0", FONT, scale, thick)
    width = max(width, cv2.getTextSize(label, FONT, scale, thick)[0][0] + 6)  # the label fits
    bar = np.empty((height, width, 3), dtype=np.uint8)
    bar[:] = background
    top, bottom = 2 * th + 12, height - th // 2 - 6  # rows of the values 1 and 0
    x0, x1 = 6, 26
    values = np.linspace(1.0, 0.0, max(bottom - top + 1, 2))  # [rows]
    strip = cv2.applyColorMap((values * 255).astype(np.uint8)[:, None], colormap)  # [rows, 1, 3]
    bar[top: top + len(values), x0:x1] = strip
    cv2.rectangle(bar, (x0 - 1, top - 1), (x1, top + len(values)), (0, 0, 0), 1)
    for t in ticks:
        y = int(round(top + (1.0 - t) * (len(values) - 1)))
        cv2.line(bar, (x1, y), (x1 + 4, y), (0, 0, 0), 1)
        cv2.putText(bar, f"{t:g}", (x1 + 7, y + th // 2), FONT, scale, (0, 0, 0), thick, cv2.LINE_AA)
    cv2.putText(bar, label, (2, th + 4), FONT, scale, (0, 0, 0), thick, cv2.LINE_AA)
    return bar
