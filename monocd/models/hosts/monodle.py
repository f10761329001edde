"""The MonoDLE host (Ma et al., CVPR 2021, "Delving into Localization Errors for Monocular 3D Object
Detection"), written from its paper and what its public release documents.

Network: DLA-34 + the plain-conv DLAUp neck (no DCN; ``neck='plain'``), then seven heads on the 64-channel
stride-4 map, each "3x3 conv (64 -> head_conv, bias) + ReLU + 1x1 conv" (no BN):

========== ==== =========================================================================================
head        ch  meaning (out px unless said otherwise)
========== ==== =========================================================================================
heatmap      C  class heatmap at the projected 3D centre; output bias -2.19 (sigmoid = 0.1)
offset_2d    2  2D-box centre - the integer heatmap peak
size_2d      2  2D-box (w, h)
depth        2  (o, c): depth ``1 / sigmoid(o) - 1``, and c = log sigma of its Laplacian uncertainty
offset_3d    2  projected 3D centre - the integer peak
size_3d      3  (h, w, l) metres, directly (the release's default) or as a residual to the class mean
heading     24  12 bin logits (bins centred at k * 30 deg) + 12 residuals (rad) of the observation angle
========== ==== =========================================================================================

The seven 3x3 convolutions read the same map and have no normalisation, so they run as ONE convolution
with ``7 * head_conv`` outputs followed by ReLU (the same numbers as seven separate heads). Initialisation
as released: the heatmap head's 3x3 conv keeps PyTorch's default, every other conv weight ~ N(0, 0.001)
with zero bias.

Losses (weights all 1, as released), normalised like the rest of the package by ``max(1, count)``:

- ``hm_loss``: the penalty-reduced focal loss (:func:`monocd.models.losses.focal_loss`) / number of peaks;
- ``offset2d_loss``, ``size2d_loss``, ``offset3d_loss``: L1, averaged over objects and channels;
- ``depth_loss``: Laplacian aleatoric uncertainty ``sqrt(2) exp(-c) |d - d*| + c``. The release calls c
  "log_variance" but uses it as log sigma: the issue's form ``sqrt(2) exp(-lv/2) |d - d*| + lv/2`` is the
  same loss with ``c = lv / 2``. (The release writes sqrt(2) as 1.4142.)
- ``size3d_loss``: dimension-aware L1: ``|s - s*| / D*`` times the no-grad compensation weight
  ``sum |s - s*| / sum (|s - s*| / D*)``, so its value is the plain L1 mean and only the gradients are
  re-weighted by ``1 / D*`` (``D*`` the ground-truth dimension, metres). The release divides by its size
  target, which is the dimension itself with its default ``meanshape: False``, and the residual with
  ``meanshape: True`` (its issue #30: negative residuals flip the gradient); we always divide by ``D*``.
- ``heading_loss``: cross entropy over the 12 bins + L1 of the ground-truth bin's residual.

Targets come from the shared Batch (``docs/interfaces.md``); :func:`monodle_targets` adds what MonoDLE needs
on top (2D-box centre offset and size, 12-bin heading, size target, the 2D / 3D masks). Differences to
the release's data pipeline, each forced by the shared encoder or our augmentation:

- The heatmap peak is ``floor(x + 0.5)`` of the projected 3D centre (the release truncates), and an object
  whose projected 3D centre leaves the image keeps a peak at the border intersection (MonoFlex's encoding);
  the release drops such objects. Here they train every MonoDLE term, the 3D offset included (plain L1).
- The 2D box is the projected 3D box when it lies inside the image, else the label box (the release's
  default ``bbox2d_type: anno`` always takes the label box).
- The release masks the 3D terms (depth, 3D offset, 3D size) on samples that went through its random
  crop / scale (``mask_3d``). Our pipeline has flip only, which keeps every 3D target exact, so
  ``mask_3d == mask`` unless a batch carries the optional per-image flag ``crop_scale_aug [B]``.
- Filters (depth 2..65 m, KITTI's "unknown" difficulty dropped) are the config's ``data.filters``.

Decoding: 3x3 max-pool peaks, top-K, ``valid = heat >= score_threshold`` (0.2) on the heatmap score, then
``score = heat * exp(-c)`` as released (threshold first, then the uncertainty factor; scores may exceed 1
for sigma < 1 m). Location: the 3D centre unprojected at the depth with the full ``P2``, moved down by
h/2; ``ry = alpha + atan2(x, z)`` (the release uses the 3D centre's column, the same up to the translation
column of ``P2``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from monocd.errors import MonocdError
from monocd.geometry import Calibration, ry_from_alpha, wrap_angle
from monocd.models.decode import decode_direct_depth, gather_at, sigmoid_clamped
from monocd.models.losses import focal_loss

#: The heads in the release's order: (output key, channels); ``None`` = the number of classes.
HEADS: tuple[tuple[str, int | None], ...] = (
    ("heatmap", None), ("offset_2d", 2), ("size_2d", 2), ("depth", 2), ("offset_3d", 2), ("size_3d", 3),
    ("heading", 24),
)
HEATMAP_BIAS = -2.19  # as released: sigmoid(-2.19) = 0.1
REGRESSION_INIT_STD = 0.001
NUM_HEADING_BINS = 12
HEADING_BIN_WIDTH = 2 * math.pi / NUM_HEADING_BINS
#: Names of the returned loss terms, in the release's order.
LOSS_NAMES: tuple[str, ...] = (
    "hm_loss", "offset2d_loss", "size2d_loss", "offset3d_loss", "depth_loss", "size3d_loss", "heading_loss",
)


@dataclass(frozen=True)
class MonoDLELossWeights:
    """Weight of each MonoDLE loss term (all 1 in the release)."""

    hm: float = 1.0
    offset2d: float = 1.0
    size2d: float = 1.0
    offset3d: float = 1.0
    depth: float = 1.0
    size3d: float = 1.0
    heading: float = 1.0


# ---------------------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------------------
class MonoDLEHead(nn.Module):
    """MonoDLE's seven heads on the neck's map: ``forward(features [B, 64, Ho, Wo])`` -> raw maps.

    ``stem`` holds the seven 3x3 convs stacked along the outputs in the order of :data:`HEADS`
    (``stem.weight [7 * head_conv, 64, 3, 3]``), ``outputs[key]`` the 1x1 convs.
    """

    def __init__(self, in_channels: int = 64, num_classes: int = 3, head_conv: int = 256) -> None:
        super().__init__()
        self.head_conv = head_conv
        self.channels = {key: (num_classes if ch is None else ch) for key, ch in HEADS}
        self.stem = nn.Conv2d(in_channels, len(HEADS) * head_conv, 3, padding=1, bias=True)
        self.outputs = nn.ModuleDict({key: nn.Conv2d(head_conv, ch, 1, bias=True) for key, ch in self.channels.items()})
        with torch.no_grad():
            for i, key in enumerate(self.channels):
                s = slice(i * head_conv, (i + 1) * head_conv)
                if key == "heatmap":
                    nn.init.constant_(self.outputs[key].bias, HEATMAP_BIAS)
                    continue
                self.stem.weight[s].normal_(0.0, REGRESSION_INIT_STD)
                self.stem.bias[s].zero_()
                nn.init.normal_(self.outputs[key].weight, std=REGRESSION_INIT_STD)
                nn.init.zeros_(self.outputs[key].bias)

    def forward(self, features: Tensor) -> dict[str, Tensor]:  # [B, 64, Ho, Wo] -> key: [B, ch, Ho, Wo]
        stems = torch.split(F.relu(self.stem(features)), self.head_conv, dim=1)
        return {key: self.outputs[key](x) for key, x in zip(self.channels, stems)}


# ---------------------------------------------------------------------------------------------------------
# targets
# ---------------------------------------------------------------------------------------------------------
def heading_to_bin(alpha: Tensor) -> tuple[Tensor, Tensor]:
    """Observation angle ``[...]`` -> (bin ``[...]`` int64 in 0..11, residual ``[...]`` rad in [-15, 15) deg).

    Bin k is centred at ``k * 30 deg`` (bin 0 at 0, bin 6 at 180 deg), the release's ``angle2class``.
    """
    shifted = torch.remainder(alpha + HEADING_BIN_WIDTH / 2, 2 * math.pi)  # [0, 2 pi)
    bins = torch.div(shifted, HEADING_BIN_WIDTH, rounding_mode="floor").long().clamp(0, NUM_HEADING_BINS - 1)
    return bins, shifted - (bins.to(shifted.dtype) * HEADING_BIN_WIDTH + HEADING_BIN_WIDTH / 2)


def heading_from_bins(heading: Tensor) -> Tensor:
    """``heading [..., 24]`` (12 logits, 12 residuals) -> alpha ``[...]`` in [-pi, pi): the argmax bin's centre
    plus its residual."""
    bins = heading[..., :NUM_HEADING_BINS].argmax(dim=-1)  # [...]
    res = heading[..., NUM_HEADING_BINS:].gather(-1, bins[..., None])[..., 0]
    return wrap_angle(bins.to(heading.dtype) * HEADING_BIN_WIDTH + res)


def monodle_targets(batch: dict[str, Tensor], *, dim_mean: Tensor, size_residual: bool, down_ratio: int = 4
                    ) -> dict[str, Tensor]:
    """MonoDLE's per-object targets ``[B, M, ...]`` derived from the shared Batch (pure, batched).

    Returns ``offset_2d [B, M, 2]`` (2D-box centre - ``center``, out px), ``size_2d [B, M, 2]`` (w, h out px),
    ``size_3d [B, M, 3]`` (dims, minus the class mean when ``size_residual``), ``heading_bin [B, M]`` int64,
    ``heading_res [B, M]``, and the masks ``mask_2d`` (= ``mask``) and ``mask_3d`` (``mask`` minus the
    images flagged by the optional ``crop_scale_aug [B]``).
    """
    mask = batch["mask"].bool()  # [B, M]
    device = mask.device
    pad = batch["pad"].to(device=device, dtype=torch.float32)[:, None, :]  # [B, 1, 2]
    box = batch["box2d"].to(device=device, dtype=torch.float32)  # [B, M, 4] img px
    lo = (box[..., :2] + pad) / down_ratio
    hi = (box[..., 2:] + pad) / down_ratio
    center = batch["center"].to(device=device, dtype=torch.float32)  # [B, M, 2]
    dims = batch["dims"].to(device=device, dtype=torch.float32)  # [B, M, 3] (h, w, l)
    cls = batch["cls"].to(device=device, dtype=torch.long)
    size_3d = dims
    if size_residual:
        size_3d = dims - dim_mean.to(device=device, dtype=dims.dtype)[cls.clamp(0, dim_mean.shape[0] - 1)]
    h_bin, h_res = heading_to_bin(batch["alpha"].to(device=device, dtype=torch.float32))
    mask_3d = mask
    if "crop_scale_aug" in batch:
        mask_3d = mask & ~batch["crop_scale_aug"].to(device=device, dtype=torch.bool)[:, None]
    return {
        "offset_2d": (lo + hi) / 2 - center, "size_2d": hi - lo, "size_3d": size_3d,
        "heading_bin": torch.where(mask, h_bin, torch.zeros_like(h_bin)), "heading_res": h_res,
        "mask_2d": mask, "mask_3d": mask_3d,
    }


# ---------------------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------------------
def _masked_sum(values: Tensor, mask: Tensor) -> Tensor:
    return torch.where(mask, values, torch.zeros_like(values)).sum()


def laplacian_depth_loss(depth: Tensor, log_sigma: Tensor, target: Tensor) -> Tensor:
    """``sqrt(2) exp(-c) |d - d*| + c`` elementwise (MonoDLE's aleatoric depth loss, c = log sigma)."""
    return math.sqrt(2.0) * torch.exp(-log_sigma) * (depth - target).abs() + log_sigma


def monodle_losses(
    outputs: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    dim_mean: Tensor,
    size_residual: bool = False,
    weights: MonoDLELossWeights = MonoDLELossWeights(),
    down_ratio: int = 4,
    depth_range: tuple[float, float] = (0.1, 100.0),
    num_positive_reducer: Callable[[Tensor], Tensor] | None = None,
    num_replicas: int = 1,
) -> dict[str, Tensor]:
    """MonoDLE's named, weighted loss terms (:data:`LOSS_NAMES`; module docstring). Their sum is the objective.

    Predictions are read at the ground-truth integer centres; values at empty slots are detached, so nothing
    computed there reaches the network. Under DDP ``num_positive_reducer`` sums the counts over the
    ``num_replicas`` processes before ``max(1, .)`` (the size-3D compensation weight stays per process).
    A batch without objects gives the heatmap's negative term and zero regression terms (as released).
    """
    def norm(count: Tensor) -> Tensor:
        c = count.to(torch.float32)
        if num_positive_reducer is not None:
            c = num_positive_reducer(c)
        return c.clamp(min=1.0) / num_replicas

    heat_logits = outputs["heatmap"]
    device = heat_logits.device
    Wo = heat_logits.shape[-1]
    t = monodle_targets({k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()},
                        dim_mean=dim_mean, size_residual=size_residual, down_ratio=down_ratio)
    mask_2d, mask_3d = t["mask_2d"], t["mask_3d"]  # [B, M]
    center = batch["center"].to(device)
    index = center[..., 1] * Wo + center[..., 0]  # [B, M]

    def read(key: str, mask: Tensor) -> Tensor:  # [B, M, ch]
        g = gather_at(outputs[key].float(), index)
        return torch.where(mask[..., None], g, g.detach())

    n_2d, n_3d = norm(mask_2d.sum()), norm(mask_3d.sum())
    losses: dict[str, Tensor] = {}

    hm_sum, hm_pos = focal_loss(heat_logits, batch["heatmap"].to(device))
    losses["hm_loss"] = weights.hm * hm_sum / norm(hm_pos)

    l1_off2d = (read("offset_2d", mask_2d) - t["offset_2d"]).abs().sum(-1)  # [B, M]
    losses["offset2d_loss"] = weights.offset2d * _masked_sum(l1_off2d, mask_2d) / (2 * n_2d)
    l1_size2d = (read("size_2d", mask_2d) - t["size_2d"]).abs().sum(-1)
    losses["size2d_loss"] = weights.size2d * _masked_sum(l1_size2d, mask_2d) / (2 * n_2d)

    off3d_gt = batch["offset_3d"].to(device=device, dtype=torch.float32)
    l1_off3d = (read("offset_3d", mask_3d) - off3d_gt).abs().sum(-1)
    losses["offset3d_loss"] = weights.offset3d * _masked_sum(l1_off3d, mask_3d) / (2 * n_3d)

    raw_depth = read("depth", mask_3d)  # [B, M, 2]
    z = decode_direct_depth(raw_depth[..., 0], depth_range)
    z_gt = batch["depth"].to(device=device, dtype=torch.float32)
    per = laplacian_depth_loss(z, raw_depth[..., 1], z_gt)
    losses["depth_loss"] = weights.depth * _masked_sum(per, mask_3d) / n_3d

    dims_gt = batch["dims"].to(device=device, dtype=torch.float32)
    dim_safe = torch.where(mask_3d[..., None], dims_gt, torch.ones_like(dims_gt)).clamp(min=1e-3)  # [B, M, 3]
    err = (read("size_3d", mask_3d) - t["size_3d"]).abs()  # [B, M, 3]
    m3 = mask_3d[..., None].expand_as(err)
    scaled = err / dim_safe
    with torch.no_grad():
        num, den = _masked_sum(err, m3), _masked_sum(scaled, m3)
        compensation = torch.where(den > 0, num / den.clamp(min=1e-12), torch.ones_like(den))
    losses["size3d_loss"] = weights.size3d * compensation * _masked_sum(scaled, m3) / (3 * n_3d)

    heading = read("heading", mask_2d)  # [B, M, 24]
    ce = F.cross_entropy(heading[..., :NUM_HEADING_BINS].flatten(0, 1), t["heading_bin"].flatten(),
                         reduction="none").view_as(mask_2d)
    res = heading[..., NUM_HEADING_BINS:].gather(-1, t["heading_bin"][..., None])[..., 0]
    per_h = ce + (res - t["heading_res"]).abs()
    losses["heading_loss"] = weights.heading * _masked_sum(per_h, mask_2d) / n_2d
    return {name: losses[name] for name in LOSS_NAMES}


def check_comp_form(comp_form: str) -> None:
    """MonoDLE has no vertical keypoint segments: only Eq. 14 at the projected 3D centre is defined."""
    if comp_form != "eq14":
        raise MonocdError(f"model.comp_form={comp_form!r} needs the bottom / top rows of vertical keypoint segments; "
                          "the MonoDLE host has none (it gives Eq. 14 at the projected 3D centre): use 'eq14'")


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
MIN_DIM = 0.01  # metres: decoded sizes are clamped to stay positive (the release does not clamp)


def decode_dims(raw: Tensor, cls: Tensor, dim_mean: Tensor, size_residual: bool) -> Tensor:
    """(h, w, l) ``[..., 3]`` from the raw ``size_3d [..., 3]``: itself, or plus the class mean, >= MIN_DIM."""
    if size_residual:
        raw = raw + dim_mean.to(device=raw.device, dtype=raw.dtype)[cls.clamp(0, dim_mean.shape[0] - 1)]
    return raw.clamp(min=MIN_DIM)


def _peaks(heat_logits: Tensor, max_detections: int, indices: Tensor | None, index_cls: Tensor | None
           ) -> tuple[Tensor, Tensor, Tensor]:
    """``(heat [B, K], cls [B, K], flat pixel [B, K])``: 3x3 max-pool peaks and top-K over classes and
    pixels, or the heat at the given ``indices`` / ``index_cls``."""
    B, C, Ho, Wo = heat_logits.shape
    heat = sigmoid_clamped(heat_logits.float())
    if indices is None:
        pooled = F.max_pool2d(heat, kernel_size=3, stride=1, padding=1)
        heat = torch.where(pooled == heat, heat, torch.zeros_like(heat))
        score, flat = heat.reshape(B, -1).topk(min(max_detections, C * Ho * Wo), dim=1)  # [B, K]
        cls = torch.div(flat, Ho * Wo, rounding_mode="floor")
        return score, cls, flat - cls * (Ho * Wo)
    pix = indices.to(device=heat.device, dtype=torch.long).clamp(0, Ho * Wo - 1)
    cls = torch.zeros_like(pix) if index_cls is None else index_cls.to(device=heat.device, dtype=torch.long)
    cls = cls.clamp(0, C - 1)
    return heat.reshape(B, -1).gather(1, cls * (Ho * Wo) + pix), cls, pix


def decode_monodle(
    outputs: dict[str, Tensor],
    *,
    P2: Tensor,
    pad: Tensor,
    image_size: Tensor,
    dim_mean: Tensor,
    size_residual: bool = False,
    down_ratio: int = 4,
    max_detections: int = 50,
    score_threshold: float = 0.2,
    depth_range: tuple[float, float] = (0.1, 100.0),
    indices: Tensor | None = None,
    index_cls: Tensor | None = None,
) -> dict[str, Tensor]:
    """MonoDLE's own detections ``[B, K, ...]`` from its direct depth (module docstring, "Decoding").

    Besides the keys of ``docs/interfaces.md`` ("Decoded detections") that MonoDLE defines (``valid``, ``cls``,
    ``score``, ``heat``, ``box2d``, ``dims``, ``location``, ``ry``, ``alpha``, ``depth``, ``sigma``, ``peak``)
    it returns ``center_uv [B, K, 2]`` (the projected 3D centre, img px), ``log_sigma [B, K]`` (c of the
    direct depth) and ``bottom_uv [B, K, 2]`` (the bottom-face centre projected at the direct depth, img px).
    ``indices`` / ``index_cls``: decode at these flat output pixels instead of the peaks.
    """
    heat_logits = outputs["heatmap"]
    device, dtype = heat_logits.device, torch.float32
    Wo = heat_logits.shape[-1]
    P2 = P2.to(device=device, dtype=dtype)
    pad_f = pad.to(device=device, dtype=dtype)[:, None, :]  # [B, 1, 2]
    size = image_size.to(device=device)
    heat, cls, pix = _peaks(heat_logits, max_detections, indices, index_cls)
    ys = torch.div(pix, Wo, rounding_mode="floor")
    peak = torch.stack((pix - ys * Wo, ys), dim=-1).to(dtype)  # [B, K, 2] out px

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    centre_2d = (peak + at("offset_2d")) * down_ratio - pad_f  # [B, K, 2] img px
    half = at("size_2d") * (down_ratio / 2)
    lim = (size.to(dtype) - 1)[:, None, :].repeat(1, 1, 2)  # [B, 1, 4]
    box2d = torch.minimum(torch.cat((centre_2d - half, centre_2d + half), -1).clamp(min=0), lim)
    raw_depth = at("depth")  # [B, K, 2]
    z = decode_direct_depth(raw_depth[..., 0], depth_range)
    log_sigma = raw_depth[..., 1]
    dims = decode_dims(at("size_3d"), cls, dim_mean, size_residual)  # [B, K, 3]
    centre_uv = (peak + at("offset_3d")) * down_ratio - pad_f  # [B, K, 2] img px
    alpha = heading_from_bins(at("heading"))
    out = {"valid": heat >= score_threshold, "cls": cls, "heat": heat, "peak": peak, "box2d": box2d, "dims": dims,
           "alpha": alpha, "center_uv": centre_uv, "log_sigma": log_sigma}
    out.update(place(out, P2=P2, depth=z, log_sigma=log_sigma))
    bottom_uv, _ = Calibration(P2[:, None]).project(out["location"])  # [B, K, 2]
    out["bottom_uv"] = bottom_uv
    return out


def place(decoded: dict[str, Tensor], *, P2: Tensor, depth: Tensor, log_sigma: Tensor) -> dict[str, Tensor]:
    """``location``, ``ry``, ``depth``, ``sigma``, ``score`` of detections ``decoded`` placed at ``depth [B, K]``
    with uncertainty ``log_sigma [B, K]``: the 3D centre unprojected at that depth (full ``P2 [B, 3, 4]``),
    moved down by h/2; ``score = heat * exp(-log_sigma)`` (the release's confidence)."""
    calib = Calibration(P2.to(depth.dtype)[:, None])  # [B, 1]
    u, v = decoded["center_uv"].unbind(-1)
    centre = calib.unproject(u, v, depth)  # [B, K, 3]
    h = decoded["dims"][..., 0]
    location = centre + torch.stack((torch.zeros_like(h), h / 2, torch.zeros_like(h)), dim=-1)
    ry = ry_from_alpha(decoded["alpha"], centre[..., 0], centre[..., 2])
    return {"location": location, "ry": ry, "depth": depth, "sigma": torch.exp(log_sigma),
            "score": decoded["heat"] * torch.exp(-log_sigma)}
