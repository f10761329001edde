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
    complementary_depths,
    depth_ensemble,
    depth_from_height,
    flat_plane,
    horizon_to_plane,
    keypoint_depths,
    plane_to_horizon,
    ry_from_alpha,
    wrap_angle,
    y_glo,
)
from monocd.models.horizon_fit import fit_horizon

#: Centres of the 4 orientation bins (spec §2.4), in the order of the ``ori_cls`` / ``ori_offset`` channels.
ORI_BIN_CENTERS: tuple[float, ...] = (0.0, math.pi / 2, math.pi, -math.pi / 2)
#: Forms of the complementary depth (paper Table 4): Eq. 14 (box-centre row, the model), Eq. "z_glo"
#: (bottom rows), Eq. 15 (top rows).
COMP_FORMS: tuple[str, ...] = ("eq14", "z_glo", "eq15")
Y_SOURCES: tuple[str, ...] = ("horizon", "fixed", "plane")
HEAT_CLAMP = 1e-4


# ---------------------------------------------------------------------------------------------------------
# shared activations
# ---------------------------------------------------------------------------------------------------------
def sigmoid_clamped(logits: Tensor) -> Tensor:
    """``sigmoid`` clamped to ``[1e-4, 1 - 1e-4]`` (the heatmaps' activation, spec §3.2)."""
    return torch.sigmoid(logits).clamp(HEAT_CLAMP, 1 - HEAT_CLAMP)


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


def compensated_depths(kp_v: Tensor, height: Tensor, y_ground: Tensor, calib: Calibration,
                       form: str = "eq14") -> Tensor:
    """The 3 complementary depths ``[..., 3]`` grouped as the keypoint depths (spec §6.4).

    ``form``: ``eq14`` uses each vertical segment's midpoint row at height ``y_glo - H/2`` (the model);
    ``z_glo`` its bottom row at ``y_glo``; ``eq15`` its top row at ``y_glo - H`` (paper Table 4). All three
    invert the full ``P2`` (:func:`monocd.geometry.depth_from_height`).
    """
    if form == "eq14":
        return complementary_depths(kp_v, height, y_ground, calib)
    if form not in COMP_FORMS:
        raise ValueError(f"comp_form must be one of {COMP_FORMS}, got {form!r}")
    groups = []
    for pairs in DEPTH_GROUPS:
        if form == "z_glo":
            zs = [depth_from_height(y_ground, kp_v[..., b], calib) for b, _ in pairs]
        else:
            zs = [depth_from_height(y_ground - height, kp_v[..., t], calib) for _, t in pairs]
        groups.append(torch.stack(zs, dim=-1).mean(-1))
    return torch.stack(groups, dim=-1)


def clamp_depth(z: Tensor, depth_range: tuple[float, float]) -> Tensor:
    """Clamp to ``depth_range``; NaN / inf (degenerate rows) go to the far end / the matching end."""
    lo, hi = depth_range
    return torch.nan_to_num(z, nan=hi, posinf=hi, neginf=lo).clamp(lo, hi)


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


def ground_planes(
    outputs: dict[str, Tensor],
    calib: Calibration,
    *,
    pad: Tensor,
    image_size: Tensor,
    down_ratio: int,
    camera_height: float,
    y_source: str,
    plane: Tensor | None,
    horizon_fit: str = "ls",
    ransac_seed: int = 0,
) -> tuple[Tensor | None, Tensor | None]:
    """``(horizon_line [B, 2], ground_plane [B, 4])`` per image, or ``(None, None)`` when unavailable.

    ``y_source``: ``horizon`` fits the predicted horizon heatmap (no gradient); ``fixed`` is the flat road
    ``y = camera_height``; ``plane`` uses the given ``plane [B, 4]`` (e.g. the ground truth; paper Table 3).
    """
    if y_source not in Y_SOURCES:
        raise ValueError(f"y_source must be one of {Y_SOURCES}, got {y_source!r}")
    B = pad.shape[0]
    if y_source == "horizon":
        if "horizon" not in outputs:
            return None, None
        k, b_h = fit_horizon(outputs["horizon"], pad=pad, image_size=image_size, down_ratio=down_ratio,
                             method=horizon_fit, seed=ransac_seed)
        k, b_h = k.to(calib.P.dtype), b_h.to(calib.P.dtype)
        return torch.stack((k, b_h), dim=-1), horizon_to_plane(k, b_h, calib, camera_height)
    if y_source == "fixed":
        gp = flat_plane(camera_height, dtype=calib.P.dtype, device=calib.P.device).expand(B, 4)
    else:
        if plane is None:
            raise ValueError("y_source='plane' needs a ground plane [B, 4]")
        gp = plane.to(device=calib.P.device, dtype=calib.P.dtype)
    k, b_h = plane_to_horizon(gp, calib)
    return torch.stack((k, b_h), dim=-1), gp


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
) -> dict[str, Tensor]:
    """Detections of a batch, padded to ``K = max_detections`` (``docs/interfaces.md``, "Decoded detections").

    Args:
        outputs: the network output dict (raw maps ``[B, ch, Ho, Wo]``).
        P2 ``[B, 3, 4]``, pad ``[B, 2]`` (pad_x, pad_y), image_size ``[B, 2]`` (W, H): per image.
        dim_mean: ``[C, 3]`` class mean (h, w, l).
        complementary: MonoCD (7 depths) or the MonoFlex baseline (4 depths).
        mask_invalid_groups: leave keypoint / complementary groups whose keypoints fall off the image out
            of the combination (the release always uses all 7).
        y_source, plane: where the ground plane comes from (``horizon`` | ``fixed`` | ``plane``).
        comp_form: ``eq14`` | ``z_glo`` | ``eq15`` (see :func:`compensated_depths`).
        indices, index_cls: ``[B, K]`` flat output pixels (``y * Wo + x``) and their classes: decode at
            these positions instead of the heatmap peaks (no max-pool, no top-K; the threshold still sets
            ``valid``).
        uncertainty_as_confidence: ``score = heat * (1 - clamp(sigma, 0.01, 1))`` (the release) or, when
            False, ``score = heat``. A model whose combined depth sigma is still >= 1 m everywhere (early in
            training) scores every box 0 with the former.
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
    heat = sigmoid_clamped(heat_logits.float())
    if indices is None:
        # peaks only on the real image: the padding's heat is zeroed before the peak search (so it neither
        # suppresses nor crowds out the image's peaks), and a padding cell picked to fill K is not valid
        region = valid_region_mask(pad=pad_f, image_size=size, down_ratio=down_ratio, out_size=(Wo, Ho))
        heat = heat * region[:, None]  # [B, C, Ho, Wo]
        pooled = F.max_pool2d(heat, kernel_size=3, stride=1, padding=1)
        heat = torch.where(pooled == heat, heat, torch.zeros_like(heat))
        K = min(max_detections, C * Ho * Wo)
        score_heat, flat = heat.reshape(B, -1).topk(K, dim=1)  # [B, K]
        cls = torch.div(flat, Ho * Wo, rounding_mode="floor")
        pix = flat - cls * (Ho * Wo)
    else:  # read out at given pixels (e.g. the ground-truth centres, for the per-branch analysis)
        pix = indices.to(device=heat.device, dtype=torch.long).clamp(0, Ho * Wo - 1)  # [B, K]
        cls = torch.zeros_like(pix) if index_cls is None else index_cls.to(device=heat.device, dtype=torch.long)
        cls = cls.clamp(0, C - 1)
        K = pix.shape[1]
        score_heat = heat.reshape(B, -1).gather(1, cls * (Ho * Wo) + pix)  # [B, K]
    ys = torch.div(pix, Wo, rounding_mode="floor")
    xs = pix - ys * Wo
    peak = torch.stack((xs, ys), dim=-1).to(dtype)  # [B, K, 2] out px
    valid = score_heat >= score_threshold
    if indices is None:
        valid = valid & region.reshape(B, -1).gather(1, pix)  # [B, K]

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    # -- per-detection regression ----------------------------------------------------------------------------
    dims = decode_dims(at("dims"), cls, dim_mean)  # [B, K, 3] (h, w, l)
    height = dims[..., 0]
    z_dir = decode_direct_depth(at("depth")[..., 0], depth_range)  # [B, K]
    kp_out = peak[..., None, :] + at("keypoints").reshape(B, K, 10, 2)  # [B, K, 10, 2] out px
    kp_img = kp_out * down_ratio - pad_f[:, None, None, :]

    horizon_line, plane_b = ground_planes(
        outputs, calib, pad=pad_f, image_size=size, down_ratio=down_ratio, camera_height=camera_height,
        y_source=y_source, plane=plane, horizon_fit=horizon_fit, ransac_seed=ransac_seed)
    if plane_b is not None:
        yg = y_glo(plane_b[:, None, :], calib_k, kp_img[..., 8, 0], kp_img[..., 8, 1])
        yg = torch.nan_to_num(yg, nan=y_range[1], posinf=y_range[1], neginf=y_range[0]).clamp(*y_range)
    else:
        yg = torch.full_like(z_dir, math.nan)
        horizon_line = torch.full((B, 2), math.nan, device=P2.device, dtype=dtype)
        plane_b = torch.full((B, 4), math.nan, device=P2.device, dtype=dtype)

    use_comp = complementary
    z_kp = branch_depths(kp_img[..., 1], height, calib_k, y_ground=yg if use_comp else None,
                         comp_form=comp_form, depth_range=depth_range)
    depths = torch.cat((z_dir[..., None], z_kp), dim=-1)  # [B, K, n]
    log_sig = [at("depth_log_sigma"), at("keypoint_log_sigma")]
    if use_comp:
        log_sig.append(at("comp_log_sigma"))
    sigmas = torch.exp(torch.cat(log_sig, dim=-1))  # [B, K, n], unclamped at inference (spec §3.3)

    groups_ok = keypoint_group_visible(kp_img, size[:, None, :])  # [B, K, 3]
    parts = [torch.ones_like(groups_ok[..., :1]), groups_ok] + ([groups_ok] if use_comp else [])
    branch_valid = torch.cat(parts, dim=-1)  # [B, K, n]
    if not mask_invalid_groups:
        branch_valid = torch.ones_like(branch_valid)
    depth, sigma = depth_ensemble(depths, sigmas, branch_valid if mask_invalid_groups else None)
    # the release's uncertainty-aware confidence (TEST.UNCERTAINTY_AS_CONFIDENCE); off: the heatmap alone
    score = score_heat * (1 - sigma.clamp(0.01, 1.0)) if uncertainty_as_confidence else score_heat

    # -- location, orientation, 2D box ------------------------------------------------------------------------
    center_img = (peak + at("offset_3d")) * down_ratio - pad_f[:, None, :]  # [B, K, 2]
    center_3d = calib_k.unproject(center_img[..., 0], center_img[..., 1], depth)  # [B, K, 3]
    location = center_3d + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), -1)
    alpha = decode_alpha(at("ori_cls"), at("ori_offset"))
    ry = ry_from_alpha(alpha, center_3d[..., 0], center_3d[..., 2])

    ltrb = F.relu(at("box2d"))  # [B, K, 4]
    box = torch.cat((peak - ltrb[..., :2], peak + ltrb[..., 2:]), dim=-1) * down_ratio
    box = box - pad_f[:, None, :].repeat(1, 1, 2)
    lim_hi = (size.to(dtype) - 1)[:, None, :].repeat(1, 1, 2)  # [B, 1, 4] (W-1, H-1, W-1, H-1)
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
