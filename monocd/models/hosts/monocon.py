"""The MonoCon host (Liu, Xue and Wu, AAAI 2022, "Learning Auxiliary Monocular Contexts Helps Monocular 3D
Object Detection"), written from its paper and the behaviour its public release documents.

Network: backbone + DLAUp neck (64 channels, stride 4; the release has no deformable conv, our
``neck='plain'``) and one head per output, each ``3x3 conv (bias) + attentive BN + ReLU + 1x1 conv``
(the direction head shares one stem between its bin logits and residuals). Output maps, raw::

    heatmap      C   2D-centre heatmap logits (bias -2.19: sigmoid = 0.1 at init)
    wh           2   2D box width, height, out px
    offset_2d    2   sub-pixel offset of the 2D centre from its integer peak, out px
    keypoints   18   9 x (dx, dy) out px from the integer 2D-centre peak to the 8 projected corners and
                     the projected 3D box centre (MonoCon's "center2kpt" offsets)
    kpt_heatmap  9   auxiliary keypoint heatmaps (one class-agnostic channel per keypoint; training only)
    kpt_offset   2   sub-pixel offset of a keypoint from its integer heatmap peak (training only)
    dims         3   (h, w, l) metres, regressed directly (no class prior, as released)
    depth        1   ``1 / sigmoid(o) - 1`` (= ``exp(-o)``, :func:`monocd.models.decode.decode_direct_depth`)
    depth_log_sigma 1  log of the Laplacian depth std (the release's "log variance" channel)
    ori_cls     12   observation-angle bin logits (bin k centred at k * 30 deg)
    ori_offset  12   residual angle from the bin centre, rad

The auxiliary heads (``kpt_heatmap``, ``kpt_offset``) run only in training mode, as the release drops
them at inference; the other training-only contexts of the paper (wh, 2D offset, corner offsets) are
also read by the decoder here (2D box, 3D centre).

Targets (:func:`encode_targets`) are derived on the device from the common Batch keys (``box2d``,
``center``, ``keypoints``, ``offset_3d``, ``dims``, ``depth``, ``alpha``, ``cls``, ``mask``), losses
(:func:`compute_losses`) and the decoder (:func:`decode`) are pure functions of tensors.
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

NUM_KEYPOINTS = 9  # 8 corners (monocd.geometry.box_corners order) + the projected 3D box centre
NUM_BINS = 12
HEATMAP_BIAS = -math.log(1.0 / 0.1 - 1.0)  # -2.197: sigmoid = 0.1 at init (the release's bias_init)
AN_AFFINE = 10  # number of affine transforms mixed by the attentive normalisation (release)
#: Output channels per head, in the release's head order.
HEAD_CHANNELS: tuple[tuple[str, int], ...] = (
    ("heatmap", -1),  # num_classes
    ("wh", 2),
    ("offset_2d", 2),
    ("keypoints", 2 * NUM_KEYPOINTS),
    ("kpt_heatmap", NUM_KEYPOINTS),
    ("kpt_offset", 2),
    ("dims", 3),
    ("depth", 2),  # split into "depth" and "depth_log_sigma" on output
)
AUX_HEADS = ("kpt_heatmap", "kpt_offset")
#: Depth groups of the complementary depths over the 5 vertical segments of :func:`segments`:
#: the centre segment (4), then the two diagonal edge pairs 0-4 / 2-6 and 1-5 / 3-7, as MonoFlex's.
COMP_GROUPS: tuple[tuple[int, ...], ...] = ((4,), (0, 2), (1, 3))


# ---------------------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------------------
class AttentiveBatchNorm2d(nn.BatchNorm2d):
    """Attentive normalisation (Li, Sun, Wu: "Attentive Normalization", 2020) on a BatchNorm2d.

    BatchNorm without its own affine, then a per-image affine transform mixed from ``num_affine`` learned
    ones: ``y = (a @ W) * bn(x) + (a @ Bv)``, with the mixing weights ``a [B, K]`` from the per-channel
    ratio mean / std of ``x`` over the image, a 1x1 conv (no bias) to K channels, BN over the K channels
    and a hard sigmoid ``relu6(t + 3) / 6``. ``W [K, C]`` starts at N(1, 0.1), ``Bv [K, C]`` at N(0, 0.1).
    """

    def __init__(self, num_features: int, num_affine: int = AN_AFFINE, *, momentum: float = 0.03,
                 eps: float = 1e-3, eps_var: float = 1e-3) -> None:
        super().__init__(num_features, eps=eps, momentum=momentum, affine=False)
        self.eps_var = eps_var
        self.mix_weight = nn.Parameter(torch.empty(num_affine, num_features))
        self.mix_bias = nn.Parameter(torch.empty(num_affine, num_features))
        self.attn_conv = nn.Conv2d(num_features, num_affine, 1, bias=False)
        self.attn_bn = nn.BatchNorm2d(num_affine)
        nn.init.normal_(self.mix_weight, 1.0, 0.1)
        nn.init.normal_(self.mix_bias, 0.0, 0.1)
        nn.init.kaiming_normal_(self.attn_conv.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:  # [B, C, H, W]
        out = super().forward(x)
        var, mean = torch.var_mean(x, dim=(2, 3), keepdim=True)  # [B, C, 1, 1]
        a = F.relu6(self.attn_bn(self.attn_conv(mean * torch.rsqrt(var + self.eps_var))) + 3) / 6  # [B, K, 1, 1]
        a = a.flatten(1)  # [B, K]
        return (a @ self.mix_weight)[..., None, None] * out + (a @ self.mix_bias)[..., None, None]


def _stem(in_channels: int, width: int, norm: str) -> list[nn.Module]:
    if norm == "an":
        bn: nn.Module = AttentiveBatchNorm2d(width)
    elif norm == "bn":
        bn = nn.BatchNorm2d(width, momentum=0.03, eps=1e-3)
    else:
        raise MonocdError(f"MonoCon head norm must be 'an' or 'bn', got {norm!r}")
    return [nn.Conv2d(in_channels, width, 3, padding=1, bias=True), bn, nn.ReLU(inplace=True)]


class MonoConHead(nn.Module):
    """MonoCon's heads on the neck's ``[B, in_channels, H/4, W/4]`` map (module docstring).

    Args:
        in_channels: neck width (64); num_classes: heatmap channels; head_conv: stem width (64 released);
        norm: ``'an'`` (attentive BN, the release) or ``'bn'`` (plain BatchNorm).
    """

    def __init__(self, in_channels: int, num_classes: int, head_conv: int = 64, norm: str = "an") -> None:
        super().__init__()
        self.num_classes = num_classes
        self.heads = nn.ModuleDict()
        for name, ch in HEAD_CHANNELS:
            out = num_classes if ch < 0 else ch
            self.heads[name] = nn.Sequential(*_stem(in_channels, head_conv, norm), nn.Conv2d(head_conv, out, 1))
        self.dir_stem = nn.Sequential(*_stem(in_channels, head_conv, norm))
        self.dir_cls = nn.Conv2d(head_conv, NUM_BINS, 1)
        self.dir_reg = nn.Conv2d(head_conv, NUM_BINS, 1)
        # release init: heatmap biases at prior 0.1; every conv of the regression heads N(0, 0.001), bias 0
        for name in ("heatmap", "kpt_heatmap"):
            nn.init.constant_(self.heads[name][-1].bias, HEATMAP_BIAS)
        regress = [self.heads[n] for n, _ in HEAD_CHANNELS if n not in ("heatmap", "kpt_heatmap")]
        for module in (*regress, self.dir_stem, self.dir_cls, self.dir_reg):
            for m in module.modules():  # every conv, the attentive norms' 1x1 convs included (as released)
                if isinstance(m, nn.Conv2d):
                    nn.init.normal_(m.weight, 0.0, 0.001)
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)

    def forward(self, features: Tensor, aux: bool | None = None) -> dict[str, Tensor]:
        """Raw maps ``[B, ch, H, W]``; ``aux`` (default: training mode) adds the auxiliary heads."""
        aux = self.training if aux is None else aux
        out: dict[str, Tensor] = {}
        for name, head in self.heads.items():
            if name in AUX_HEADS and not aux:
                continue
            out[name] = head(features)
        depth = out.pop("depth")
        out["depth"], out["depth_log_sigma"] = depth[:, :1], depth[:, 1:]
        stem = self.dir_stem(features)
        out["ori_cls"], out["ori_offset"] = self.dir_cls(stem), self.dir_reg(stem)
        return out


# ---------------------------------------------------------------------------------------------------------
# targets
# ---------------------------------------------------------------------------------------------------------
def gaussian_radius(height: Tensor, width: Tensor, min_overlap: float = 0.3) -> Tensor:
    """Radius ``[...]`` of the heatmap Gaussian for boxes ``height x width`` (out px): the smallest of the
    three CornerNet overlap cases, each the positive root ``(b + sqrt(b^2 - 4ac)) / (2a)`` of its quadratic
    (the corrected form of mmdetection, which MonoCon uses with ``min_overlap = 0.3``; the project's
    MonoFlex encoder keeps CenterNet's original ``/ 2`` for cases 2 and 3)."""
    h, w, o = height, width, min_overlap
    b1, c1 = h + w, w * h * (1 - o) / (1 + o)
    r1 = (b1 + torch.sqrt((b1 * b1 - 4 * c1).clamp(min=0))) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - o) * w * h
    r2 = (b2 + torch.sqrt((b2 * b2 - 4 * a2 * c2).clamp(min=0))) / (2 * a2)
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + torch.sqrt((b3 * b3 - 4 * a3 * c3).clamp(min=0))) / (2 * a3)
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_heatmaps(centers: Tensor, radius: Tensor, channel: Tensor, valid: Tensor, num_channels: int,
                  size: tuple[int, int]) -> Tensor:
    """Max-merged Gaussians ``[B, num_channels, Ho, Wo]`` (CenterNet's ``draw_gaussian``, batched).

    ``centers [B, N, 2]`` integer (x, y) out px, ``radius [B, N]`` integer, ``channel [B, N]`` the channel
    of each, ``valid [B, N]``. Each Gaussian has ``sigma = (2 r + 1) / 6``, peak 1, support the square
    ``|dx|, |dy| <= r``, and values below float32 eps (relative to the peak) are zeroed.
    """
    Ho, Wo = size
    B = centers.shape[0]
    xs = torch.arange(Wo, device=centers.device, dtype=torch.float32)
    ys = torch.arange(Ho, device=centers.device, dtype=torch.float32)
    dx = xs - centers[..., 0:1].float()  # [B, N, Wo]
    dy = ys - centers[..., 1:2].float()  # [B, N, Ho]
    r = radius.float()[..., None]  # [B, N, 1]
    sigma = (2 * r + 1) / 6
    gx = torch.where(dx.abs() <= r, torch.exp(-dx * dx / (2 * sigma * sigma)), torch.zeros_like(dx))
    gy = torch.where(dy.abs() <= r, torch.exp(-dy * dy / (2 * sigma * sigma)), torch.zeros_like(dy))
    g = gy[..., :, None] * gx[..., None, :]  # [B, N, Ho, Wo]
    g = torch.where(g < torch.finfo(torch.float64).eps, torch.zeros_like(g), g)
    g = g * valid[..., None, None].to(g.dtype)
    out = torch.zeros(B, num_channels, Ho, Wo, device=centers.device, dtype=g.dtype)
    if g.shape[1] == 0:
        return out
    for c in range(num_channels):  # a few channels: classes or keypoints
        sel = (channel == c)[..., None, None]
        out[:, c] = torch.where(sel, g, torch.zeros_like(g)).amax(dim=1)
    return out


def alpha_to_bin(alpha: Tensor, num_bins: int = NUM_BINS) -> tuple[Tensor, Tensor]:
    """``(bin [...] int64, residual [...])``: bin k is centred at ``k * 2 pi / num_bins``; the residual
    ``alpha - centre`` lies in ``[-pi / num_bins, pi / num_bins)``."""
    width = 2 * math.pi / num_bins
    shifted = torch.remainder(alpha + width / 2, 2 * math.pi)
    idx = torch.div(shifted, width, rounding_mode="floor").long().clamp(0, num_bins - 1)
    return idx, shifted - (idx.to(alpha.dtype) * width + width / 2)


def bin_to_alpha(ori_cls: Tensor, ori_offset: Tensor) -> Tensor:
    """Observation angle ``[...]`` from bin logits / residuals ``[..., num_bins]``: the argmax bin's centre
    plus its residual, wrapped to [-pi, pi)."""
    num_bins = ori_cls.shape[-1]
    idx = ori_cls.argmax(dim=-1, keepdim=True)  # [..., 1]
    res = ori_offset.gather(-1, idx)[..., 0]
    return wrap_angle(idx[..., 0].to(res.dtype) * (2 * math.pi / num_bins) + res)


def keypoints_out(batch: dict[str, Tensor]) -> Tensor:
    """The 9 MonoCon keypoints ``[B, M, 9, 2]`` out px (absolute): the 8 projected corners
    (``center + keypoints[:8]``) and the projected 3D box centre (``center + offset_3d``)."""
    center = batch["center"].float()[..., None, :]  # [B, M, 1, 2]
    corners = center + batch["keypoints"].float()[..., :8, :]
    c3d = center + batch["offset_3d"].float()[..., None, :]
    return torch.cat((corners, c3d), dim=-2)


def encode_targets(batch: dict[str, Tensor], *, num_classes: int, out_size: tuple[int, int], down_ratio: int = 4,
                   min_overlap: float = 0.3) -> dict[str, Tensor]:
    """MonoCon's targets ``[B, M, ...]`` / maps ``[B, ch, Ho, Wo]`` from the common Batch (batched, on its device).

    The 2D centre is the centre of ``box2d`` (out px), its integer peak the floor of it (clamped to the map,
    as the release truncates); ``wh`` the box size in out px; the radius :func:`gaussian_radius` of that
    size (min overlap 0.3), shared by the object's 2D-centre Gaussian (channel = class) and its keypoint
    Gaussians (channel = keypoint). Keypoint offsets from the peak are trained for every keypoint of an
    object; heatmaps and sub-pixel offsets only for keypoints inside the original image. ``out_size`` is
    ``(Ho, Wo)``.
    """
    device = batch["box2d"].device
    Ho, Wo = out_size
    mask = batch["mask"].to(device=device, dtype=torch.bool)  # [B, M]
    pad = batch["pad"].to(device=device, dtype=torch.float32)[:, None, :]  # [B, 1, 2]
    size = batch["image_size"].to(device=device, dtype=torch.float32)[:, None, :]  # [B, 1, 2] (W, H)
    box = batch["box2d"].to(device=device, dtype=torch.float32)  # [B, M, 4] img px
    box_out = (box + pad.repeat(1, 1, 2)) / down_ratio
    ct = (box_out[..., :2] + box_out[..., 2:]) / 2  # [B, M, 2]
    lim = torch.tensor([Wo - 1, Ho - 1], device=device, dtype=torch.float32)
    ct_int = torch.minimum(ct.floor().clamp(min=0), lim)
    wh = box_out[..., 2:] - box_out[..., :2]
    radius = gaussian_radius(wh[..., 1], wh[..., 0], min_overlap).floor().clamp(min=0)  # [B, M]

    kpts = keypoints_out({k: batch[k].to(device) for k in ("center", "keypoints", "offset_3d")})  # [B, M, 9, 2]
    kp_img = kpts * down_ratio - pad[:, :, None, :]
    inside = ((kp_img >= 0) & (kp_img < size[:, :, None, :])).all(-1) & mask[..., None]  # [B, M, 9]
    kp_int = torch.minimum(kpts.floor().clamp(min=0), lim)
    B, M = mask.shape
    cls = batch["cls"].to(device=device, dtype=torch.long)
    heatmap = draw_heatmaps(ct_int, radius, cls, mask, num_classes, (Ho, Wo))
    kp_channel = torch.arange(NUM_KEYPOINTS, device=device).expand(B, M, NUM_KEYPOINTS)
    kpt_heatmap = draw_heatmaps(kp_int.reshape(B, M * NUM_KEYPOINTS, 2),
                                radius[..., None].expand(B, M, NUM_KEYPOINTS).reshape(B, -1),
                                kp_channel.reshape(B, -1), inside.reshape(B, -1), NUM_KEYPOINTS, (Ho, Wo))
    ori_bin, ori_res = alpha_to_bin(batch["alpha"].to(device=device, dtype=torch.float32))
    return {
        "heatmap": heatmap, "kpt_heatmap": kpt_heatmap, "mask": mask, "cls": cls,
        "index": (ct_int[..., 1] * Wo + ct_int[..., 0]).long(),  # [B, M]
        "wh": wh, "offset_2d": ct - ct_int,
        "keypoints": kpts - ct_int[..., None, :],  # [B, M, 9, 2] from the integer peak
        "keypoint_mask": mask[..., None].expand(B, M, NUM_KEYPOINTS),
        "kpt_index": (kp_int[..., 1] * Wo + kp_int[..., 0]).long(),  # [B, M, 9]
        "kpt_offset": kpts - kp_int, "kpt_inside": inside,
        "dims": batch["dims"].to(device=device, dtype=torch.float32),
        "depth": batch["depth"].to(device=device, dtype=torch.float32),
        "ori_bin": ori_bin, "ori_res": ori_res,
    }


# ---------------------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MonoConLossWeights:
    """Weights of MonoCon's terms (all 1 but the 2D size, 0.1; the release's config)."""

    hm: float = 1.0
    wh: float = 0.1
    offset_2d: float = 1.0
    keypoint: float = 1.0
    kpt_hm: float = 1.0
    kpt_offset: float = 1.0
    dims: float = 1.0
    depth: float = 1.0
    alpha_cls: float = 1.0
    alpha_reg: float = 1.0


LOSS_NAMES: tuple[str, ...] = (
    "hm_loss", "wh_loss", "offset_loss", "dims_loss", "keypoint_loss", "kpt_hm_loss", "kpt_offset_loss",
    "alpha_cls_loss", "alpha_reg_loss", "depth_loss",
)


def _sum(values: Tensor, mask: Tensor) -> Tensor:
    return torch.where(mask, values, torch.zeros_like(values)).sum()


def compute_losses(
    outputs: dict[str, Tensor],
    targets: dict[str, Tensor],
    *,
    weights: MonoConLossWeights = MonoConLossWeights(),
    num_positive_reducer: Callable[[Tensor], Tensor] | None = None,
    num_replicas: int = 1,
) -> dict[str, Tensor]:
    """MonoCon's named, weighted loss terms (their sum is the objective), from :func:`encode_targets`.

    - ``hm_loss``, ``kpt_hm_loss``: penalty-reduced focal loss / number of peaks (:func:`focal_loss`).
    - ``wh_loss``, ``offset_loss``: L1 averaged over every coordinate of every object.
    - ``keypoint_loss``, ``kpt_offset_loss``: L1 averaged over the trained keypoint coordinates.
    - ``dims_loss``: dimension-aware L1 (MonoDLE): ``mean(|d - d*| / d*) * c`` with the detached
      ``c = mean |d - d*| / mean(|d - d*| / d*)``: the value of the plain L1 mean, each coordinate's
      gradient scaled by ``1 / d*`` (the release divides by its own detached prediction instead, which
      starts near 0 at its N(0, 0.001) init; we divide by the target, MonoDLE's definition).
    - ``depth_loss``: Laplacian aleatoric uncertainty ``sqrt(2) exp(-s) |z - z*| + s`` (s = log sigma),
      averaged over objects.
    - ``alpha_cls_loss``: per-bin sigmoid cross-entropy against the one-hot bin, averaged over objects x
      bins (the release's ``use_sigmoid=True``); ``alpha_reg_loss``: L1 of the true bin's residual.
    """
    heat = outputs["heatmap"]
    device = heat.device
    mask = targets["mask"]  # [B, M]

    def norm(count: Tensor) -> Tensor:
        c = count.to(torch.float32)
        if num_positive_reducer is not None:
            c = num_positive_reducer(c)
        return c.clamp(min=1.0) / num_replicas

    index = targets["index"]

    def read(key: str) -> Tensor:  # [B, M, ch] at the integer 2D centres
        return gather_at(outputs[key].float(), index)

    n_obj = norm(mask.sum())
    losses: dict[str, Tensor] = {}
    hm_sum, hm_pos = focal_loss(heat, targets["heatmap"])
    losses["hm_loss"] = weights.hm * hm_sum / norm(hm_pos)
    m2 = mask[..., None].expand(*mask.shape, 2)
    losses["wh_loss"] = weights.wh * _sum((read("wh") - targets["wh"]).abs(), m2) / (2 * n_obj)
    losses["offset_loss"] = weights.offset_2d * _sum((read("offset_2d") - targets["offset_2d"]).abs(), m2) / (
        2 * n_obj)

    dims_gt = targets["dims"]
    err = (read("dims") - dims_gt).abs()  # [B, M, 3]
    m3 = mask[..., None].expand_as(err)
    scaled = err / dims_gt.clamp(min=1e-3)
    with torch.no_grad():
        comp = _sum(err, m3) / _sum(scaled, m3).clamp(min=1e-12)
    losses["dims_loss"] = weights.dims * _sum(scaled * comp, m3) / (3 * n_obj)

    kp_err = (read("keypoints").reshape(*mask.shape, NUM_KEYPOINTS, 2) - targets["keypoints"]).abs()
    kp_mask = targets["keypoint_mask"][..., None].expand_as(kp_err)
    losses["keypoint_loss"] = weights.keypoint * _sum(kp_err, kp_mask) / norm(kp_mask.sum())

    if "kpt_heatmap" in outputs:
        k_sum, k_pos = focal_loss(outputs["kpt_heatmap"], targets["kpt_heatmap"])
        losses["kpt_hm_loss"] = weights.kpt_hm * k_sum / norm(k_pos)
        B, M = mask.shape
        sub = gather_at(outputs["kpt_offset"].float(), targets["kpt_index"].reshape(B, -1))  # [B, M*9, 2]
        sub_err = (sub.reshape(B, M, NUM_KEYPOINTS, 2) - targets["kpt_offset"]).abs()
        sub_mask = targets["kpt_inside"][..., None].expand_as(sub_err)
        losses["kpt_offset_loss"] = weights.kpt_offset * _sum(sub_err, sub_mask) / norm(sub_mask.sum())

    logits = read("ori_cls")  # [B, M, 12]
    onehot = F.one_hot(targets["ori_bin"], logits.shape[-1]).to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, onehot, reduction="none")
    losses["alpha_cls_loss"] = weights.alpha_cls * _sum(bce, mask[..., None].expand_as(bce)) / (
        logits.shape[-1] * n_obj)
    res = read("ori_offset").gather(-1, targets["ori_bin"][..., None])[..., 0]  # [B, M]
    losses["alpha_reg_loss"] = weights.alpha_reg * _sum((res - targets["ori_res"]).abs(), mask) / n_obj

    z = decode_direct_depth(read("depth")[..., 0])
    s = read("depth_log_sigma")[..., 0]
    per = math.sqrt(2.0) * torch.exp(-s) * (z - targets["depth"]).abs() + s
    losses["depth_loss"] = weights.depth * _sum(per, mask) / n_obj
    return {name: losses[name].to(device) for name in LOSS_NAMES if name in losses}


# ---------------------------------------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------------------------------------
def segments(kp_img: Tensor) -> Tensor:
    """The 5 vertical segments ``[..., 5, 2]`` (bottom, top) image rows from the 9 keypoints ``[..., 9, 2]``
    img px: the 4 box edges (corner k, corner k + 4) for k = 0..3, then a centre segment from the mean row
    of the 4 bottom corners to the mean row of the 4 top corners."""
    v = kp_img[..., 1]  # [..., 9]
    edges = torch.stack((v[..., 0:4], v[..., 4:8]), dim=-1)  # [..., 4, 2]
    centre = torch.stack((v[..., 0:4].mean(-1), v[..., 4:8].mean(-1)), dim=-1)[..., None, :]
    return torch.cat((edges, centre), dim=-2)


def ground_uv(kp_img: Tensor) -> Tensor:
    """Where y_glo is read: the mean ``[..., 2]`` of the 4 bottom corners' image points."""
    return kp_img[..., 0:4, :].mean(-2)


def decode(
    outputs: dict[str, Tensor],
    *,
    P2: Tensor,
    pad: Tensor,
    image_size: Tensor,
    down_ratio: int = 4,
    max_detections: int = 30,
    score_threshold: float = 0.4,
    depth_range: tuple[float, float] = (0.1, 100.0),
    depth_confidence: bool = True,
) -> dict[str, Tensor]:
    """MonoCon detections padded to ``K = max_detections`` (``docs/interfaces.md``, "Decoded detections").

    Peaks: 3x3 max-pool on the 2D-centre heatmap, top-K over classes x pixels. 2D box from the peak +
    offset +- wh / 2; the projected 3D centre from the 9th keypoint offset; depth ``exp(-o)``; the 3D centre
    unprojected with the full P2 at that depth (the release uses the 3x3 intrinsics); dims direct; alpha
    from the argmax bin, ``ry = alpha + atan2(x, z)``. ``score = heat * exp(-log sigma)`` (the release's
    depth confidence; ``depth_confidence=False``: heat). ``depths`` / ``sigmas`` hold the one direct depth;
    ``keypoints [B, K, 9, 2]`` img px. No ground plane: ``y_glo``, ``horizon_line``, ``ground_plane`` NaN.
    """
    heat_logits = outputs["heatmap"]
    B, C, Ho, Wo = heat_logits.shape
    dtype = torch.float32
    dev = heat_logits.device
    P2 = P2.to(device=dev, dtype=dtype)
    pad_f = pad.to(device=dev, dtype=dtype)[:, None, :]  # [B, 1, 2]
    size = image_size.to(device=dev)
    calib_k = Calibration(P2[:, None])

    heat = sigmoid_clamped(heat_logits.float())
    pooled = F.max_pool2d(heat, kernel_size=3, stride=1, padding=1)
    heat = torch.where(pooled == heat, heat, torch.zeros_like(heat))
    K = min(max_detections, C * Ho * Wo)
    score_heat, flat = heat.reshape(B, -1).topk(K, dim=1)  # [B, K]
    cls = torch.div(flat, Ho * Wo, rounding_mode="floor")
    pix = flat - cls * (Ho * Wo)
    ys = torch.div(pix, Wo, rounding_mode="floor")
    peak = torch.stack((pix - ys * Wo, ys), dim=-1).to(dtype)  # [B, K, 2] out px

    def at(key: str) -> Tensor:
        return gather_at(outputs[key].float(), pix)

    ct = peak + at("offset_2d")
    wh = at("wh")
    box = torch.cat((ct - wh / 2, ct + wh / 2), dim=-1) * down_ratio - pad_f.repeat(1, 1, 2)
    lim_hi = (size.to(dtype) - 1)[:, None, :].repeat(1, 1, 2)
    box2d = torch.minimum(box.clamp(min=0), lim_hi)

    kp_img = (peak[..., None, :] + at("keypoints").reshape(B, K, NUM_KEYPOINTS, 2)) * down_ratio - pad_f[:, :, None]
    depth = decode_direct_depth(at("depth")[..., 0], depth_range)  # [B, K]
    log_sigma = at("depth_log_sigma")[..., 0]
    sigma = torch.exp(log_sigma)
    score = score_heat * torch.exp(-log_sigma) if depth_confidence else score_heat
    dims = at("dims")
    height = dims[..., 0]
    c3d = calib_k.unproject(kp_img[..., 8, 0], kp_img[..., 8, 1], depth)  # [B, K, 3]
    location = c3d + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), -1)
    alpha = bin_to_alpha(at("ori_cls"), at("ori_offset"))
    ry = ry_from_alpha(alpha, c3d[..., 0], c3d[..., 2])
    nan = torch.full((B, K), math.nan, device=dev, dtype=dtype)
    return {
        "valid": score >= score_threshold, "cls": cls, "score": score, "heat": score_heat, "box2d": box2d,
        "dims": dims, "location": location, "ry": ry, "alpha": alpha, "depths": depth[..., None],
        "sigmas": sigma[..., None], "branch_valid": torch.ones_like(depth[..., None], dtype=torch.bool),
        "depth": depth, "sigma": sigma, "y_glo": nan, "peak": peak, "keypoints": kp_img,
        "horizon_line": torch.full((B, 2), math.nan, device=dev, dtype=dtype),
        "ground_plane": torch.full((B, 4), math.nan, device=dev, dtype=dtype),
    }
