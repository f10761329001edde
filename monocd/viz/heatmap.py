"""Heatmap overlays: an output-map heatmap (class or horizon, ``[Ho, Wo]`` at stride ``down_ratio`` of the
padded canvas) drawn over the original image.

Output pixel ``(x, y)`` sits at padded pixel ``(down_ratio x, down_ratio y)`` and so at image pixel
``(down_ratio x - pad_x, down_ratio y - pad_y)`` (the convention of the targets, docs/interfaces.md); the map
is upsampled with exactly that affine map before cropping away the padding.
"""

from __future__ import annotations

import cv2
import numpy as np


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
