"""Exact box overlaps for the evaluator: 2D image boxes, rotated bird's-eye-view rectangles, 3D boxes.

Everything is float64 numpy and vectorised over pairs. Two call styles exist for every overlap:

* ``*_pairs(a, b)`` scores ``a[i]`` against ``b[i]`` (``[P, ...]`` and ``[P, ...]`` -> ``[P]``); the
  evaluator uses it on the candidate pairs of all frames at once;
* the plain name (``bev_iou(a, b)``) scores every box of ``a`` against every box of ``b``
  (``[N, ...]``, ``[M, ...]`` -> ``[N, M]``), e.g. all pairs of one frame.

Rotated-rectangle intersection is polygon clipping (Sutherland-Hodgman): rectangle A is clipped against
the 4 half-planes of rectangle B, all pairs advancing through the 4 clip steps together. Unlike
intersection-point enumeration plus angular sorting, clipping has no special cases: identical boxes,
shared edges, touching corners and nested boxes fall out of the same arithmetic (a vertex on a clip line
is kept; an edge yields an intersection point only when its end points lie strictly on opposite sides).

Box conventions (KITTI camera frame, see :mod:`monocd.geometry.boxes`):

* BEV box ``(x, z, w, l, ry)``: footprint centre, width, length and yaw; the rectangle is
  :func:`monocd.geometry.bev_corners` (length along the object x axis, width along its z axis).
* 3D box ``(x, y, z, h, w, l, ry)`` with ``(x, y, z)`` the bottom-face centre; since y points down the box
  spans ``[y - h, y]`` vertically.
* 2D box ``(x1, y1, x2, y2)``, area ``(x2 - x1) * (y2 - y1)`` (no +1, as in the KITTI devkit).

A pair whose union is zero (two degenerate boxes) has IoU 0.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "bev_corners_np", "polygon_area", "convex_intersection_area", "bev_intersection_pairs",
    "bev_iou_pairs", "bev_iou", "iou3d_pairs", "bev_and_3d_iou_pairs", "iou3d", "iou2d_pairs", "iou2d",
    "box2d_overlap_pairs",
]


def bev_corners_np(boxes: np.ndarray) -> np.ndarray:
    """Counter-clockwise (x, z) corners ``[..., 4, 2]`` of BEV boxes ``[..., 5]`` = (x, z, w, l, ry).

    The same rectangle, vertex order and yaw convention as :func:`monocd.geometry.bev_corners` (tested to be
    equal), in numpy float64 for the evaluator.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    x, z, w, l, ry = (boxes[..., k] for k in range(5))
    c, s = np.cos(ry), np.sin(ry)
    # footprint corners 3, 2, 1, 0 of box_corners (reversed order = counter-clockwise in (x, z))
    dx = np.stack((-l, -l, l, l), axis=-1) / 2  # [..., 4]
    dz = np.stack((w, -w, -w, w), axis=-1) / 2
    bx = c[..., None] * dx + s[..., None] * dz + x[..., None]
    bz = -s[..., None] * dx + c[..., None] * dz + z[..., None]
    return np.stack((bx, bz), axis=-1)


def polygon_area(poly: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """Signed shoelace area ``[P]`` of polygons ``[P, V, 2]`` (counter-clockwise positive).

    ``count [P]`` says how many leading vertices of each row are used (all ``V`` when omitted).
    """
    poly = np.asarray(poly, dtype=np.float64)
    p, v = poly.shape[:2]
    if count is None:
        count = np.full(p, v)
    idx = np.arange(v)
    valid = idx[None, :] < count[:, None]  # [P, V]
    nxt = np.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)  # [P, V]
    q = np.take_along_axis(poly, nxt[..., None], axis=1)  # [P, V, 2]
    # shift by the first vertex: keeps the products small for far-away boxes (exactness for huge offsets)
    o = poly[:, :1, :]
    a, b = poly - o, q - o
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return 0.5 * np.where(valid, cross, 0.0).sum(axis=1)


def _clip_half_plane(
    poly: np.ndarray, count: np.ndarray, start: np.ndarray, direction: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Clip convex polygons ``[P, V, 2]`` (``count [P]`` vertices) to the left of the directed lines
    ``start [P, 2] + t * direction [P, 2]``; returns the clipped polygons and their vertex counts."""
    p, v = poly.shape[:2]
    idx = np.arange(v)
    valid = idx[None, :] < count[:, None]  # [P, V]
    nxt = np.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)
    rel = poly - start[:, None, :]  # [P, V, 2]
    d = direction[:, None, 0] * rel[..., 1] - direction[:, None, 1] * rel[..., 0]  # [P, V] signed distance
    d_next = np.take_along_axis(d, nxt, axis=1)
    q = np.take_along_axis(poly, nxt[..., None], axis=1)  # [P, V, 2] next vertex
    keep = valid & (d >= 0)
    cross = valid & (((d > 0) & (d_next < 0)) | ((d < 0) & (d_next > 0)))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, d / np.where(cross, d - d_next, 1.0), 0.0)
    inter = poly + t[..., None] * (q - poly)  # [P, V, 2]
    # each edge i -> i+1 emits (vertex i if inside, then the crossing point if it crosses), in order
    pts = np.stack((poly, inter), axis=2).reshape(p, 2 * v, 2)
    emit = np.stack((keep, cross), axis=2).reshape(p, 2 * v)
    new_count = emit.sum(axis=1)
    width = max(int(new_count.max(initial=0)), 1)
    slot = np.cumsum(emit, axis=1) - 1  # [P, 2V]
    rows = np.broadcast_to(np.arange(p)[:, None], emit.shape)
    out = np.zeros((p, width, 2))
    out[rows[emit], slot[emit]] = pts[emit]
    return out, new_count


def convex_intersection_area(poly_a: np.ndarray, poly_b: np.ndarray) -> np.ndarray:
    """Area ``[P]`` of the intersection of convex polygons ``poly_a [P, Va, 2]`` and ``poly_b [P, Vb, 2]``.

    Either vertex order is accepted (B's orientation is read from its signed area; a degenerate B gives 0).
    """
    poly_a = np.asarray(poly_a, dtype=np.float64)
    poly_b = np.asarray(poly_b, dtype=np.float64)
    p = poly_a.shape[0]
    if p == 0:
        return np.zeros(0)
    # work relative to B's first vertex: removes a common large offset before any product is formed
    origin = poly_b[:, :1, :]
    a = poly_a - origin
    b = poly_b - origin
    orient = np.sign(polygon_area(b))  # [P]; +1 counter-clockwise, -1 clockwise, 0 degenerate
    count = np.full(p, a.shape[1])
    vb = b.shape[1]
    for k in range(vb):
        start = b[:, k]
        direction = (b[:, (k + 1) % vb] - start) * orient[:, None]  # inside = left of the edge
        a, count = _clip_half_plane(a, count, start, direction)
    area = np.abs(polygon_area(a, count))
    return np.where(orient == 0, 0.0, area)


def bev_intersection_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection area ``[P]`` of BEV boxes ``a [P, 5]`` and ``b [P, 5]`` (x, z, w, l, ry)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    out = np.zeros(len(a))
    # bounding circles that do not touch cannot overlap: skip the clipping for those pairs
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    near = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= (ra + rb) * (1 + 1e-9)
    if near.any():
        # corners relative to b's centre: a far-away pair of tiny boxes keeps its full relative precision
        an, bn = a[near].copy(), b[near].copy()
        an[:, :2] -= bn[:, :2]
        bn[:, :2] = 0.0
        out[near] = convex_intersection_area(bev_corners_np(an), bev_corners_np(bn))
    return out


def _ratio(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def bev_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU ``[P]`` of ``a [P, 5]`` against ``b [P, 5]`` (x, z, w, l, ry)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    inter = bev_intersection_pairs(a, b)
    union = np.abs(a[:, 2] * a[:, 3]) + np.abs(b[:, 2] * b[:, 3]) - inter
    return _ratio(inter, union)


def iou3d_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU ``[P]`` of ``a [P, 7]`` against ``b [P, 7]`` = (x, y, z, h, w, l, ry), (x, y, z) the bottom
    centre.

    Intersection volume = BEV intersection area x vertical overlap of ``[y - h, y]``; union = the sum of the
    two volumes minus the intersection.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    ya, yb = a[:, 1], b[:, 1]
    overlap_y = np.minimum(ya, yb) - np.maximum(ya - a[:, 3], yb - b[:, 3])
    overlap_y = np.maximum(overlap_y, 0.0)
    inter = np.zeros(len(a))
    touch = overlap_y > 0
    if touch.any():
        bev_a = a[touch][:, [0, 2, 4, 5, 6]]
        bev_b = b[touch][:, [0, 2, 4, 5, 6]]
        inter[touch] = bev_intersection_pairs(bev_a, bev_b) * overlap_y[touch]
    vol_a = np.abs(a[:, 3] * a[:, 4] * a[:, 5])
    vol_b = np.abs(b[:, 3] * b[:, 4] * b[:, 5])
    return _ratio(inter, vol_a + vol_b - inter)


def bev_and_3d_iou_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(BEV IoU [P], 3D IoU [P])`` of 3D boxes ``a [P, 7]`` and ``b [P, 7]``, sharing one BEV intersection
    (what the evaluator needs; equal to :func:`bev_iou_pairs` and :func:`iou3d_pairs`)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    inter = bev_intersection_pairs(a[:, [0, 2, 4, 5, 6]], b[:, [0, 2, 4, 5, 6]])
    bev = _ratio(inter, np.abs(a[:, 4] * a[:, 5]) + np.abs(b[:, 4] * b[:, 5]) - inter)
    overlap_y = np.minimum(a[:, 1], b[:, 1]) - np.maximum(a[:, 1] - a[:, 3], b[:, 1] - b[:, 3])
    overlap_y = np.maximum(overlap_y, 0.0)
    inter3 = inter * overlap_y
    vol_a = np.abs(a[:, 3] * a[:, 4] * a[:, 5])
    vol_b = np.abs(b[:, 3] * b[:, 4] * b[:, 5])
    return bev, _ratio(inter3, vol_a + vol_b - inter3)


def box2d_overlap_pairs(a: np.ndarray, b: np.ndarray, criterion: str = "union") -> np.ndarray:
    """Overlap ``[P]`` of image boxes ``a [P, 4]`` and ``b [P, 4]`` (x1, y1, x2, y2).

    ``criterion``: ``"union"`` = IoU; ``"a"`` = intersection / area of ``a`` (the devkit's test of a
    detection ``a`` against a DontCare region ``b``). Boxes that only touch have overlap 0.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    if criterion == "union":
        area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        return _ratio(inter, area_a + area_b - inter)
    if criterion == "a":
        return _ratio(inter, area_a)
    raise ValueError(f"criterion must be 'union' or 'a', got {criterion!r}")


def iou2d_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Image-box IoU ``[P]`` of ``a [P, 4]`` against ``b [P, 4]``."""
    return box2d_overlap_pairs(a, b, "union")


def _all_pairs(fn, a: np.ndarray, b: np.ndarray, dim: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).reshape(-1, dim)
    b = np.asarray(b, dtype=np.float64).reshape(-1, dim)
    n, m = len(a), len(b)
    ia, ib = np.repeat(np.arange(n), m), np.tile(np.arange(m), n)
    return fn(a[ia], b[ib]).reshape(n, m)


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU ``[N, M]`` of every box of ``a [N, 5]`` against every box of ``b [M, 5]``."""
    return _all_pairs(bev_iou_pairs, a, b, 5)


def iou3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU ``[N, M]`` of every box of ``a [N, 7]`` against every box of ``b [M, 7]``."""
    return _all_pairs(iou3d_pairs, a, b, 7)


def iou2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Image-box IoU ``[N, M]`` of every box of ``a [N, 4]`` against every box of ``b [M, 4]``."""
    return _all_pairs(iou2d_pairs, a, b, 4)
