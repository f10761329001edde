"""Batched decoding of the network output into 3D detections (spec §6, DESIGN §3).

Everything stays on the network's device and is batched over images and detections: peaks by 3x3
max-pool, top-K with floor division, the horizon fit of :mod:`monocd.models.horizon_fit`, the ground plane,
``y_glo`` at the predicted bottom-centre keypoint, the 1 + 3 (+ 3) branch depths and their uncertainty-
weighted combination, then location, yaw, dimensions and 2D box. Peaks are searched only in the real
image's region of the output map (the padding's heat is zeroed first). Detections below the score
threshold, and padding cells picked to fill K, are kept in the padded ``[B, K]`` tensors with
``valid = False`` (no data-dependent shapes, no CPU sync).

The small activation helpers (:func:`decode_dims`, :func:`decode_direct_depth`, :func:`decode_alpha`,
:func:`branch_depths`) are shared with :mod:`monocd.models.losses`, so training and inference read the
raw channels the same way (layout: ``docs/interfaces.md``, "Network output").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from monocd.data.kitti import KittiObject
from monocd.geometry import (
    DEPTH_GROUPS,
    Calibration,
    ground_calibration,
    keypoint_depths,
    keypoint_depths_released,
    location_calibration,
    ry_from_alpha,
    wrap_angle,
)
from monocd.models.complementary import (
    COMP_FORMS,
    Y_SOURCES,
    HostObjects,
    clamp_depth,
    complementary_depths_for,
    ground_height,
    ground_planes,
    grouped_depths,
    local_ground_height,
    merge_depths,
    out_to_img,
)
from monocd.models.terms import HEAT_CLAMP, sigmoid_clamped

__all__ = [
    "COMP_FORMS", "HEAT_CLAMP", "MONOFLEX_GROUPS", "ORI_BIN_CENTERS", "Y_SOURCES", "branch_depths",
    "clamp_depth", "compensated_depths", "decode", "decode_alpha", "decode_dims", "decode_direct_depth",
    "extract_peaks", "gather_at", "ground_planes", "heat_peaks", "keypoint_group_visible", "keypoint_segments", "pixel_xy", "result_lines",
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
def gather_at(feature: Tensor, index: Tensor) -> Tensor:
    """Values ``[B, K, C]`` of ``feature [B, C, H, W]`` at flat pixel indices ``index [B, K]`` (y W + x)."""
    B, C = feature.shape[:2]
    flat = feature.reshape(B, C, -1)
    idx = index.clamp(0, flat.shape[-1] - 1)[:, None, :].expand(B, C, index.shape[1])
    return flat.gather(2, idx).transpose(1, 2)


def decode_dims(raw: Tensor, cls: Tensor, dim_mean: Tensor) -> Tensor:
    """``(h, w, l) = exp(raw) * dim_mean[cls]``: raw ``[..., 3]``, cls ``[...]``, dim_mean ``[C, 3]``."""
    mean = dim_mean.to(device=raw.device, dtype=raw.dtype)[cls.clamp(0, dim_mean.shape[0] - 1)]
    return torch.exp(raw) * mean


def decode_direct_depth(raw: Tensor, depth_range: tuple[float, float] = (0.1, 100.0)) -> Tensor:
    """Direct depth ``1 / sigmoid(o) - 1`` (computed as its equal ``exp(-o)``, which does not round to 0
    for large ``o``), clamped to ``depth_range``."""
    return torch.exp(-raw).clamp(*depth_range)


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


def valid_region_mask(*, pad: Tensor, image_size: Tensor, down_ratio: int, out_size: tuple[int, int]) -> Tensor:
    """``[B, Ho, Wo]`` bool: the output cells of the real image, for ``pad [B, 2]``, ``image_size [B, 2]`` (W, H)
    and ``out_size = (Wo, Ho)``; batched :func:`monocd.data.targets.valid_region` (spec §1.4): x from
    ``ceil(pad_x / r)`` to ``floor((pad_x + W - 1) / r)``, y likewise."""
    pad_i = pad.round().long()  # [B, 2]
    lo = -torch.div(-pad_i, down_ratio, rounding_mode="floor")  # [B, 2] ceil
    hi = torch.div(pad_i + image_size.to(pad_i.device).long() - 1, down_ratio, rounding_mode="floor")  # [B, 2]
    x = torch.arange(out_size[0], device=pad.device)[None, None, :]  # [1, 1, Wo]
    y = torch.arange(out_size[1], device=pad.device)[None, :, None]  # [1, Ho, 1]
    lo, hi = lo[:, :, None, None], hi[:, :, None, None]  # [B, 2, 1, 1]
    return (x >= lo[:, 0]) & (x <= hi[:, 0]) & (y >= lo[:, 1]) & (y <= hi[:, 1])


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
def pixel_xy(pix: Tensor, Wo: int) -> Tensor:
    """``[..., 2]`` float32 (x, y) output px of flat output pixels ``pix = y * Wo + x`` (int64)."""
    ys = torch.div(pix, Wo, rounding_mode="floor")
    return torch.stack((pix - ys * Wo, ys), dim=-1).to(torch.float32)


def extract_peaks(
    heat_logits: Tensor,  # [B, C, Ho, Wo]
    max_detections: int,
    region: Tensor | None = None,  # [B, Ho, Wo] bool
) -> tuple[Tensor, Tensor, Tensor]:
    """The top ``K = min(max_detections, C Ho Wo)`` heatmap peaks: ``(heat, cls, pix)``, each ``[B, K]``.

    ``heat`` = ``sigmoid`` clamped (:func:`sigmoid_clamped`) at the peak, ``cls`` its class, ``pix`` its flat
    output pixel ``y * Wo + x``. ``region`` (:func:`valid_region_mask`) zeroes the heat outside it first. A
    peak is a pixel equal to the 3x3 max-pool of its class plane (others are set to 0 before the top-K, whose
    flat index is split with floor division). Equal values come in increasing flat-index order (the rule of
    ONNX ``TopK``), so that plateaus give the same peaks here and in the exported ONNX graph
    (:mod:`monocd.deploy.export`), whose peak stage this is.
    """
    B, C, Ho, Wo = heat_logits.shape
    heat = sigmoid_clamped(heat_logits.float())  # [B, C, Ho, Wo]
    if region is not None:
        heat = heat * region[:, None].to(heat.dtype)
    pooled = F.max_pool2d(heat, kernel_size=3, stride=1, padding=1)
    heat = torch.where(pooled == heat, heat, torch.zeros_like(heat))
    K = min(max_detections, C * Ho * Wo)
    if torch.onnx.is_in_onnx_export():
        score_heat, flat = heat.reshape(B, -1).topk(K, dim=1)  # ONNX TopK: ties in increasing index order
    else:  # the same order (torch.topk leaves ties unordered): a stable descending sort
        score_heat, flat = heat.reshape(B, -1).sort(dim=1, descending=True, stable=True)
        score_heat, flat = score_heat[:, :K], flat[:, :K]  # [B, K]
    cls = torch.div(flat, Ho * Wo, rounding_mode="floor")
    return score_heat, cls, flat - cls * (Ho * Wo)


def heat_peaks(
    heat_logits: Tensor,  # [B, C, Ho, Wo]
    max_detections: int,
    indices: Tensor | None = None,  # [B, K] flat output pixels
    index_cls: Tensor | None = None,  # [B, K]
    region: Tensor | None = None,  # [B, Ho, Wo] bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(heat [B, K], cls [B, K], pix [B, K], peak [B, K, 2] float (x, y) out px)`` of a class heatmap.

    The peaks of :func:`extract_peaks` (inside ``region`` when given); or, with ``indices``, the heat at
    those flat pixels ``y * Wo + x`` (classes ``index_cls``, default 0; no max-pool, no top-K).
    """
    B, C, Ho, Wo = heat_logits.shape
    if indices is None:
        score_heat, cls, pix = extract_peaks(heat_logits, max_detections, region)
    else:  # read out at given pixels (e.g. the ground-truth centres, for the per-branch analysis)
        heat = sigmoid_clamped(heat_logits.float())
        pix = indices.to(device=heat.device, dtype=torch.long).clamp(0, Ho * Wo - 1)  # [B, K]
        cls = torch.zeros_like(pix) if index_cls is None else index_cls.to(device=heat.device, dtype=torch.long)
        cls = cls.clamp(0, C - 1)
        score_heat = heat.reshape(B, -1).gather(1, cls * (Ho * Wo) + pix)  # [B, K]
    return score_heat, cls, pix, pixel_xy(pix, Wo)  # peak [B, K, 2] out px


def decode(
    outputs: dict[str, Tensor],
    *,
    P2: Tensor,
    pad: Tensor,
    image_size: Tensor,
    dim_mean: Tensor,
    complementary: bool,
    down_ratio: int = 4,
    max_detections: int = 50,
    score_threshold: float = 0.2,
    camera_height: float = 1.65,
    horizon_fit: str = "ls",
    ransac_seed: int = 0,
    mask_invalid_groups: bool = False,
    depth_range: tuple[float, float] = (0.1, 100.0),
    y_range: tuple[float, float] = (-2.14, 4.09),
    y_source: str = "horizon",
    plane: Tensor | None = None,
    comp_form: str = "eq14",
    indices: Tensor | None = None,
    index_cls: Tensor | None = None,
    uncertainty_as_confidence: bool = True,
    released_semantics: bool = False,
) -> dict[str, Tensor]:
    """Detections of a batch, padded to ``K = max_detections`` (``docs/interfaces.md``, "Decoded detections").

    Args:
        outputs: the network output dict (raw maps ``[B, ch, Ho, Wo]``).
        P2 ``[B, 3, 4]``, pad ``[B, 2]`` (pad_x, pad_y), image_size ``[B, 2]`` (W, H): per image.
        dim_mean: ``[C, 3]`` class mean (h, w, l).
        complementary: MonoCD (7 depths) or the MonoFlex baseline (4 depths).
        mask_invalid_groups: leave keypoint / complementary groups whose keypoints fall off the image out
            of the combination (the release always uses all 7).
        y_source, plane: where ``y_glo`` comes from (``horizon`` | ``fixed`` | ``plane`` | ``local``, see
            :data:`monocd.models.complementary.Y_SOURCES`; ``local`` has no plane).
        comp_form: ``eq14`` | ``z_glo`` | ``eq15`` (see :func:`compensated_depths`).
        indices, index_cls: ``[B, K]`` flat output pixels (``y * Wo + x``) and their classes: decode at
            these positions instead of the heatmap peaks (no max-pool, no top-K; the threshold still sets
            ``valid``).
        uncertainty_as_confidence: ``score = heat * (1 - clamp(sigma, 0.01, 1))`` (the release) or, when
            False, ``score = heat``. A model whose combined depth sigma is still >= 1 m everywhere (early in
            training) scores every box 0 with the former.
        released_semantics: decode as the release does (spec §6, Appendix B): the horizon fitted to the
            clamped probabilities over the release's columns, ``y_glo`` and the 3D centre with its partial
            use of ``P2``'s translation column, its keypoint-depth denominator ``relu(h) + 1e-3``
            (:mod:`monocd.geometry.released`), 2D boxes clamped to the padded canvas. Off: the exact
            geometry, boxes clamped to the image.
    Returns:
        dict of ``[B, K, ...]`` tensors (see the module docstring) plus per image ``horizon_line [B, 2]``
        and ``ground_plane [B, 4]`` (NaN when no plane is available: baseline with ``y_source='horizon'``).
        ``depths`` / ``sigmas`` ``[B, K, n]`` list every branch: direct, 3 keypoint, [3 complementary];
        ``branch_valid [B, K, n]`` says which took part in the combination; ``keypoints [B, K, 10, 2]`` img px.
    """
    heat_logits = outputs["heatmap"]
    B, C, Ho, Wo = heat_logits.shape
    dtype = torch.float32
    P2 = P2.to(device=heat_logits.device, dtype=dtype)
    pad_f = pad.to(device=heat_logits.device, dtype=dtype)
    size = image_size.to(device=heat_logits.device)
    calib = Calibration(P2)
    calib_k = Calibration(P2[:, None])  # batch shape [B, 1], broadcasts against [B, K]

    # -- peaks ---------------------------------------------------------------------------------------------
    region = None
    if indices is None:
        # peaks only on the real image: the padding's heat is zeroed before the peak search (so it neither
        # suppresses nor crowds out the image's peaks), and a padding cell picked to fill K is not valid
        region = valid_region_mask(pad=pad_f, image_size=size, down_ratio=down_ratio, out_size=(Wo, Ho))
    score_heat, cls, pix, peak = heat_peaks(heat_logits, max_detections, indices, index_cls, region=region)
    K = pix.shape[1]
    valid = score_heat >= score_threshold
    if region is not None:
        valid = valid & region.reshape(B, -1).gather(1, pix)  # [B, K]

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    # -- per-detection regression ----------------------------------------------------------------------------
    dims = decode_dims(at("dims"), cls, dim_mean)  # [B, K, 3] (h, w, l)
    height = dims[..., 0]
    z_dir = decode_direct_depth(at("depth")[..., 0], depth_range)  # [B, K]
    kp_out = peak[..., None, :] + at("keypoints").reshape(B, K, 10, 2)  # [B, K, 10, 2] out px
    kp_img = out_to_img(kp_out, pad_f[:, None, None, :], down_ratio)
    if released_semantics:
        z_kp = clamp_depth(keypoint_depths_released(kp_img[..., 1], height, calib_k), depth_range)  # [B, K, 3]
    else:
        z_kp = branch_depths(kp_img[..., 1], height, calib_k, y_ground=None, depth_range=depth_range)
    groups_ok = keypoint_group_visible(kp_img, size[:, None, :])  # [B, K, 3]
    objects = monoflex_objects(kp_img, height, torch.cat((z_dir[..., None], z_kp), dim=-1),
                               torch.cat((at("depth_log_sigma"), at("keypoint_log_sigma")), dim=-1),
                               seg_valid=groups_ok)

    horizon_line, plane_b = ground_planes(
        outputs, calib, pad=pad_f, image_size=size, down_ratio=down_ratio, camera_height=camera_height,
        y_source=y_source, plane=plane, horizon_fit=horizon_fit, ransac_seed=ransac_seed,
        released=released_semantics)
    if plane_b is not None:
        calib_y = ground_calibration(calib_k) if released_semantics else calib_k
        yg = ground_height(plane_b, calib_y, objects.ground_uv, y_range)  # [B, K]
    else:
        yg = local_ground_height(objects, calib_k, y_range) if y_source == "local" else torch.full_like(z_dir, math.nan)
        horizon_line = torch.full((B, 2), math.nan, device=P2.device, dtype=dtype)
        plane_b = torch.full((B, 4), math.nan, device=P2.device, dtype=dtype)

    use_comp = complementary
    z_comp = complementary_depths_for(objects, yg, calib_k, comp_form, depth_range) if use_comp else None
    parts = [torch.ones_like(groups_ok[..., :1]), groups_ok] + ([groups_ok] if use_comp else [])
    branch_valid = torch.cat(parts, dim=-1)  # [B, K, n]
    if not mask_invalid_groups:
        branch_valid = torch.ones_like(branch_valid)
    # sigmas unclamped at inference (spec §3.3); branches: direct, 3 keypoint, [3 complementary]
    depth, sigma, depths, sigmas = merge_depths(
        objects.depths, objects.log_sigmas, z_comp, at("comp_log_sigma") if use_comp else None,
        branch_valid if mask_invalid_groups else None)
    # the release's uncertainty-aware confidence (TEST.UNCERTAINTY_AS_CONFIDENCE); off: the heatmap alone
    score = score_heat * (1 - sigma.clamp(0.01, 1.0)) if uncertainty_as_confidence else score_heat

    # -- location, orientation, 2D box ------------------------------------------------------------------------
    center_img = out_to_img(peak + at("offset_3d"), pad_f[:, None, :], down_ratio)  # [B, K, 2]
    calib_loc = location_calibration(calib_k) if released_semantics else calib_k
    center_3d = calib_loc.unproject(center_img[..., 0], center_img[..., 1], depth)  # [B, K, 3]
    location = center_3d + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), -1)
    alpha = decode_alpha(at("ori_cls"), at("ori_offset"))
    ry = ry_from_alpha(alpha, center_3d[..., 0], center_3d[..., 2])

    ltrb = F.relu(at("box2d"))  # [B, K, 4]
    box = torch.cat((peak - ltrb[..., :2], peak + ltrb[..., 2:]), dim=-1) * down_ratio
    box = box - pad_f[:, None, :].repeat(1, 1, 2)
    lim_hi = (size.to(dtype) - 1)[:, None, :].repeat(1, 1, 2)  # [B, 1, 4] (W-1, H-1, W-1, H-1)
    if released_semantics:  # the release clamps to the padded canvas size (spec §6.6, §9.3)
        canvas = torch.tensor([Wo * down_ratio - 1, Ho * down_ratio - 1], device=size.device, dtype=dtype)
        lim_hi = canvas.repeat(2).expand(B, 1, 4)
    box2d = torch.minimum(box.clamp(min=0), lim_hi)

    return {
        "valid": valid, "cls": cls, "score": score, "heat": score_heat, "box2d": box2d, "dims": dims,
        "location": location, "ry": ry, "alpha": alpha, "depths": depths, "sigmas": sigmas,
        "branch_valid": branch_valid, "depth": depth, "sigma": sigma, "y_glo": yg, "peak": peak,
        "keypoints": kp_img, "horizon_line": horizon_line, "ground_plane": plane_b,
    }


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
