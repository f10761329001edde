"""Batched decoding of the network output into 3D detections (spec §6, DESIGN §3).

Everything stays on the network's device and is batched over images and detections: peaks by 3x3
max-pool, top-K with floor division, the horizon fit of :mod:`monocd.models.horizon_fit`, the ground plane,
``y_glo`` at the predicted bottom-centre keypoint, the 1 + 3 (+ 3) branch depths and their uncertainty-
weighted combination, then location, yaw, dimensions and 2D box. Peaks are searched only in the real
image's region of the output map (the padding's heat is zeroed first). Detections below the score
threshold, and padding cells picked to fill K, are kept in the padded ``[B, K]`` tensors with
``valid = False`` (no data-dependent shapes, no CPU sync).

This module holds the MonoFlex host's activation helpers (:func:`decode_dims`, :func:`decode_direct_depth`,
:func:`decode_alpha`, :func:`branch_depths`, its segments and record), shared by its loss and its decoder so
that training and inference read the raw channels the same way (layout: ``docs/reference/interfaces.md``, "Network
output"); :func:`decode`, the MonoFlex decoder in keyword form (the pipeline itself is the host base
class's, :mod:`monocd.models.hosts.base`); and the KITTI result lines of any host's detections. The
host-neutral readout (``gather_at``, ``heat_peaks``, ...) lives in :mod:`monocd.models.peaks` and is
re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from monocd.data.kitti import KittiObject
from monocd.geometry import DEPTH_GROUPS, Calibration, keypoint_depths, wrap_angle
from monocd.models.complementary import (
    COMP_FORMS,
    Y_SOURCES,
    HostObjects,
    clamp_depth,
    ground_planes,
    grouped_depths,
)
from monocd.models.peaks import extract_peaks, gather_at, heat_peaks, pixel_xy, valid_region_mask
from monocd.models.terms import HEAT_CLAMP, decode_direct_depth, sigmoid_clamped

__all__ = [
    "COMP_FORMS", "HEAT_CLAMP", "MONOFLEX_GROUPS", "ORI_BIN_CENTERS", "Y_SOURCES", "branch_depths",
    "clamp_depth", "compensated_depths", "decode", "decode_alpha", "decode_dims", "decode_direct_depth",
    "extract_peaks", "gather_at", "ground_planes", "heat_peaks", "keypoint_group_visible", "keypoint_segments",
    "monoflex_objects", "pixel_xy", "result_lines",
    "sigmoid_clamped", "to_kitti_objects", "valid_region_mask",
]

#: Centres of the 4 orientation bins (spec §2.4), in the order of the ``ori_cls`` / ``ori_offset`` channels.
ORI_BIN_CENTERS: tuple[float, ...] = (0.0, math.pi / 2, math.pi, -math.pi / 2)
#: Forms of the complementary depth (paper Table 4) ``COMP_FORMS`` and plane sources ``Y_SOURCES``
#: (defined in :mod:`monocd.models.complementary`, re-exported here)


#: MonoFlex's vertical segments (keypoint rows (bottom, top)) in the order of ``DEPTH_GROUPS`` and the
#: segments averaged into each of its 3 depth groups (centre, corners 0/2, corners 1/3).
MONOFLEX_SEGMENTS: tuple[tuple[int, int], ...] = tuple(pair for pairs in DEPTH_GROUPS for pair in pairs)
MONOFLEX_GROUPS: tuple[tuple[int, ...], ...] = ((0,), (1, 2), (3, 4))


# ---------------------------------------------------------------------------------------------------------
# shared activations
# ---------------------------------------------------------------------------------------------------------
def decode_dims(raw: Tensor, cls: Tensor, dim_mean: Tensor) -> Tensor:
    """``(h, w, l) = exp(raw) * dim_mean[cls]``: raw ``[..., 3]``, cls ``[...]``, dim_mean ``[C, 3]``."""
    mean = dim_mean.to(device=raw.device, dtype=raw.dtype)[cls.clamp(0, dim_mean.shape[0] - 1)]
    return torch.exp(raw) * mean


def decode_alpha(ori_cls: Tensor, ori_offset: Tensor) -> Tensor:
    """MultiBin observation angle ``[...]`` (spec §6.6) from ``ori_cls [..., 8]``, ``ori_offset [..., 8]``.

    The bin is the argmax of each bin's positive-class probability (``softmax`` over its 2 logits, i.e.
    ``sigmoid(l1 - l0)``); alpha = ``atan2(sin, cos)`` of that bin's raw pair plus the bin centre, wrapped.
    """
    logits = ori_cls.reshape(*ori_cls.shape[:-1], 4, 2)
    bin_idx = (logits[..., 1] - logits[..., 0]).argmax(dim=-1)  # [...]
    pairs = ori_offset.reshape(*ori_offset.shape[:-1], 4, 2)
    pair = pairs.gather(-2, bin_idx[..., None, None].expand(*bin_idx.shape, 1, 2)).squeeze(-2)  # [..., 2]
    centers = torch.tensor(ORI_BIN_CENTERS, dtype=ori_offset.dtype, device=ori_offset.device)
    return wrap_angle(torch.atan2(pair[..., 0], pair[..., 1]) + centers[bin_idx])


def _min_segment_height(kp_v: Tensor, min_px: float = 1e-3) -> Tensor:
    """Raise each depth segment's bottom row to at least ``min_px`` below its top row.

    A segment predicted with zero or negative pixel height then gives a huge depth that clamps to the far
    end (as the release's ``relu(h) + 1e-3``) instead of a division by zero, whose gradient would be NaN
    even where the clamp stops it. Segments of positive height are unchanged.
    """
    cols = list(kp_v.unbind(-1))
    for pairs in DEPTH_GROUPS:
        for b, t in pairs:
            cols[b] = torch.maximum(cols[b], cols[t] + min_px)
    return torch.stack(cols, dim=-1)


def keypoint_segments(kp_v: Tensor) -> Tensor:
    """MonoFlex's 5 vertical segments ``[..., 5, 2]`` (bottom, top rows, img px) from the 10 keypoint rows
    ``kp_v [..., 10]``, in the order :data:`MONOFLEX_SEGMENTS` (grouped by :data:`MONOFLEX_GROUPS`)."""
    return torch.stack([torch.stack((kp_v[..., b], kp_v[..., t]), dim=-1) for b, t in MONOFLEX_SEGMENTS], dim=-2)


def monoflex_objects(
    kp_img: Tensor,  # [..., 10, 2] img px
    height: Tensor,  # [...]
    depths: Tensor,  # [..., 4] direct + 3 keypoint depths
    log_sigmas: Tensor,  # [..., 4]
    seg_valid: Tensor | None = None,  # [..., 3]
) -> HostObjects:
    """The MonoFlex host's :class:`~monocd.models.complementary.HostObjects`: D = 4 depths (direct, 3
    keypoint), S = 5 segments in 3 groups, ``y_glo`` at the bottom-centre keypoint 8."""
    return HostObjects(depths=depths, log_sigmas=log_sigmas, height=height, seg_v=keypoint_segments(kp_img[..., 1]),
                       groups=MONOFLEX_GROUPS, ground_uv=kp_img[..., 8, :], seg_valid=seg_valid)


def compensated_depths(kp_v: Tensor, height: Tensor, y_ground: Tensor, calib: Calibration,
                       form: str = "eq14") -> Tensor:
    """MonoFlex's 3 complementary depths ``[..., 3]`` (unclamped) from its 10 keypoint rows ``kp_v [..., 10]``;
    see :func:`monocd.models.complementary.complementary_depths_for` for the forms."""
    return grouped_depths(keypoint_segments(kp_v), height, MONOFLEX_GROUPS, y_ground, calib, form)


def branch_depths(
    kp_v: Tensor,
    height: Tensor,
    calib: Calibration,
    *,
    y_ground: Tensor | None,
    comp_form: str = "eq14",
    depth_range: tuple[float, float] = (0.1, 100.0),
) -> Tensor:
    """Keypoint depths (3) and, when ``y_ground`` is given, complementary depths (3): ``[..., 3 or 6]``.

    ``kp_v [..., 10]`` image rows of the 10 keypoints, ``height [...]`` predicted 3D height, ``calib`` with
    a batch shape broadcasting to ``[...]``. Each depth is clamped to ``depth_range``.
    """
    z = [clamp_depth(keypoint_depths(_min_segment_height(kp_v), height, calib), depth_range)]
    if y_ground is not None:
        z.append(clamp_depth(compensated_depths(kp_v, height, y_ground, calib, comp_form), depth_range))
    # (kept as a two-step clamp of the unclamped depths: bit-identical to complementary_depths_for's clamp)
    return torch.cat(z, dim=-1)


def keypoint_group_visible(kp_uv: Tensor, image_size: Tensor) -> Tensor:
    """Which of the 3 depth groups ``[..., 3]`` have every vertical segment at least half on the image.

    ``kp_uv [..., 10, 2]`` image px, ``image_size [..., 2]`` (W, H) broadcasting to ``[...]``. A segment is
    visible when one of its ends lies in ``[0, W-1] x [0, H-1]`` (the modified visibility of spec §2.2).
    """
    W = image_size[..., 0:1].to(kp_uv.dtype)
    H = image_size[..., 1:2].to(kp_uv.dtype)
    u, v = kp_uv[..., 0], kp_uv[..., 1]  # [..., 10]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    groups = []
    for pairs in DEPTH_GROUPS:
        seg = [inside[..., b] | inside[..., t] for b, t in pairs]
        groups.append(torch.stack(seg, dim=-1).all(dim=-1))
    return torch.stack(groups, dim=-1)


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
def decode(
    outputs: dict[str, Tensor],
    *,
    P2: Tensor,
    pad: Tensor,
    image_size: Tensor,
    plane: Tensor | None = None,
    indices: Tensor | None = None,
    index_cls: Tensor | None = None,
    **options,
) -> dict[str, Tensor]:
    """The MonoFlex host's decoder in keyword form: :meth:`monocd.models.hosts.base.Host.decode` of
    :class:`~monocd.models.hosts.monoflex.MonoFlexHost` with ``DecodeOptions(**options)`` (an unknown
    keyword is a ``TypeError``). ``depths`` / ``sigmas`` ``[B, K, n]``: direct, 3 keypoint, [3 complementary];
    ``keypoints [B, K, 10, 2]`` img px."""
    from monocd.models.hosts.monoflex import MonoFlexHost

    return MonoFlexHost.decode_kw(outputs, P2=P2, pad=pad, image_size=image_size, plane=plane, indices=indices,
                                  index_cls=index_cls, **options)


# ---------------------------------------------------------------------------------------------------------
# KITTI result lines
# ---------------------------------------------------------------------------------------------------------
def to_kitti_objects(decoded: dict[str, Tensor], b: int, class_names: Sequence[str]) -> list[KittiObject]:
    """The valid detections of image ``b`` as KITTI result objects (truncation / occlusion written as 0),
    in decreasing score order. This is the one place where detections leave the device."""
    keep = decoded["valid"][b]
    fields = {k: decoded[k][b][keep].detach().cpu().tolist()
              for k in ("cls", "score", "alpha", "box2d", "dims", "location", "ry")}
    objects = []
    order = sorted(range(len(fields["score"])), key=lambda i: -fields["score"][i])
    for i in order:
        c = int(fields["cls"][i])
        if not 0 <= c < len(class_names):
            raise ValueError(f"class index {c} outside the {len(class_names)} class names")
        objects.append(KittiObject(
            type=class_names[c], truncated=0.0, occluded=0, alpha=float(fields["alpha"][i]),
            box2d=tuple(fields["box2d"][i]), dims=tuple(fields["dims"][i]),
            location=tuple(fields["location"][i]), ry=float(fields["ry"][i]), score=float(fields["score"][i]),
        ))
    return objects


def result_lines(decoded: dict[str, Tensor], b: int, class_names: Sequence[str]) -> list[str]:
    """KITTI result-file lines (with score) of image ``b``."""
    return [obj.to_line(with_score=True) for obj in to_kitti_objects(decoded, b, class_names)]
