"""The SMOKE host (Liu, Wu and Toth, CVPR Workshops 2020, "SMOKE: Single-Stage Monocular 3D Object Detection
via Keypoint Estimation"), written from its paper and what its public release documents.

SMOKE predicts every 3D box from ONE keypoint, the projected 3D centre, with no 2D box at all. Network: the
package's DLA-34 + DLAUp neck (built by :class:`~monocd.models.detector.MonoCD`), then two heads on the
64-channel stride-4 map, each "3x3 conv (64 -> head_conv, bias) + GroupNorm + ReLU + 1x1 conv":

============ ==== ========================================================================================
output key    ch  meaning (raw, pre-activation; out px unless said otherwise)
============ ==== ========================================================================================
heatmap        C  class heatmap at the projected 3D centre; output bias -2.19 (sigmoid = 0.1)
depth          1  delta_z: ``z = mu_z + delta_z * sigma_z`` with ``(mu_z, sigma_z) = (28.01, 16.32)`` m
offset_3d      2  projected 3D centre - the integer heatmap peak
dims           3  log-scale residuals of (h, w, l) to the class mean: ``dims = mean * exp(sigmoid(x) - 0.5)``
ori            2  (sin alpha, cos alpha) of the observation angle (any scale: decoded by ``atan2``)
============ ==== ========================================================================================

The last four are the 8 channels of the one regression head (its 1x1 conv, in this order: the release's
``REGRESSION_CHANNEL = (1, 2, 3, 2)``), returned as four views. GroupNorm has 32 groups when the width
divides by 32, else 16, as released; widths that divide by neither (tiny test heads) use ``gcd(width, 32)``.
Initialisation as released: PyTorch's default conv weights, the heatmap output bias -2.19, every bias of
the regression head zero.

Where paper and release differ we follow the release (the release's choices, as the paper does not
state them): the dimension residual passes through ``sigmoid(x) - 0.5`` (so dims stay within
``exp(+-0.5)`` of the class mean), and the (sin, cos) vector is L2-normalised by the release's forward,
which leaves the angle unchanged (here ``atan2`` does not need it). The release decodes its vector
``(v0, v1)`` as ``alpha = atan2(v0, v1) - pi/2``; since the vector is never supervised directly (only
through the rebuilt corners) that is the same model up to a fixed rotation of its two outputs, and we keep
the paper's reading ``alpha = atan2(sin, cos)``.
The class means are the package's (``dim_mean``, :data:`monocd.engine.build.CLASS_DIM_MEAN`), not the
release's ``DIMENSION_REFERENCE``, whose Car entry, given as (l, h, w) = (3.88, 1.63, 1.53), has height
and width swapped against KITTI's Car mean (h, w) = (1.53, 1.63); the bounded residual absorbs it there.

Losses (:meth:`SMOKEHost.own_losses`, weights as released):

- ``hm_loss``: the penalty-reduced focal loss (:func:`monocd.models.terms.focal_loss`) / number of peaks;
- the disentangled L1 loss on the 8 box corners: for each group, the box rebuilt with that group's
  prediction and every other parameter at ground truth, ``sum |corners - corners*|`` over the objects'
  8 corners x 3 coordinates: ``depth_loss`` (delta_z), ``offset_loss`` (the sub-pixel centre offset),
  ``dim_loss`` (the three dimensions) and ``ori_loss`` (alpha, turned into ry at the ground-truth
  location; the four groups issue #19 specifies). The release puts depth and offset into one location
  group; ``model.host_options.joint_location: true`` gives that ``loc_loss`` instead of the two. Each term is divided by ``reg_divisor * M`` (the release's
  ``LOSS_WEIGHT[1] = 10`` times ``MAX_OBJECTS``, here ``M``, the Batch's object slots), NOT by the
  number of objects: that is how the release normalises (its "weight" 10 divides). The batch is summed.
- Two differences to the release's rebuild: the 3D centre is unprojected with the full ``P2`` (the release
  uses ``K``, its 3x3 part, and drops the translation column), and the rebuilt centre is moved to the
  bottom face by the GROUND-TRUTH height in the depth / offset groups (the release uses the predicted
  height there, which lets the dimension head into the location group and breaks the disentangling).

Targets (:func:`smoke_encode_targets`, :func:`smoke_targets`): the shared Batch
(:func:`monocd.data.targets.encode_targets`) with SMOKE's own heatmap: a Gaussian at the projected 3D
centre of each object slot, its radius the release's rule :func:`smoke_radius` (the smallest root of
CornerNet's three quadratics, with the minus sign, on the projected 3D box's extent clipped to the output
map), which is far smaller than CenterNet's (a 10 x 10 px box gets radius 0, a single peak pixel). Objects
whose projected 3D centre leaves the image are dropped in the release: ``data.filters.consider_outside:
false`` in its configs. The peak is ``floor(x + 0.5)`` (shared encoder; the release truncates), so the
offsets lie in [-0.5, 0.5).

Decoding (the host base class's pipeline, :meth:`SMOKEHost.peak_objects`): 3x3 max-pool peaks, top-K, ``valid = heat >= score_threshold`` (0.25
released), ``score = heat`` (SMOKE has no confidence: the merged sigma is reported, not folded into the score, so
that the branch on / off rank detections alike); depth clamped to ``depth_range``; location = the 3D
centre unprojected at the depth with the full ``P2``, moved down by h/2; ``ry = alpha + atan2(x, z)``; the
2D box is the projected 3D box clipped to the image (as the release; the base class's rule for a host
without a 2D-box head).

The complementary depth (:data:`SMOKEHost.comp_branch_names`): like MonoDLE, Eq. 14 at the projected 3D
centre row, ``y_glo`` at the bottom-face centre, ONE depth. SMOKE's direct depth has no uncertainty, which
the merge (Eq. 2) needs, so with the branch the host adds ``depth_log_sigma`` (a 1x1 conv on the regression
head's hidden map: log of the Laplace scale of the direct depth) trained by ``direct_sigma_loss =
|z - z*| e^-u + u`` with ``z`` DETACHED: it learns how wrong the direct depth is without changing how
SMOKE trains it. Neither SMOKE nor MonoCD defines this term (MonoCD's Table 2 hosts all have a depth
uncertainty); it is ours. Its weight is 0.1, the complementary depth's (a tiny-run check: at weight 1 it
was the largest term of the objective, and its gradient reaches the regression stem that SMOKE shares).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from monocd.data.kitti import LabelArrays
from monocd.data.targets import canvas_layout, draw_gaussian
from monocd.data.targets import encode_targets as _encode_targets
from monocd.geometry import Calibration, box_corners, project_boxes_2d, ry_from_alpha, wrap_angle
from monocd.models.complementary import (
    ComplementaryBranch,
    HostObjects,
    center_objects,
    keypoint_bottom_uv,
    out_to_img,
)
from monocd.models.hosts.base import (
    ComplementaryTerms,
    DecodeOptions,
    Host,
    LossContext,
    PeakContext,
    PeakObjects,
    TargetObjects,
)
from monocd.models.peaks import readout
from monocd.models.terms import focal_loss, masked_sum

#: The regression head's channels in the release's order: (output key, channels).
REGRESSION: tuple[tuple[str, int], ...] = (("depth", 1), ("offset_3d", 2), ("dims", 3), ("ori", 2))
HEATMAP_BIAS = -2.19  # as released: sigmoid(-2.19) = 0.1
DEPTH_REF: tuple[float, float] = (28.01, 16.32)  # (mu_z, sigma_z) m, the release's DEPTH_REFERENCE
RELEASE_REG_DIVISOR = 10.0  # the release's LOSS_WEIGHT[1], which divides its regression loss
#: Names of SMOKE's own loss terms (``joint_location`` gives ``loc_loss`` for the depth and offset ones;
#: ``complementary`` adds ``direct_sigma_loss``, then the base class's ``compensated_depth_loss`` and
#: ``horizon_hm_loss``).
LOSS_NAMES: tuple[str, ...] = ("hm_loss", "loc_loss", "depth_loss", "offset_loss", "dim_loss", "ori_loss",
                               "direct_sigma_loss")


@dataclass(frozen=True)
class SMOKELossWeights:
    """SMOKE's loss weights as released: the heatmap term 1, the regression terms divided by
    ``reg_divisor * M`` (``M`` object slots); ``direct_sigma`` weighs our direct-depth sigma term (0.1, as
    MonoCD weighs its complementary depth's: the two sigmas that Eq. 2 compares are trained alike)."""

    hm: float = 1.0
    reg_divisor: float = RELEASE_REG_DIVISOR
    direct_sigma: float = 0.1


@dataclass(frozen=True)
class SMOKEOptions:
    """``model.host_options`` of the SMOKE host."""

    # the release's three corner groups (depth and offset joined into one location group, ``loc_loss``)
    # instead of the four of issue #19
    joint_location: bool = False


def group_norm(channels: int) -> nn.GroupNorm:
    """The release's head GroupNorm: 32 groups when ``channels`` divides by 32, else 16 (``gcd`` with 32 for
    widths that divide by neither, where the release would fail)."""
    groups = 32 if channels % 32 == 0 else 16
    if channels % groups:
        groups = math.gcd(channels, 32)
    return nn.GroupNorm(groups, channels)


# ---------------------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------------------
class SMOKEHead(nn.Module):
    """SMOKE's two heads on the neck's map: ``forward(features [B, 64, Ho, Wo])`` -> raw maps.

    ``stems['heatmap' | 'regression']`` are the "3x3 conv + GroupNorm + ReLU" parts, ``outputs[...]`` the
    1x1 convs (``outputs['regression']`` has the 8 channels of :data:`REGRESSION`). With
    ``direct_sigma`` also ``outputs['depth_log_sigma']`` (1x1 on the regression stem, see the module doc).
    """

    def __init__(self, in_channels: int = 64, num_classes: int = 3, head_conv: int = 256,
                 direct_sigma: bool = False) -> None:
        super().__init__()
        self.regression_channels = sum(ch for _, ch in REGRESSION)

        def stem() -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(in_channels, head_conv, 3, padding=1, bias=True), group_norm(head_conv),
                                 nn.ReLU(inplace=True))

        self.stems = nn.ModuleDict({"heatmap": stem(), "regression": stem()})
        outputs = {"heatmap": nn.Conv2d(head_conv, num_classes, 1, bias=True),
                   "regression": nn.Conv2d(head_conv, self.regression_channels, 1, bias=True)}
        if direct_sigma:
            outputs["depth_log_sigma"] = nn.Conv2d(head_conv, 1, 1, bias=True)
        self.outputs = nn.ModuleDict(outputs)
        with torch.no_grad():
            nn.init.constant_(self.outputs["heatmap"].bias, HEATMAP_BIAS)
            for conv in (self.stems["regression"][0], self.outputs["regression"]):
                nn.init.zeros_(conv.bias)
            if direct_sigma:
                nn.init.zeros_(self.outputs["depth_log_sigma"].bias)

    def forward(self, features: Tensor) -> dict[str, Tensor]:  # [B, 64, Ho, Wo] -> key: [B, ch, Ho, Wo]
        hidden = self.stems["regression"](features)  # [B, head_conv, Ho, Wo]
        reg = self.outputs["regression"](hidden)  # [B, 8, Ho, Wo]
        out = {"heatmap": self.outputs["heatmap"](self.stems["heatmap"](features))}
        out.update(zip((k for k, _ in REGRESSION), torch.split(reg, [ch for _, ch in REGRESSION], dim=1)))
        if "depth_log_sigma" in self.outputs:
            out["depth_log_sigma"] = self.outputs["depth_log_sigma"](hidden)
        return out


# ---------------------------------------------------------------------------------------------------------
# box coder: raw channels <-> box parameters, and the box rebuilt from them (every formula from geometry)
# ---------------------------------------------------------------------------------------------------------
def decode_smoke_depth(raw: Tensor) -> Tensor:
    """``z = mu_z + delta_z sigma_z`` ``[..]`` from ``raw [..]`` (not clamped: the loss sees the raw value)."""
    return DEPTH_REF[0] + raw * DEPTH_REF[1]


def class_means(cls: Tensor, dim_mean: Tensor) -> Tensor:
    """``[.., 3]`` (h, w, l) class means of ``cls [..]``."""
    return dim_mean.to(device=cls.device)[cls.long().clamp(0, dim_mean.shape[0] - 1)]


def decode_smoke_dims(raw: Tensor, cls: Tensor, dim_mean: Tensor) -> Tensor:
    """(h, w, l) ``[.., 3]``: the class mean times ``exp(sigmoid(raw) - 0.5)`` (the release's bounded residual)."""
    return class_means(cls, dim_mean).to(raw.dtype) * torch.exp(torch.sigmoid(raw) - 0.5)


def decode_smoke_alpha(raw: Tensor) -> Tensor:
    """alpha ``[..]`` in [-pi, pi) of the (sin, cos) vector ``raw [.., 2]`` (its scale does not matter)."""
    return wrap_angle(torch.atan2(raw[..., 0], raw[..., 1]))


def smoke_center(peak: Tensor, offset: Tensor, depth: Tensor, *, pad: Tensor, calib: Calibration,
                 down_ratio: int) -> Tensor:
    """The 3D box centre ``[.., 3]``: the projected centre ``peak + offset`` (out px ``[.., 2]``) taken to the
    original image and unprojected at camera depth ``depth [..]`` (full ``P2``)."""
    u, v = out_to_img(peak + offset, pad, down_ratio).unbind(-1)
    return calib.unproject(u, v, depth)


def bottom_from_center(center: Tensor, height: Tensor) -> Tensor:
    """The bottom-face centre ``[.., 3]`` (the KITTI location) of a box of ``height [..]`` centred at
    ``center [.., 3]`` (the inverse of :func:`monocd.geometry.box_center`)."""
    return center + torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), dim=-1)


def smoke_targets(batch: dict[str, Tensor], *, dim_mean: Tensor) -> dict[str, Tensor]:
    """SMOKE's per-object targets ``[B, M, ...]`` from the shared Batch (pure, batched): ``depth`` (delta_z =
    ``(z - mu_z) / sigma_z``), ``offset_3d [B, M, 2]``, ``dims [B, M, 3]`` (``log(dims / class mean)``; the
    raw channel is ``logit(that + 0.5)``), ``ori [B, M, 2]`` (sin, cos of alpha) and ``corners [B, M, 8, 3]``
    (the ground-truth box), each meaningful where ``mask``."""
    mask = batch["mask"].bool()
    device = mask.device
    f = {k: batch[k].to(device=device, dtype=torch.float32) for k in ("depth", "offset_3d", "dims", "alpha",
                                                                      "location", "ry")}
    cls = batch["cls"].to(device=device, dtype=torch.long)
    safe_dims = torch.where(mask[..., None], f["dims"], class_means(cls, dim_mean).float())
    return {
        "depth": (f["depth"] - DEPTH_REF[0]) / DEPTH_REF[1], "offset_3d": f["offset_3d"],
        "dims": torch.log(safe_dims.clamp(min=1e-6) / class_means(cls, dim_mean).float()),
        "ori": torch.stack((torch.sin(f["alpha"]), torch.cos(f["alpha"])), dim=-1),
        "corners": box_corners(f["location"], f["dims"], f["ry"]),
    }


# ---------------------------------------------------------------------------------------------------------
# targets
# ---------------------------------------------------------------------------------------------------------
def smoke_radius(height: np.ndarray, width: np.ndarray, min_overlap: float = 0.7) -> np.ndarray:
    """The release's heatmap radius ``[N]`` (out px) of boxes ``height, width [N]``: the smallest of the roots
    ``(b1 - sqrt(b1^2 - 4 c1)) / 2``, ``(b2 - sqrt(b2^2 - 16 c2)) / 8`` and ``(b3 + sqrt(b3^2 - 4 a3 c3)) /
    (2 a3)`` of CornerNet's three overlap cases (CenterNet's rule, :func:`monocd.data.targets.gaussian_radius`,
    takes other roots and gives radii over three times larger)."""
    h, w, o = np.asarray(height, float), np.asarray(width, float), min_overlap
    b1, c1 = h + w, h * w * (1 - o) / (1 + o)
    r1 = (b1 - np.sqrt(np.maximum(b1 ** 2 - 4 * c1, 0))) / 2
    b2, c2 = 2 * (h + w), (1 - o) * w * h
    r2 = (b2 - np.sqrt(np.maximum(b2 ** 2 - 16 * c2, 0))) / 8
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + np.sqrt(np.maximum(b3 ** 2 - 4 * a3 * c3, 0))) / (2 * a3)
    return np.minimum(np.minimum(r1, r2), r3)


def smoke_encode_targets(objects: LabelArrays, P2, ground_plane, image_size: tuple[int, int], **target_kwargs
                         ) -> dict[str, np.ndarray]:
    """One image's targets: the shared Batch (:func:`monocd.data.targets.encode_targets`, same keywords) with
    SMOKE's heatmap: per object slot a Gaussian at ``center`` of radius :func:`smoke_radius` on the projected
    3D box's extent in out px, clipped to the output map (the release's rule). Objects beyond
    ``max_objects`` (no slot) get no peak here (KITTI frames stay under the configs' 40 after filters)."""
    out = _encode_targets(objects, P2, ground_plane, image_size, **target_kwargs)
    heat = np.zeros_like(out["heatmap"])  # [C, Ho, Wo]
    slots = np.nonzero(out["mask"])[0]
    if len(slots):
        canvas = target_kwargs.get("canvas", (1280, 384))
        dr = int(target_kwargs.get("down_ratio", 4))
        pad, (Wo, Ho) = canvas_layout(image_size, canvas, dr)
        calib = Calibration(torch.from_numpy(out["P2"]).double())
        corners = box_corners(*(torch.from_numpy(out[k][slots]).double() for k in ("location", "dims", "ry")))
        uv, _ = calib.project(corners)  # [n, 8, 2] img px
        box = (project_boxes_2d(uv).numpy() + np.tile(pad, 2)) / dr  # [n, 4] out px
        box[:, [0, 2]] = box[:, [0, 2]].clip(0, Wo - 1)
        box[:, [1, 3]] = box[:, [1, 3]].clip(0, Ho - 1)
        radius = np.maximum(0, smoke_radius(box[:, 3] - box[:, 1], box[:, 2] - box[:, 0]).astype(np.int64))
        for i, m in enumerate(slots):  # rasterising (data pipeline, numpy)
            cx, cy = (int(c) for c in out["center"][m])
            draw_gaussian(heat[out["cls"][m]], cx, cy, int(radius[i]), int(radius[i]))
    out["heatmap"] = heat
    return out


# ---------------------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------------------
def disentangled_corners(pred: dict[str, Tensor], gt: dict[str, Tensor], *, center: Tensor, pad: Tensor,
                         calib: Calibration, down_ratio: int, joint_location: bool = False) -> dict[str, Tensor]:
    """The boxes' 8 corners ``[B, M, 8, 3]`` rebuilt per group, that group predicted and the rest at ground
    truth: keys ``depth``, ``offset`` (or ``loc``, both predicted, with ``joint_location``), ``dim``, ``ori``.

    ``pred`` / ``gt`` hold ``depth [B, M]`` (m), ``offset [B, M, 2]`` (out px), ``dims [B, M, 3]``, ``alpha
    [B, M]``; ``gt`` also ``location [B, M, 3]`` (bottom centre) and ``ry [B, M]``; ``center [B, M, 2]``
    the integer peaks (out px), ``pad [B, 1, 2]``, ``calib`` broadcast to ``[B, M]``.
    """
    h_gt = gt["dims"][..., 0]

    def located(depth: Tensor, offset: Tensor) -> Tensor:  # corners of the box moved to a rebuilt centre
        c = smoke_center(center, offset, depth, pad=pad, calib=calib, down_ratio=down_ratio)
        return box_corners(bottom_from_center(c, h_gt), gt["dims"], gt["ry"])

    groups = {}
    if joint_location:
        groups["loc"] = located(pred["depth"], pred["offset"])
    else:
        groups["depth"] = located(pred["depth"], gt["offset"])
        groups["offset"] = located(gt["depth"], pred["offset"])
    groups["dim"] = box_corners(gt["location"], pred["dims"], gt["ry"])
    ry = ry_from_alpha(pred["alpha"], gt["location"][..., 0], gt["location"][..., 2])
    groups["ori"] = box_corners(gt["location"], gt["dims"], ry)
    return groups


# ---------------------------------------------------------------------------------------------------------
# host objects
# ---------------------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------------------
# the host
# ---------------------------------------------------------------------------------------------------------
class SMOKEHost(SMOKEHead, Host):
    """SMOKE heads + targets + loss terms + per-object readout behind the host contract
    (:mod:`monocd.models.hosts.base`, which owns the complementary terms and the decode pipeline).

    With ``complementary`` (a :class:`ComplementaryBranch` with ``num_depths=1`` and its own stems) the
    forward also returns ``depth_log_sigma [B, 1, Ho, Wo]`` (the direct depth's sigma, module docstring),
    ``horizon [B, 1, Ho, Wo]`` and ``comp_log_sigma [B, 1, Ho, Wo]`` (``num_depths=0``, the horizon-only
    control: ``horizon`` alone, no sigma heads).
    """

    name: ClassVar[str] = "smoke"
    num_comp_depths: ClassVar[int] = 1
    fuses_complementary_stems: ClassVar[bool] = False
    branch_names: ClassVar[tuple[str, ...]] = ("direct",)
    comp_branch_names: ClassVar[tuple[str, ...]] = ("comp_center",)
    loss_names: ClassVar[tuple[str, ...]] = LOSS_NAMES
    comp_only_terms: ClassVar[tuple[str, ...]] = ("direct_sigma_loss",)
    comp_dependent_outputs: ClassVar[tuple[str, ...]] = ("box2d",)  # the projected 3D box
    LossWeights: ClassVar[type] = SMOKELossWeights
    Options: ClassVar[type] = SMOKEOptions
    #: the complementary forms it defines (no vertical segments: Eq. 14 at the projected 3D centre only)
    comp_forms: ClassVar[tuple[str, ...]] = ("eq14",)
    keyword_defaults: ClassVar[dict] = {"score_threshold": 0.25}  # the release's DETECTIONS_THRESHOLD

    def __init__(
        self,
        *,
        in_channels: int = 64,
        num_classes: int = 1,
        head_conv: int = 256,
        complementary: ComplementaryBranch | None = None,
        options: SMOKEOptions | None = None,
    ) -> None:
        self.check_branch(complementary)
        self.options_of(options)  # joint_location is a loss option; checked here
        super().__init__(in_channels, num_classes, head_conv,
                         direct_sigma=complementary is not None and complementary.num_depths == 1)
        self.complementary = complementary

    def forward(self, features: Tensor, edge_indices: Tensor | None = None,
                edge_len: Tensor | None = None) -> dict[str, Tensor]:  # no edge fusion: the extras are unused
        return self.with_branch(super().forward(features), features)

    @property
    def heatmap_conv(self) -> nn.Conv2d:
        return self.outputs["heatmap"]

    encode_targets = staticmethod(smoke_encode_targets)

    # -- losses ---------------------------------------------------------------------------------------------------
    @classmethod
    def target_objects(cls, ctx: LossContext) -> TargetObjects:
        o = ctx.options
        z = decode_smoke_depth(ctx.read("depth")[..., 0])  # [B, M], unclamped (the corner loss sees it raw)
        off = ctx.read("offset_3d")  # [B, M, 2]
        dims = decode_smoke_dims(ctx.read("dims"), ctx.gt("cls", torch.long), o.dim_mean)  # [B, M, 3]
        log_sigma = None
        if "depth_log_sigma" in ctx.outputs:
            log_sigma = ctx.read("depth_log_sigma")[..., 0].clamp(*o.uncertainty_range)  # [B, M]
        z_dir = z.clamp(*o.depth_range)
        center_uv = out_to_img(ctx.gt("center") + off, ctx.pad[:, None, :], o.down_ratio)  # [B, M, 2] img px
        objects = center_objects(z_dir, torch.zeros_like(z_dir) if log_sigma is None else log_sigma, dims[..., 0],
                                 center_uv, ctx.calib)
        trunc = ctx.gt("trunc", torch.bool)
        return TargetObjects(
            objects=objects, ground_uv=keypoint_bottom_uv(ctx.batch, down_ratio=o.down_ratio, device=ctx.device),
            comp_valid=(ctx.mask & ~trunc)[..., None], comp_invalid=(ctx.mask & trunc)[..., None],
            extras={"z": z, "offset": off, "dims": dims, "log_sigma": log_sigma})

    @classmethod
    def own_losses(cls, ctx: LossContext, targets: TargetObjects, comp: ComplementaryTerms | None
                   ) -> dict[str, Tensor]:
        """The heatmap term, the disentangled corner groups (each ``sum |corners - corners*|`` over the objects'
        8 corners x 3 coordinates, divided by ``reg_divisor * M``, the release) and, with the complementary
        depths, ``direct_sigma_loss`` ``|z - z*| e^-u + u`` on the DETACHED direct depth."""
        o, w, x = ctx.options, cls.weights_of(ctx.options.host_weights), targets.extras
        mask, gt = ctx.mask, ctx.gt
        M = mask.shape[1]
        losses: dict[str, Tensor] = {}
        hm_sum, hm_pos = focal_loss(ctx.outputs["heatmap"], gt("heatmap"))
        losses["hm_loss"] = w.hm * hm_sum / ctx.norm(hm_pos)

        z, raw_ori = x["z"], ctx.read("ori")
        pred = {"depth": z, "offset": x["offset"], "dims": x["dims"], "alpha": decode_smoke_alpha(raw_ori)}
        # empty slots hold zeros: a unit box 10 m ahead keeps their (discarded) corners finite
        safe = {"depth": torch.where(mask, gt("depth"), torch.full_like(z, 10.0)), "offset": gt("offset_3d"),
                "dims": torch.where(mask[..., None], gt("dims"), torch.ones_like(x["dims"])), "alpha": gt("alpha"),
                "ry": gt("ry")}
        safe["location"] = torch.where(mask[..., None], gt("location"),
                                       torch.stack((torch.zeros_like(z), torch.zeros_like(z), safe["depth"]), -1))
        target = box_corners(safe["location"], safe["dims"], safe["ry"])  # [B, M, 8, 3]
        groups = disentangled_corners(pred, safe, center=gt("center"), pad=ctx.pad[:, None, :], calib=ctx.calib,
                                      down_ratio=o.down_ratio,
                                      joint_location=cls.options_of(o.host_options).joint_location)
        m_corner = mask[..., None, None].expand_as(target)
        for name, corners in groups.items():
            losses[f"{name}_loss"] = masked_sum((corners - target).abs(), m_corner) / (w.reg_divisor * M)
        if comp is not None:
            u = x["log_sigma"]
            losses["direct_sigma_loss"] = w.direct_sigma * masked_sum(
                (z.detach() - gt("depth")).abs() * torch.exp(-u) + u, mask) / ctx.norm(mask.sum())
        return losses

    # -- decode ---------------------------------------------------------------------------------------------------
    @classmethod
    def host_objects(cls, outputs: dict[str, Tensor], *, index: Tensor, classes: Tensor, pad: Tensor, P2: Tensor,
                     image_size: Tensor | None, options: DecodeOptions) -> HostObjects:
        """The contract record of the objects at ``index`` (``[B, N]``), from the predictions alone: the direct
        depth (clamped to ``depth_range``), the predicted height, the projected 3D-centre row and, as
        ``ground_uv``, the bottom-face centre at the direct depth (as the MonoDLE host); ``seg_valid
        [B, N, 1]``: the 3D centre projects inside the image."""
        o = options
        pix, peak, at = readout(outputs, index)  # [B, N], [B, N, 2] out px, key -> [B, N, ch]

        z = decode_smoke_depth(at("depth")[..., 0]).clamp(*o.depth_range)  # [B, N]
        log_sigma = at("depth_log_sigma")[..., 0] if "depth_log_sigma" in outputs else None
        h = decode_smoke_dims(at("dims"), classes, o.dim_mean)[..., 0]
        center_uv = out_to_img(peak + at("offset_3d"), pad.to(peak)[:, None, :], o.down_ratio)  # [B, N, 2] img px
        u = torch.zeros_like(z) if log_sigma is None else log_sigma  # SMOKE's sigma exists only with the branch
        return center_objects(z, u, h, center_uv, Calibration(P2.to(peak)[:, None]), image_size)

    @classmethod
    def peak_objects(cls, ctx: PeakContext) -> PeakObjects:
        o = ctx.options
        B, K = ctx.pix.shape
        objects = cls.host_objects(ctx.outputs, index=ctx.pix, classes=ctx.cls, pad=ctx.pad, P2=ctx.P2,
                                   image_size=ctx.image_size, options=o)
        assert objects.seg_valid is not None
        return PeakObjects(
            objects=objects, own_valid=torch.ones_like(objects.seg_valid),
            center_uv=out_to_img(ctx.peak + ctx.at("offset_3d"), ctx.pad[:, None, :], o.down_ratio),
            dims=decode_smoke_dims(ctx.at("dims"), ctx.cls, o.dim_mean), alpha=decode_smoke_alpha(ctx.at("ori")),
            keypoints=torch.zeros(B, K, 0, 2, device=ctx.peak.device, dtype=ctx.peak.dtype))  # box2d: projected

    @classmethod
    def confidence(cls, heat: Tensor, sigma: Tensor) -> Tensor:
        """SMOKE's score is the heatmap score (it has no confidence head)."""
        return heat


#: the keyword forms (tests, notebooks): ``joint_location`` and the other fields go to the typed options;
#: the decoder at the release's threshold 0.25 (:attr:`SMOKEHost.keyword_defaults`)
smoke_losses = SMOKEHost.losses_kw
decode_smoke = SMOKEHost.decode_kw
