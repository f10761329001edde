"""A small colour legend (class names, line meanings) drawn in a corner of a BGR picture."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX


def draw_legend(image: np.ndarray, entries: Sequence[tuple[str, tuple[int, int, int]]], *,
                corner: str = "top-right", font_scale: float = 0.4, margin: int = 6) -> np.ndarray:
    """Draw ``entries`` (label, BGR colour) as coloured swatches with their labels on a dark box in ``corner``
    (``top-right`` | ``top-left``) of ``image`` (in place) and return it. No entries: unchanged."""
    if not entries:
        return image
    if corner not in ("top-right", "top-left"):
        raise ValueError(f"corner must be top-right or top-left, got {corner!r}")
    sizes = [cv2.getTextSize(text, FONT, font_scale, 1)[0] for text, _ in entries]
    line = max(h for _, h in sizes) + 6
    swatch = 14
    box_w = swatch + 6 + max(w for w, _ in sizes) + 2 * margin
    box_h = line * len(entries) + margin
    x0 = image.shape[1] - box_w - margin if corner == "top-right" else margin
    x0, y0 = max(x0, 0), margin
    cv2.rectangle(image, (x0, y0), (x0 + box_w, y0 + box_h), (20, 20, 20), -1)
    for i, (text, colour) in enumerate(entries):
        y = y0 + margin + i * line + line // 2
        cv2.line(image, (x0 + margin, y), (x0 + margin + swatch, y), colour, 3, cv2.LINE_AA)
        cv2.putText(image, text, (x0 + margin + swatch + 6, y + 4), FONT, font_scale, (235, 235, 235), 1, cv2.LINE_AA)
    return image
