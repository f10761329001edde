"""Training targets of one image for every head (spec §1.2, §1.5, §2, §4), as a pure numpy function.

:func:`encode_targets` takes the objects of a frame (KITTI label convention: bottom-face centre, dims
``(h, w, l)``), its ``P2``, ground plane and image size, and returns the per-image rows of the Batch table
of ``docs/reference/interfaces.md`` (no batch dimension, numpy arrays). Every formula on boxes, cameras and planes
comes from :mod:`monocd.geometry`; this module only decides which objects become targets and rasterises
them.

Coordinates: "img px" are pixels of the original image; the image sits centred on a ``canvas`` with
``pad = ((Wc - W) // 2, (Hc - H) // 2)``, and "out px" are ``(img px + pad) / down_ratio`` (so output pixel
``i`` is at padded pixel ``down_ratio * i``, as in the released code).

Where we differ from the released code (each harmless for valid KITTI data, each an index error or
garbage there otherwise): more than ``max_objects`` objects keep the nearest ones and count the rest in
``n_dropped`` (their heatmap peaks are still drawn, so they are not taught as background); the
projected-box test for the 2D box target also requires every corner in front of the camera; the
boundary heatmap zeroes the radius across the border it lies on instead of asserting that one radius is
0; rounding is ``floor(x + 0.5)`` everywhere (numpy's banker's rounding only differs on exact halves).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache

import numpy as np
import torch

from monocd.data.kitti import LabelArrays
from monocd.errors import MonocdError
from monocd.geometry import (
    Calibration,
    alpha_from_ry,
    box_center,
    box_keypoints,
    plane_to_horizon,
    project_boxes_2d,
    wrap_angle,
)

#: Multi-bin orientation (spec §2.4): bin centres and the half-width ``pi/4 + (pi/2)/6 = pi/3`` (+-60 deg).
ORI_BIN_CENTERS = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
ORI_BIN_HALF_WIDTH = math.pi / 3

#: Keypoint index permutation under a horizontal flip (corner (dx, dz) -> (dx, -dz): 0<->1, 2<->3, ...).
FLIP_KEYPOINT_PERM = (1, 0, 3, 2, 5, 4, 7, 6, 8, 9)
#: Depth-group permutation under a flip (corner_02 <-> corner_13) and orientation-bin permutation (0 <-> pi).
FLIP_DEPTH_GROUP_PERM = (0, 2, 1)
FLIP_ORI_BIN_PERM = (2, 1, 0, 3)


@dataclass(frozen=True)
class FilterConfig:
    """Annotation filters of spec §1.2; defaults are the released (strict) config.

    An object is dropped when ``occluded > max_occlusion``, ``truncated > max_truncation``, its label box
    is lower than ``min_box_height`` px, or ``z`` is outside ``[min_depth, max_depth]`` (steps 1-3; ``None``
    disables a test); when ``truncated >= anno_truncation`` and the chosen box's smaller side is
    ``<= anno_min_size`` px (step 5); and, with ``consider_outside=False``, when its projected 3D centre
    leaves the image (step 6).
    """

    max_occlusion: int | None = 2
    max_truncation: float | None = 0.5
    min_box_height: float = 25.0
    min_depth: float = 2.0
    max_depth: float = 65.0
    anno_truncation: float | None = 0.9
    anno_min_size: float = 20.0
    consider_outside: bool = True

    @classmethod
    def lenient(cls) -> FilterConfig:
        """MonoFlex's defaults: no strict filter (only ``z > 0`` and the ``[0.9, 20]`` annotation filter)."""
        return cls(max_occlusion=None, max_truncation=None, min_box_height=0.0, min_depth=0.0,
                   max_depth=math.inf)


@dataclass(frozen=True)
class TargetConfig:
    """Every setting of :func:`encode_targets` (defaults = released config); ``encode_targets(...,
    **cfg.kwargs())`` maps it 1:1."""

    classes: tuple[str, ...] = ("Car",)
    canvas: tuple[int, int] = (1280, 384)  # (W, H) of the padded input
    down_ratio: int = 4
    max_objects: int = 40
    filters: FilterConfig = field(default_factory=FilterConfig)
    heatmap_ratio: float = 0.5  # boundary (1-D) Gaussian radius = ratio * box extent (spec §1.5)
    min_overlap: float = 0.7  # CenterNet radius rule
    adjust_boundary_heatmap: bool = True
    keypoint_visible_modify: bool = True
    horizon_radius: int = 2

    def kwargs(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# -- small helpers ---------------------------------------------------------------------------------------


def canvas_layout(image_size: tuple[int, int], canvas: tuple[int, int], down_ratio: int
                  ) -> tuple[tuple[int, int], tuple[int, int]]:
    """``(pad_x, pad_y), (Wo, Ho)`` for an image of ``(W, H)`` on ``canvas``; errors say what to set."""
    W, H = int(image_size[0]), int(image_size[1])
    Wc, Hc = int(canvas[0]), int(canvas[1])
    if Wc % down_ratio or Hc % down_ratio:
        raise MonocdError(f"canvas {Wc}x{Hc} must be a multiple of the down ratio {down_ratio}")
    if W > Wc or H > Hc:
        raise MonocdError(
            f"image {W}x{H} is larger than the canvas {Wc}x{Hc}; images are padded, never resized: set the "
            f"canvas (config data.canvas) to at least {max(W, Wc)}x{max(H, Hc)} (multiples of {down_ratio}, e.g. "
            f"{-(-max(W, Wc) // down_ratio) * down_ratio}x{-(-max(H, Hc) // down_ratio) * down_ratio})"
        )
    return ((Wc - W) // 2, (Hc - H) // 2), (Wc // down_ratio, Hc // down_ratio)


def valid_region(image_size: tuple[int, int], pad: tuple[int, int], down_ratio: int) -> tuple[int, int, int, int]:
    """``(x_min, y_min, x_max, y_max)``: the output pixels covered by the real image (spec §1.4)."""
    W, H = image_size
    px, py = pad
    return (-(-px // down_ratio), -(-py // down_ratio), (px + W - 1) // down_ratio, (py + H - 1) // down_ratio)


def edge_indices(image_size: tuple[int, int], pad: tuple[int, int], down_ratio: int,
                 out_size: tuple[int, int]) -> tuple[np.ndarray, int]:
    """The valid-region border loop for edge fusion (spec §2.6): ``([2 (Wo + Ho), 2] int64 (x, y), edge_len)``.

    Left edge top->bottom, bottom edge left->right, right edge bottom->top, top edge right->left; the
    closing point (a copy of the first) is stored at row ``edge_len`` as the released code does.
    """
    x0, y0, x1, y1 = valid_region(image_size, pad, down_ratio)
    ys = np.arange(y0, y1)
    xs = np.arange(x0, x1)
    loop = np.concatenate([
        np.stack([np.full_like(ys, x0), ys], 1),
        np.stack([xs, np.full_like(xs, y1)], 1),
        np.stack([np.full_like(ys, x1), ys[::-1] + 1], 1),
        np.stack([np.arange(x1, x0 - 1, -1), np.full(x1 - x0 + 1, y0)], 1),
    ]).astype(np.int64)
    out = np.zeros((2 * (out_size[0] + out_size[1]), 2), dtype=np.int64)
    n = min(len(loop), len(out))
    out[:n] = loop[:n]
    return out, max(len(loop) - 1, 0)


def gaussian_radius_cases(height: np.ndarray, width: np.ndarray, min_overlap: float = 0.7) -> np.ndarray:
    """The three CornerNet cases' roots ``[3, N]`` for boxes ``[N]`` (out px), each in CenterNet's form
    ``(b + sqrt(b^2 - 4ac)) / 2`` (spec §2.1): cases 2 and 3 keep CenterNet's ``/ 2`` where the quadratic
    formula has ``/ (2a)``. Kept apart from :func:`gaussian_radius` so the quirk can be pinned: for every
    ``0 < min_overlap < 1`` case 3 is the smallest root, and a "corrected" case 2 (``/ 8``) would stay
    above it (by at least 1.45x), so the radius alone cannot show it."""
    h, w, o = np.asarray(height, float), np.asarray(width, float), min_overlap
    b1, c1 = h + w, w * h * (1 - o) / (1 + o)
    r1 = (b1 + np.sqrt(np.maximum(b1 ** 2 - 4 * c1, 0))) / 2
    b2, c2 = 2 * (h + w), (1 - o) * w * h
    r2 = (b2 + np.sqrt(np.maximum(b2 ** 2 - 16 * c2, 0))) / 2
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + np.sqrt(np.maximum(b3 ** 2 - 4 * a3 * c3, 0))) / 2
    return np.stack((r1, r2, r3))


def gaussian_radius(height: np.ndarray, width: np.ndarray, min_overlap: float = 0.7) -> np.ndarray:
    """CenterNet's heatmap radius for boxes ``[N]`` (out px): the smallest of
    :func:`gaussian_radius_cases`' three roots (spec §2.1)."""
    return gaussian_radius_cases(height, width, min_overlap).min(0)


@lru_cache(maxsize=256)
def gaussian_kernel(rx: int, ry: int) -> np.ndarray:
    """``[2 ry + 1, 2 rx + 1]`` float32 Gaussian with sigma ``(2 r + 1) / 6`` per axis, peak 1, values under
    ``eps * max`` zeroed (CenterNet's ``gaussian2D`` / MonoFlex's elliptical variant). Read-only."""
    sx, sy = (2 * rx + 1) / 6, (2 * ry + 1) / 6
    x = np.arange(-rx, rx + 1, dtype=np.float64)[None, :]
    y = np.arange(-ry, ry + 1, dtype=np.float64)[:, None]
    g = np.exp(-(x * x) / (2 * sx * sx) - (y * y) / (2 * sy * sy))
    g[g < np.finfo(g.dtype).eps * g.max()] = 0
    g = g.astype(np.float32)
    g.setflags(write=False)
    return g


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, rx: int, ry: int) -> None:
    """Max-merge :func:`gaussian_kernel` centred at integer ``(cx, cy)`` into ``heat [Ho, Wo]`` in place."""
    Ho, Wo = heat.shape
    x0, x1 = max(cx - rx, 0), min(cx + rx + 1, Wo)
    y0, y1 = max(cy - ry, 0), min(cy + ry + 1, Ho)
    if x0 >= x1 or y0 >= y1:
        return
    g = gaussian_kernel(rx, ry)[y0 - cy + ry:y1 - cy + ry, x0 - cx + rx:x1 - cx + rx]
    np.maximum(heat[y0:y1, x0:x1], g, out=heat[y0:y1, x0:x1])


def horizon_heatmap(k: float, b_out: float, out_size: tuple[int, int], radius: int = 2) -> np.ndarray:
    """The horizon target ``[Ho, Wo]`` (spec §4.3): a radius-``radius`` Gaussian at ``(u, round(k u + b_out))``
    for every output column ``u`` (padded columns included), max-merged.

    Vectorised over columns: for each kernel offset ``(dx, dy)`` all columns are written at once (within one
    offset every target column is distinct, so a plain maximum is exact).
    """
    Wo, Ho = out_size
    heat = np.zeros((Ho, Wo), dtype=np.float32)
    if not (math.isfinite(k) and math.isfinite(b_out)):
        return heat
    u = np.arange(Wo)
    v = np.floor(k * u + b_out + 0.5)  # [Wo] float (may be far outside the map)
    v = np.clip(v, -radius - 1, Ho + radius).astype(np.int64)
    g = gaussian_kernel(radius, radius)  # [2r+1, 2r+1]
    for dx in range(-radius, radius + 1):
        cols = u + dx
        ok_c = (cols >= 0) & (cols < Wo)
        for dy in range(-radius, radius + 1):
            val = g[dy + radius, dx + radius]
            if val == 0:
                continue
            rows = v + dy
            ok = ok_c & (rows >= 0) & (rows < Ho)
            r, c = rows[ok], cols[ok]
            heat[r, c] = np.maximum(heat[r, c], val)
    return heat


def border_intersection(p: np.ndarray, q: np.ndarray, image_size: tuple[int, int]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the line through ``p [N, 2]`` (outside the image) and ``q [N, 2]`` meets the image border
    (spec §1.5 'intersect'): of the crossings with ``x = 0, x = W-1, y = 0, y = H-1`` that lie on the
    border, the one nearest ``p``. Returns ``(point [N, 2], edge [N] (0 left, 1 right, 2 top, 3 bottom),
    found [N] bool)``; parametric, so vertical and horizontal lines work too."""
    W, H = image_size
    d = q - p  # [N, 2]
    n = len(p)
    cand = np.full((n, 4, 2), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        for e, (axis, value) in enumerate(((0, 0.0), (0, W - 1.0), (1, 0.0), (1, H - 1.0))):
            t = (value - p[:, axis]) / d[:, axis]
            pt = p + t[:, None] * d
            pt[:, axis] = value
            cand[:, e] = pt
    eps = 1e-6
    inside = ((cand[..., 0] >= -eps) & (cand[..., 0] <= W - 1 + eps)
              & (cand[..., 1] >= -eps) & (cand[..., 1] <= H - 1 + eps))  # [N, 4], False for nan
    dist = np.where(inside, np.linalg.norm(cand - p[:, None], axis=-1), np.inf)
    edge = np.argmin(dist, axis=1) if n else np.zeros(0, dtype=np.int64)
    found = np.isfinite(dist[np.arange(n), edge]) if n else np.zeros(0, dtype=bool)
    point = cand[np.arange(n), edge] if n else np.zeros((0, 2))
    point = np.clip(np.nan_to_num(point), [0, 0], [W - 1, H - 1])
    return point, edge.astype(np.int64), found


def _as_numpy(x, shape: tuple[int, ...], name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def empty_targets(num_classes: int, max_objects: int, out_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Zero per-object rows and maps (the layout of :func:`encode_targets`)."""
    M = max_objects
    Wo, Ho = out_size
    f32, i64 = np.float32, np.int64
    return {
        "heatmap": np.zeros((num_classes, Ho, Wo), f32),
        "mask": np.zeros(M, bool), "cls": np.zeros(M, i64), "center": np.zeros((M, 2), i64),
        "offset_3d": np.zeros((M, 2), f32), "trunc": np.zeros(M, bool),
        "box2d_ltrb": np.zeros((M, 4), f32), "box2d_valid": np.zeros(M, bool), "box2d": np.zeros((M, 4), f32),
        "keypoints": np.zeros((M, 10, 2), f32), "keypoint_vis": np.zeros((M, 10), bool),
        "depth_valid": np.zeros((M, 3), bool), "dims": np.zeros((M, 3), f32), "location": np.zeros((M, 3), f32),
        "depth": np.zeros(M, f32), "ry": np.zeros(M, f32), "alpha": np.zeros(M, f32),
        "ori_bin": np.zeros((M, 4), bool), "ori_offset": np.zeros((M, 4), f32),
        "n_dropped": np.zeros((), i64),
    }


# -- the encoder -----------------------------------------------------------------------------------------


def encode_targets(
    objects: LabelArrays,
    P2,
    ground_plane,
    image_size: tuple[int, int],
    *,
    classes: Sequence[str] = ("Car",),
    canvas: tuple[int, int] = (1280, 384),
    down_ratio: int = 4,
    max_objects: int = 40,
    filters: FilterConfig | None = None,
    heatmap_ratio: float = 0.5,
    min_overlap: float = 0.7,
    adjust_boundary_heatmap: bool = True,
    keypoint_visible_modify: bool = True,
    horizon_radius: int = 2,
) -> dict[str, np.ndarray]:
    """Targets of one image: the Batch table of ``docs/reference/interfaces.md`` without ``image`` / ``frame_id`` and
    without the batch dimension (numpy; :func:`monocd.data.dataset.collate` stacks them).

    Args:
        objects: the frame's label objects (any types; those not in ``classes`` are ignored).
        P2: ``[3, 4]`` calibration of the (possibly flipped) original image, numpy or torch.
        ground_plane: ``[4]`` (a, b, c, d), unit normal, b < 0; drives the horizon target.
        image_size: ``(W, H)`` of the original image.
        classes: heatmap channel order. Other arguments: :class:`TargetConfig`.
    """
    filters = filters or FilterConfig()
    W, H = int(image_size[0]), int(image_size[1])
    dr = int(down_ratio)
    pad, (Wo, Ho) = canvas_layout((W, H), canvas, dr)
    P = _as_numpy(P2, (3, 4), "P2")
    plane = _as_numpy(ground_plane, (4,), "ground_plane")
    calib = Calibration(torch.from_numpy(P))
    C, M = len(classes), int(max_objects)
    out = empty_targets(C, M, (Wo, Ho))
    padv = np.array(pad, dtype=np.float64)

    # -- per image: calibration, plane, horizon, edge loop --
    k, b_h = (float(t) for t in plane_to_horizon(torch.from_numpy(plane), calib))
    out["P2"] = P.astype(np.float32)
    out["pad"] = np.array(pad, np.int64)
    out["image_size"] = np.array((W, H), np.int64)
    out["ground_plane"] = plane.astype(np.float32)
    out["horizon_line"] = np.array((k, b_h), np.float32)
    hz = horizon_heatmap(k, (b_h + pad[1] - k * pad[0]) / dr, (Wo, Ho), horizon_radius)
    out["horizon_heatmap"] = hz[None]
    out["edge_indices"], edge_len = edge_indices((W, H), pad, dr, (Wo, Ho))
    out["edge_len"] = np.array(edge_len, np.int64)

    # -- steps 1-3 of spec §1.2 on the label values --
    cls_index = {c: i for i, c in enumerate(classes)}
    n = len(objects)
    if n == 0:
        return out
    cls = np.array([cls_index.get(t, -1) for t in objects.types], dtype=np.int64)
    loc = np.asarray(objects.location, np.float64).reshape(n, 3)
    dims = np.asarray(objects.dims, np.float64).reshape(n, 3)
    ry = np.asarray(objects.ry, np.float64).reshape(n)
    label_box = np.asarray(objects.box2d, np.float64).reshape(n, 4)
    trunc_lbl = np.asarray(objects.truncated, np.float64).reshape(n)
    z = loc[:, 2]
    keep = cls >= 0
    if filters.max_occlusion is not None:
        keep &= np.asarray(objects.occluded).reshape(n) <= filters.max_occlusion
    if filters.max_truncation is not None:
        keep &= trunc_lbl <= filters.max_truncation
    keep &= (label_box[:, 3] - label_box[:, 1]) >= filters.min_box_height
    keep &= (z >= filters.min_depth) & (z <= filters.max_depth) & (z > 0)
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return out
    cls, loc, dims, ry, label_box, trunc_lbl = cls[idx], loc[idx], dims[idx], ry[idx], label_box[idx], trunc_lbl[idx]

    # -- geometry (monocd.geometry, float64) --
    t_loc, t_dims, t_ry = torch.from_numpy(loc), torch.from_numpy(dims), torch.from_numpy(ry)
    kp3d = box_keypoints(t_loc, t_dims, t_ry)  # [n, 10, 3]
    kp_uv_t, kp_w_t = calib.project(kp3d)  # [n, 10, 2], [n, 10]
    pc_t, _ = calib.project(box_center(t_loc, t_dims))  # [n, 2]
    proj_ext = project_boxes_2d(kp_uv_t[:, :8]).numpy()  # [n, 4]
    alpha = alpha_from_ry(t_ry, t_loc[:, 0], t_loc[:, 2]).numpy()
    ori_off = wrap_angle(torch.from_numpy(alpha[:, None] - ORI_BIN_CENTERS[None])).numpy()  # [n, 4]
    kp_uv, kp_w, proj_c = kp_uv_t.numpy(), kp_w_t.numpy(), pc_t.numpy()

    # step 4: the 2D box target is the projected box when it lies inside the image (and in front of the camera)
    inside_proj = ((proj_ext[:, 0] >= 0) & (proj_ext[:, 1] >= 0) & (proj_ext[:, 2] <= W - 1)
                   & (proj_ext[:, 3] <= H - 1) & (kp_w[:, :8] > 0).all(1))
    box = np.where(inside_proj[:, None], proj_ext, label_box)
    ok = np.ones(len(idx), dtype=bool)
    # step 5
    if filters.anno_truncation is not None:
        ok &= ~((trunc_lbl >= filters.anno_truncation)
                & (np.minimum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]) <= filters.anno_min_size))
    # step 6: projected 3D centre outside the image -> border intersection (or drop)
    c_inside = (proj_c[:, 0] >= 0) & (proj_c[:, 0] <= W - 1) & (proj_c[:, 1] >= 0) & (proj_c[:, 1] <= H - 1)
    box_c = (box[:, :2] + box[:, 2:]) / 2
    bc_inside = (box_c[:, 0] >= 0) & (box_c[:, 0] <= W - 1) & (box_c[:, 1] >= 0) & (box_c[:, 1] <= H - 1)
    outside = ~c_inside
    target_pc = proj_c.copy()
    edge = np.full(len(idx), -1, dtype=np.int64)
    if outside.any():
        if not filters.consider_outside:
            ok &= c_inside
        else:
            ok &= c_inside | bc_inside
            o = np.nonzero(outside & bc_inside)[0]
            pt, e, found = border_intersection(proj_c[o], box_c[o], (W, H))
            target_pc[o] = pt
            edge[o] = e
            ok[o[~found]] = False
    # step 7: output-map scale
    box_out = (box + np.tile(padv, 2)) / dr
    tpc_out = (target_pc + padv) / dr
    pc_out = (proj_c + padv) / dr
    kp_out = (kp_uv + padv) / dr  # [n, 10, 2]
    x0, y0, x1, y1 = valid_region((W, H), pad, dr)
    center = np.floor(tpc_out + 0.5)
    center[:, 0] = np.clip(center[:, 0], x0, x1)
    center[:, 1] = np.clip(center[:, 1], y0, y1)
    center = center.astype(np.int64)
    bdim = box_out[:, 2:] - box_out[:, :2]
    ok &= (bdim > 0).all(1) & (center[:, 0] >= 0) & (center[:, 0] <= Wo - 1)
    ok &= (center[:, 1] >= 0) & (center[:, 1] <= Ho - 1)
    ok &= np.isfinite(kp_out).all((1, 2)) & np.isfinite(pc_out).all(1)
    sel = np.nonzero(ok)[0]
    if len(sel) == 0:
        return out
    pred_2d = ((center[:, 0] >= box_out[:, 0]) & (center[:, 1] >= box_out[:, 1])
               & (center[:, 0] <= box_out[:, 2]) & (center[:, 1] <= box_out[:, 3]))
    trunc = outside

    # -- heatmap: every selected object, also those beyond max_objects --
    radius = np.maximum(0, gaussian_radius(bdim[:, 1], bdim[:, 0], min_overlap).astype(np.int64))
    heat = out["heatmap"]
    for i in sel:
        cx, cy = int(center[i, 0]), int(center[i, 1])
        if adjust_boundary_heatmap and trunc[i]:
            rx = max(0, int(heatmap_ratio * min(cx - box_out[i, 0], box_out[i, 2] - cx)))
            ryy = max(0, int(heatmap_ratio * min(cy - box_out[i, 1], box_out[i, 3] - cy)))
            if min(rx, ryy) != 0:  # 1-D along the border the centre lies on
                if edge[i] in (0, 1):
                    rx = 0
                else:
                    ryy = 0
            draw_gaussian(heat[cls[i]], cx, cy, rx, ryy)
        else:
            r = int(radius[i])
            draw_gaussian(heat[cls[i]], cx, cy, r, r)

    # -- per-object slots: the nearest max_objects --
    if len(sel) > M:
        order = np.argsort(loc[sel, 2], kind="stable")[:M]
        out["n_dropped"] = np.array(len(sel) - M, np.int64)
        sel = np.sort(sel[order])
    m = len(sel)
    ctr = center[sel].astype(np.float64)
    out["mask"][:m] = True
    out["cls"][:m] = cls[sel]
    out["center"][:m] = center[sel]
    out["offset_3d"][:m] = pc_out[sel] - ctr
    out["trunc"][:m] = trunc[sel]
    v2d = pred_2d[sel]
    ltrb = np.concatenate([ctr - box_out[sel, :2], box_out[sel, 2:] - ctr], axis=1)
    out["box2d_ltrb"][:m] = np.where(v2d[:, None], ltrb, 0.0)
    out["box2d_valid"][:m] = v2d
    out["box2d"][:m] = box[sel]
    out["keypoints"][:m] = kp_out[sel] - ctr[:, None, :]
    uv = kp_uv[sel]
    raw = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    raw &= kp3d.numpy()[sel][..., 2] > 0
    if keypoint_visible_modify:
        seg = raw[:, :4] | raw[:, 4:8]
        mid = raw[:, 8] | raw[:, 9]
        vis = np.concatenate([seg, seg, mid[:, None], mid[:, None]], axis=1)
    else:
        vis = raw
    out["keypoint_vis"][:m] = vis
    out["depth_valid"][:m] = np.stack(
        [vis[:, [8, 9]].all(1), vis[:, [0, 2, 4, 6]].all(1), vis[:, [1, 3, 5, 7]].all(1)], axis=1)
    out["dims"][:m] = dims[sel]
    out["location"][:m] = loc[sel]
    out["depth"][:m] = loc[sel, 2]
    out["ry"][:m] = ry[sel]
    out["alpha"][:m] = alpha[sel]
    active = np.abs(ori_off[sel]) < ORI_BIN_HALF_WIDTH
    out["ori_bin"][:m] = active
    out["ori_offset"][:m] = np.where(active, ori_off[sel], 0.0)
    return out
