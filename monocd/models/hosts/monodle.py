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
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from monocd.data.targets import encode_targets as _encode_targets
from monocd.errors import MonocdError
from monocd.geometry import Calibration, ry_from_alpha, wrap_angle
from monocd.models.complementary import (
    ComplementaryBranch,
    HostObjects,
    compensated_depth_loss,
    complementary_depths_for,
    ground_height,
    ground_planes,
    horizon_hm_loss,
    local_ground_height,
    merge_depths,
    out_to_img,
)
from monocd.models.decode import decode_direct_depth, gather_at, heat_peaks, pixel_xy, valid_region_mask
from monocd.models.losses import LossWeights, training_y_glo
from monocd.models.terms import focal_loss, masked_sum

#: The heads in the release's order: (output key, channels); ``None`` = the number of classes.
HEADS: tuple[tuple[str, int | None], ...] = (
    ("heatmap", None), ("offset_2d", 2), ("size_2d", 2), ("depth", 2), ("offset_3d", 2), ("size_3d", 3),
    ("heading", 24),
)
HEATMAP_BIAS = -2.19  # as released: sigmoid(-2.19) = 0.1
REGRESSION_INIT_STD = 0.001
NUM_HEADING_BINS = 12
HEADING_BIN_WIDTH = 2 * math.pi / NUM_HEADING_BINS
MIN_DIM = 0.01  # metres: decoded sizes are clamped to stay positive (the release does not clamp)
LOG_SQRT2 = 0.5 * math.log(2.0)
#: Names of MonoDLE's own loss terms, in the release's order (``complementary`` adds
#: ``compensated_depth_loss`` and ``horizon_hm_loss``).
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
def laplacian_depth_loss(depth: Tensor, log_sigma: Tensor, target: Tensor) -> Tensor:
    """``sqrt(2) exp(-c) |d - d*| + c`` elementwise (MonoDLE's aleatoric depth loss, c = log sigma)."""
    return math.sqrt(2.0) * torch.exp(-log_sigma) * (depth - target).abs() + log_sigma


def check_comp_form(comp_form: str) -> None:
    """MonoDLE has no vertical keypoint segments: only Eq. 14 at the projected 3D centre is defined."""
    if comp_form != "eq14":
        raise MonocdError(f"model.comp_form={comp_form!r} needs the bottom / top rows of vertical keypoint segments; "
                          "the MonoDLE host has none (it gives Eq. 14 at the projected 3D centre): use 'eq14'")


def decode_dims(raw: Tensor, cls: Tensor, dim_mean: Tensor, size_residual: bool) -> Tensor:
    """(h, w, l) ``[..., 3]`` from the raw ``size_3d [..., 3]``: itself, or plus the class mean, >= MIN_DIM."""
    if size_residual:
        raw = raw + dim_mean.to(device=raw.device, dtype=raw.dtype)[cls.clamp(0, dim_mean.shape[0] - 1)]
    return raw.clamp(min=MIN_DIM)


def monodle_objects(depth: Tensor, log_sigma: Tensor, height: Tensor, center_v: Tensor, ground_uv: Tensor,
                    seg_valid: Tensor | None = None) -> HostObjects:
    """MonoDLE's :class:`HostObjects` (leading dims ``[..]``): D = 1 (the direct depth), S = 1 segment with
    bottom = top = the projected 3D-centre row ``center_v`` (Eq. 14 at the box centre), G = 1.

    ``log_sigma`` is MonoDLE's c = log sigma of its loss ``sqrt(2) e^-c |d - d*| + c``; the record holds
    ``c - log sqrt(2)``, the log of the Laplace scale b that the complementary depth's loss
    ``|d - d*| e^-u + u`` learns as u, so the merge (Eq. 2) weighs both on the same scale.
    """
    return HostObjects(depths=depth[..., None], log_sigmas=(log_sigma - LOG_SQRT2)[..., None], height=height,
                       seg_v=torch.stack((center_v, center_v), dim=-1)[..., None, :], groups=((0,),),
                       ground_uv=ground_uv, seg_valid=seg_valid)


def monodle_losses(
    outputs: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    dim_mean: Tensor,
    weights: LossWeights | None = None,
    complementary: bool = False,
    camera_height: float = 1.65,
    down_ratio: int = 4,
    depth_range: tuple[float, float] = (0.1, 100.0),
    y_range: tuple[float, float] = (-2.14, 4.09),
    uncertainty_range: tuple[float, float] = (-10.0, 10.0),
    comp_form: str = "eq14",
    comp_gradient: bool = True,
    y_source: str = "horizon",
    horizon_fit: str = "ls",
    num_positive_reducer: Callable[[Tensor], Tensor] | None = None,
    num_replicas: int = 1,
    horizon_only: bool = False,
    y_glo_doubled_center: bool = False,
    comp_loss_sum: bool = False,
    zero_if_empty: bool = False,
    size_residual: bool = False,
    host_weights: MonoDLELossWeights = MonoDLELossWeights(),
) -> dict[str, Tensor]:
    """MonoDLE's named, weighted loss terms (:data:`LOSS_NAMES`; module docstring), plus with
    ``complementary`` MonoCD's ``compensated_depth_loss`` and ``horizon_hm_loss`` (weights
    ``weights.compensated_depth``, ``weights.horizon_hm``). Their sum is the objective.

    Predictions are read at the ground-truth integer centres; values at empty slots are detached, so nothing
    computed there reaches the network. Under DDP ``num_positive_reducer`` sums the counts over the
    ``num_replicas`` processes before ``max(1, .)`` (the size-3D compensation weight stays per process).
    A batch without objects gives the heatmap's negative term and zero regression terms, as released
    (``zero_if_empty=True``: every term zero, MonoFlex's guard).

    The complementary depth (one, Eq. 14 at the projected 3D centre): from the predicted 3D-centre row
    (``center + offset_3d``) and height, with ``y_glo`` taken once at the ground-truth bottom centre
    (:func:`monocd.models.losses.training_y_glo`, no gradient) on the ``y_source`` plane; its group is valid
    where the 3D centre projects inside the image (``~trunc``), invalid groups only push their sigma up
    (averaged, or summed with ``comp_loss_sum``). ``y_source='local'`` ("lo."): the predicted bottom centre
    at the direct depth instead of a plane. ``comp_gradient=False`` lets it train only its sigma;
    ``horizon_only`` keeps only ``horizon_hm_loss``. ``comp_form`` must be ``eq14`` (no segments);
    ``y_glo_doubled_center`` (a bug of the MonoCD release, which has no MonoDLE variant) is refused.
    """
    if y_glo_doubled_center:
        raise MonocdError("released_bugs.y_glo_doubled_center reproduces the MonoCD (MonoFlex) release; the MonoDLE "
                          "host has no released MonoCD variant: set it to false")
    weights = weights or LossWeights()
    w = host_weights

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

    def gt(key: str, dtype=torch.float32) -> Tensor:
        return batch[key].to(device=device, dtype=dtype)

    n_2d, n_3d = norm(mask_2d.sum()), norm(mask_3d.sum())
    losses: dict[str, Tensor] = {}

    hm_sum, hm_pos = focal_loss(heat_logits, gt("heatmap"))
    losses["hm_loss"] = w.hm * hm_sum / norm(hm_pos)

    l1_off2d = (read("offset_2d", mask_2d) - t["offset_2d"]).abs().sum(-1)  # [B, M]
    losses["offset2d_loss"] = w.offset2d * masked_sum(l1_off2d, mask_2d) / (2 * n_2d)
    l1_size2d = (read("size_2d", mask_2d) - t["size_2d"]).abs().sum(-1)
    losses["size2d_loss"] = w.size2d * masked_sum(l1_size2d, mask_2d) / (2 * n_2d)

    off3d = read("offset_3d", mask_3d)  # [B, M, 2]
    losses["offset3d_loss"] = w.offset3d * masked_sum((off3d - gt("offset_3d")).abs().sum(-1), mask_3d) / (2 * n_3d)

    raw_depth = read("depth", mask_3d)  # [B, M, 2]
    z = decode_direct_depth(raw_depth[..., 0], depth_range)
    z_gt = gt("depth")
    losses["depth_loss"] = w.depth * masked_sum(laplacian_depth_loss(z, raw_depth[..., 1], z_gt), mask_3d) / n_3d

    dims_gt = gt("dims")
    dim_safe = torch.where(mask_3d[..., None], dims_gt, torch.ones_like(dims_gt)).clamp(min=1e-3)  # [B, M, 3]
    raw_size = read("size_3d", mask_3d)
    err = (raw_size - t["size_3d"]).abs()  # [B, M, 3]
    m3 = mask_3d[..., None].expand_as(err)
    scaled = err / dim_safe
    with torch.no_grad():
        num, den = masked_sum(err, m3), masked_sum(scaled, m3)
        compensation = torch.where(den > 0, num / den.clamp(min=1e-12), torch.ones_like(den))
    losses["size3d_loss"] = w.size3d * compensation * masked_sum(scaled, m3) / (3 * n_3d)

    heading = read("heading", mask_2d)  # [B, M, 24]
    ce = F.cross_entropy(heading[..., :NUM_HEADING_BINS].flatten(0, 1), t["heading_bin"].flatten(),
                         reduction="none").view_as(mask_2d)
    res = heading[..., NUM_HEADING_BINS:].gather(-1, t["heading_bin"][..., None])[..., 0]
    losses["heading_loss"] = w.heading * masked_sum(ce + (res - t["heading_res"]).abs(), mask_2d) / n_2d

    if complementary and not horizon_only:
        check_comp_form(comp_form)
        pad = gt("pad")[:, None, :]  # [B, 1, 2]
        calib = Calibration(gt("P2")[:, None])  # [B, 1]
        center_f = center.to(torch.float32)
        height = decode_dims(raw_size, gt("cls", torch.long), dim_mean, size_residual)[..., 0]  # [B, M]
        center_uv = out_to_img(center_f + off3d, pad, down_ratio)  # [B, M, 2] img px
        if y_source == "local":  # the predicted bottom centre, at the direct depth
            objects = monodle_objects(z, raw_depth[..., 1], height, center_uv[..., 1],
                                      bottom_center_uv(center_uv, z, height, calib))
            y_ground = local_ground_height(objects, calib, y_range)
        else:  # y_glo once at the ground-truth bottom centre, on the y_source plane
            bottom = out_to_img(center_f + gt("keypoints")[..., 8, :], pad, down_ratio)  # [B, M, 2]
            objects = monodle_objects(z, raw_depth[..., 1], height, center_uv[..., 1], bottom)
            y_ground = training_y_glo(outputs, batch, camera_height=camera_height, down_ratio=down_ratio,
                                      y_range=y_range, y_source=y_source, horizon_fit=horizon_fit,
                                      bottom_uv=bottom)  # [B, M]
        z_comp = complementary_depths_for(objects, y_ground, calib, comp_form, depth_range,
                                          detach_inputs=not comp_gradient)  # [B, M, 1]
        u_comp = read("comp_log_sigma", mask_3d).clamp(*uncertainty_range)  # [B, M, 1]
        trunc = gt("trunc", torch.bool)
        ok, bad = (mask_3d & ~trunc)[..., None], (mask_3d & trunc)[..., None]
        losses["compensated_depth_loss"] = compensated_depth_loss(
            z_comp, u_comp, z_gt, group_valid=ok, group_invalid=bad, n_valid=norm(ok.sum()),
            n_invalid=norm(bad.sum()), weight=weights.compensated_depth, sum_invalid=comp_loss_sum)
    if complementary:
        losses["horizon_hm_loss"] = horizon_hm_loss(outputs["horizon"], gt("horizon_heatmap"),
                                                    weight=weights.horizon_hm, norm=norm)
    if zero_if_empty:
        total = mask_2d.sum().to(torch.float32)
        if num_positive_reducer is not None:
            total = num_positive_reducer(total)
        losses = {k: v * (total > 0).to(torch.float32) for k, v in losses.items()}
    return losses


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
def bottom_center_uv(center_uv: Tensor, depth: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """The bottom-face centre ``[.., 2]`` img px of boxes whose 3D centre projects to ``center_uv [.., 2]`` at
    camera depth ``depth [..]``: unprojected there (full ``P2``), moved down by ``height / 2``, projected."""
    centre = calib.unproject(center_uv[..., 0], center_uv[..., 1], depth)  # [.., 3]
    down = torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), dim=-1)
    return calib.project(centre + down)[0]


def monodle_host_objects(
    outputs: dict[str, Tensor],
    *,
    index: Tensor,  # [B, N] flat output pixels
    cls: Tensor,  # [B, N]
    pad: Tensor,  # [B, 2]
    dim_mean: Tensor,  # [C, 3]
    down_ratio: int = 4,
    P2: Tensor | None = None,  # [B, 3, 4]
    image_size: Tensor | None = None,  # [B, 2] (W, H): gives seg_valid
    depth_range: tuple[float, float] = (0.1, 100.0),
    uncertainty_range: tuple[float, float] | None = None,
    size_residual: bool = False,
) -> HostObjects:
    """The contract record of the objects at ``index`` (``[B, N]``), from the predictions alone.

    ``ground_uv`` (where ``y_glo`` is read) is the bottom-face centre: the projected 3D centre unprojected at
    the direct depth, moved down by h/2 and projected again (full ``P2``). For a box at its true depth this
    is exactly its bottom centre, and a depth error moves it only along the object's vertical, which changes
    ``y_glo`` only through the road's tilt. The 2D box bottom, the other candidate, is the lowest projected
    corner, not the bottom centre (tens of pixels below it for a near car), and is cut by truncation and
    occlusion. ``seg_valid [B, N, 1]``: the 3D centre projects inside the image.
    """
    if P2 is None:
        raise ValueError("MonoDLEHost.host_objects needs P2 for the bottom-centre point")
    Wo = outputs["heatmap"].shape[-1]
    pix = index.to(torch.long)
    peak = pixel_xy(pix, Wo)  # [B, N, 2] out px

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    raw_depth = at("depth")
    z = decode_direct_depth(raw_depth[..., 0], depth_range)  # [B, N]
    log_sigma = raw_depth[..., 1]
    if uncertainty_range is not None:
        log_sigma = log_sigma.clamp(*uncertainty_range)
    h = decode_dims(at("size_3d"), cls, dim_mean, size_residual)[..., 0]
    center_uv = out_to_img(peak + at("offset_3d"), pad.to(peak)[:, None, :], down_ratio)  # [B, N, 2] img px
    bottom_uv = bottom_center_uv(center_uv, z, h, Calibration(P2.to(peak)[:, None]))
    seg_valid = None
    if image_size is not None:
        lim = (image_size.to(peak) - 1)[:, None, :]  # [B, 1, 2]
        seg_valid = ((center_uv >= 0) & (center_uv <= lim)).all(-1, keepdim=True)  # [B, N, 1]
    return monodle_objects(z, log_sigma, h, center_uv[..., 1], bottom_uv, seg_valid)


def decode_monodle(
    outputs: dict[str, Tensor],
    *,
    P2: Tensor,
    pad: Tensor,
    image_size: Tensor,
    dim_mean: Tensor,
    complementary: bool = False,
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
    size_residual: bool = False,
) -> dict[str, Tensor]:
    """MonoDLE's detections ``[B, K, ...]``: the "Decoded detections" dict of ``docs/interfaces.md``
    (module docstring, "Decoding"), keywords as :func:`monocd.models.decode.decode`.

    ``depths`` / ``sigmas`` ``[B, K, 1 or 2]``: the direct depth [and the complementary one]; ``sigmas`` are
    Laplace scales b (as for every host; MonoDLE's c = log(sqrt(2) b)). ``depth`` / ``sigma``: their merge
    (Eq. 2), or the direct depth. ``score = heat * exp(-c)`` with ``c = log(sqrt(2) sigma)`` (exactly the
    release's confidence without the branch), or ``heat`` with ``uncertainty_as_confidence=False``.
    ``keypoints`` is ``[B, K, 0, 2]`` (no keypoints). ``mask_invalid_groups`` leaves the complementary depth
    out where the 3D centre projects outside the image. ``y_source='local'``: ``y`` of the bottom centre at
    the direct depth (no plane). ``released_semantics`` (the MonoCD release's decoder) is refused.
    """
    if released_semantics:
        raise MonocdError("decode.released_semantics reproduces the MonoCD (MonoFlex) release's decoder; the MonoDLE "
                          "host has no released MonoCD variant: set it to false")
    heat_logits = outputs["heatmap"]
    device, dtype = heat_logits.device, torch.float32
    B = heat_logits.shape[0]
    P2 = P2.to(device=device, dtype=dtype)
    pad_f = pad.to(device=device, dtype=dtype)
    size = image_size.to(device=device)
    Ho, Wo = heat_logits.shape[-2:]
    # peaks only on the real image (as MonoFlex's decode): the padding's heat is zeroed before the search
    region = (valid_region_mask(pad=pad_f, image_size=size, down_ratio=down_ratio, out_size=(Wo, Ho))
              if indices is None else None)  # [B, Ho, Wo]
    heat, cls, pix, peak = heat_peaks(heat_logits, max_detections, indices, index_cls, region=region)
    K = pix.shape[1]
    valid = heat >= score_threshold  # [B, K]
    if region is not None:
        valid = valid & region.reshape(B, -1).gather(1, pix)

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    centre_2d = out_to_img(peak + at("offset_2d"), pad_f[:, None, :], down_ratio)  # [B, K, 2] img px
    half = at("size_2d") * (down_ratio / 2)
    lim = (size.to(dtype) - 1)[:, None, :].repeat(1, 1, 2)  # [B, 1, 4]
    box2d = torch.minimum(torch.cat((centre_2d - half, centre_2d + half), -1).clamp(min=0), lim)
    dims = decode_dims(at("size_3d"), cls, dim_mean, size_residual)  # [B, K, 3]
    objects = monodle_host_objects(outputs, index=pix, cls=cls, pad=pad_f, dim_mean=dim_mean, down_ratio=down_ratio,
                                   P2=P2, image_size=size, depth_range=depth_range, size_residual=size_residual)

    calib_k = Calibration(P2[:, None])  # [B, 1]
    horizon_line, plane_b = ground_planes(
        outputs, Calibration(P2), pad=pad_f, image_size=size, down_ratio=down_ratio, camera_height=camera_height,
        y_source=y_source, plane=plane, horizon_fit=horizon_fit, ransac_seed=ransac_seed)
    if plane_b is not None:
        yg = ground_height(plane_b, calib_k, objects.ground_uv, y_range)  # [B, K]
    else:
        yg = (local_ground_height(objects, calib_k, y_range) if y_source == "local"
              else torch.full((B, K), math.nan, device=device, dtype=dtype))
        horizon_line = torch.full((B, 2), math.nan, device=device, dtype=dtype)
        plane_b = torch.full((B, 4), math.nan, device=device, dtype=dtype)
    z_comp = None
    if complementary:
        check_comp_form(comp_form)
        z_comp = complementary_depths_for(objects, yg, calib_k, comp_form, depth_range)  # [B, K, 1]
    assert objects.seg_valid is not None
    branch_valid = torch.cat([torch.ones_like(objects.seg_valid)] + ([objects.seg_valid] if complementary else []), -1)
    if not mask_invalid_groups:
        branch_valid = torch.ones_like(branch_valid)
    depth, sigma, depths, sigmas = merge_depths(
        objects.depths, objects.log_sigmas, z_comp, at("comp_log_sigma") if complementary else None,
        branch_valid if mask_invalid_groups else None)
    score = heat * torch.exp(-(torch.log(sigma) + LOG_SQRT2)) if uncertainty_as_confidence else heat

    u, v = out_to_img(peak + at("offset_3d"), pad_f[:, None, :], down_ratio).unbind(-1)
    centre = calib_k.unproject(u, v, depth)  # [B, K, 3]
    h = dims[..., 0]
    location = centre + torch.stack((torch.zeros_like(h), h / 2, torch.zeros_like(h)), dim=-1)
    alpha = heading_from_bins(at("heading"))
    ry = ry_from_alpha(alpha, centre[..., 0], centre[..., 2])
    return {
        "valid": valid, "cls": cls, "score": score, "heat": heat, "box2d": box2d, "dims": dims,
        "location": location, "ry": ry, "alpha": alpha, "depths": depths, "sigmas": sigmas,
        "branch_valid": branch_valid, "depth": depth, "sigma": sigma, "y_glo": yg, "peak": peak,
        "keypoints": torch.zeros(B, K, 0, 2, device=device, dtype=dtype), "horizon_line": horizon_line,
        "ground_plane": plane_b,
    }


# ---------------------------------------------------------------------------------------------------------
# the host
# ---------------------------------------------------------------------------------------------------------
class MonoDLEHost(MonoDLEHead):
    """MonoDLE heads + losses + decode behind the host contract (:mod:`monocd.models.hosts.base`).

    With ``complementary`` (a :class:`ComplementaryBranch` with ``num_depths=1`` and its own stems) the
    forward also returns ``horizon [B, 1, Ho, Wo]`` and ``comp_log_sigma [B, 1, Ho, Wo]`` (``num_depths=0``,
    the horizon-only control: ``horizon`` alone).
    """

    name: ClassVar[str] = "monodle"
    num_comp_depths: ClassVar[int] = 1
    fuses_complementary_stems: ClassVar[bool] = False
    branch_names: ClassVar[tuple[str, ...]] = ("direct",)
    comp_branch_names: ClassVar[tuple[str, ...]] = ("comp_center",)
    #: the complementary forms it defines (no vertical segments: Eq. 14 at the projected 3D centre only)
    comp_forms: ClassVar[tuple[str, ...]] = ("eq14",)
    target_keys: ClassVar[tuple[str, ...]] = (
        "heatmap", "horizon_heatmap", "mask", "cls", "center", "offset_3d", "trunc", "box2d", "keypoints", "dims",
        "depth", "alpha", "P2", "pad", "image_size", "ground_plane")

    def __init__(
        self,
        *,
        in_channels: int = 64,
        num_classes: int = 1,
        head_conv: int = 256,
        complementary: ComplementaryBranch | None = None,
    ) -> None:
        super().__init__(in_channels, num_classes, head_conv)
        if complementary is not None and (complementary.num_depths not in (0, 1)
                                          or (complementary.stem_names and complementary.stems is None)):
            raise MonocdError("the MonoDLE host carries a ComplementaryBranch(own_stems=True, num_depths=1 or 0 for "
                              "the horizon-only control)")
        self.complementary = complementary

    def forward(self, features: Tensor, edge_indices: Tensor | None = None,
                edge_len: Tensor | None = None) -> dict[str, Tensor]:  # no edge fusion: the extras are unused
        out = super().forward(features)
        if self.complementary is not None:
            out.update(self.complementary(features))
        return out

    losses = staticmethod(monodle_losses)
    host_objects = staticmethod(monodle_host_objects)
    decode = staticmethod(decode_monodle)
    #: the shared Batch (``monocd.data.targets.encode_targets``); MonoDLE's own targets are derived from it
    #: in the loss (:func:`monodle_targets`)
    encode_targets = staticmethod(_encode_targets)
