"""Host-neutral readout helpers every host's loss and decoder use: reading maps at object pixels, flat
pixels as (x, y), the peak search and the real image's region of the output map.

They know nothing of any host's heads (MonoFlex's activations live in :mod:`monocd.models.decode`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from monocd.models.terms import sigmoid_clamped

__all__ = ["extract_peaks", "gather_at", "heat_peaks", "pixel_xy", "readout", "valid_region_mask"]


def gather_at(feature: Tensor, index: Tensor) -> Tensor:
    """Values ``[B, K, C]`` of ``feature [B, C, H, W]`` at flat pixel indices ``index [B, K]`` (y W + x)."""
    B, C = feature.shape[:2]
    flat = feature.reshape(B, C, -1)
    idx = index.clamp(0, flat.shape[-1] - 1)[:, None, :].expand(B, C, index.shape[1])
    return flat.gather(2, idx).transpose(1, 2)


def readout(outputs: dict[str, Tensor], index: Tensor) -> tuple[Tensor, Tensor, Callable[[str], Tensor]]:
    """``(pix, peak, at)`` for reading a network output at flat output pixels ``index [B, N]``: ``pix`` the
    pixels as int64 ``[B, N]``, ``peak`` their (x, y) ``[B, N, 2]`` float32 out px, ``at(key)`` the map
    ``outputs[key]`` there, ``[B, N, ch]`` float32 (every host's ``host_objects`` opens with these)."""
    pix = index.to(torch.long)
    peak = pixel_xy(pix, outputs["heatmap"].shape[-1])

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    return pix, peak, at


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
