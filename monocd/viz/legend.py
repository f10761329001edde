"""A small colour legend (class names, line meanings) drawn in a corner of a BGR picture, and the entries
every picture uses, so that the same thing has the same name and colour in all of them."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from monocd.viz.bev import text_scale
from monocd.viz.common import CLASS_COLOURS, DETECTION_COLOUR, HORIZON_COLOUR, class_colour

FONT = cv2.FONT_HERSHEY_SIMPLEX


def legend_entries(types: Iterable[str] = (), *, detections: bool = False, horizon: str | None = None,
                   detection_colour: tuple[int, int, int] = DETECTION_COLOUR) -> list[tuple[str, tuple[int, int, int]]]:
    """``(label, BGR colour)`` of a picture's legend: each ground-truth type drawn (``DontCare`` left out; in
    :data:`CLASS_COLOURS` order, unknown types last), then ``"detection (any class)"`` when detections are
    drawn (one colour for all), then the horizon line labelled ``horizon`` (e.g. ``"horizon (predicted)"``)."""
    order = {name: i for i, name in enumerate(CLASS_COLOURS)}
    present = sorted({t for t in types if t != "DontCare"}, key=lambda t: (order.get(t, len(order)), t))
    entries = [(t, class_colour(t)) for t in present]
    if detections:
        entries.append(("detection (any class)", detection_colour))
    if horizon:
        entries.append((horizon, HORIZON_COLOUR))
    return entries


CORNERS = ("top-right", "top-left", "bottom-right", "bottom-left")


def draw_legend(image: np.ndarray, entries: Sequence[tuple[str, tuple[int, int, int]]], *,
                corner: str = "top-right", font_scale: float | None = None, margin: int = 6) -> np.ndarray:
    """Draw ``entries`` (label, BGR colour) as coloured swatches with their labels on a dark box in ``corner``
    (:data:`CORNERS`) of ``image`` (in place) and return it. No entries: unchanged. The text is sized to the
    picture (:func:`~monocd.viz.bev.text_scale`) unless ``font_scale`` is given."""
    if not entries:
        return image
    if corner not in CORNERS:
        raise ValueError(f"corner must be one of {', '.join(CORNERS)}, got {corner!r}")
    if font_scale is None:
        font_scale = 0.85 * text_scale(min(image.shape[:2]))[0]
    sizes = [cv2.getTextSize(text, FONT, font_scale, 1)[0] for text, _ in entries]
    line = max(h for _, h in sizes) + 8
    swatch = int(round(2.5 * line))
    box_w = swatch + 6 + max(w for w, _ in sizes) + 2 * margin
    box_h = line * len(entries) + margin
    x0 = image.shape[1] - box_w - margin if corner.endswith("right") else margin
    y0 = image.shape[0] - box_h - margin if corner.startswith("bottom") else margin
    x0, y0 = max(x0, 0), max(y0, 0)
    cv2.rectangle(image, (x0, y0), (x0 + box_w, y0 + box_h), (20, 20, 20), -1)
    for i, (text, colour) in enumerate(entries):
        y = y0 + margin + i * line + line // 2
        cv2.line(image, (x0 + margin, y), (x0 + margin + swatch, y), colour, 4, cv2.LINE_AA)
        cv2.putText(image, text, (x0 + margin + swatch + 6, y + line // 2 - 4), FONT, font_scale, (235, 235, 235), 1,
                    cv2.LINE_AA)
    return image

