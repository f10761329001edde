"""MonoCD's complementary depth as a component any center-based host can carry (paper §3.3-3.4).

The branch has two parts:

- **Network**: :class:`ComplementaryBranch` (horizon heatmap head, profiles ``paper`` / ``released``,
  plus one log sigma per complementary depth). A host either fuses its 3x3 stems into its own (MonoFlex,
  ``own_stems=False``) or lets the branch compute them (``own_stems=True``).
- **Geometry and losses** on one typed record per object, :class:`HostObjects`, that the host fills from
  its own outputs (``Host.host_objects``): its depth estimates with log sigmas, its 3D height ``H`` and the
  image rows of the vertical segments the complementary forms use. From it this module computes the
  ground height ``y_glo`` (:func:`ground_height`, on the plane of :func:`ground_planes`), the
  complementary depths (:func:`complementary_depths_for`, paper Eq. 14 / "z_glo" / Eq. 15), their loss
  (:func:`compensated_depth_loss`), the horizon heatmap loss (:func:`horizon_hm_loss`) and the
  uncertainty-weighted merge with the host's depths (:func:`merge_depths`, paper Eq. 2).

Segments and groups: segment ``s`` has rows ``seg_v[..., s, :] = (v_bottom, v_top)`` (img px) of a
vertical edge of the 3D box; group ``g`` averages the depths of segments ``groups[g]``. MonoFlex: the
centre pair (keypoints 8/9) and the two corner-edge pairs -> 3 complementary depths. A host without
keypoints gives ``S = 1`` with ``bottom = top =`` its projected 3D-centre row: Eq. 14 at the box centre,
one complementary depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from monocd.geometry import (
    Calibration,
    complementary_depth,
    depth_ensemble,
    depth_from_height,
    flat_plane,
    horizon_to_plane,
    plane_to_horizon,
    y_glo,
)
from monocd.models.heads import ComplementaryBranch, PaperHorizonHead
from monocd.models.horizon_fit import fit_horizon
from monocd.models.terms import focal_loss, uncertain_depth_loss

__all__ = [
    "COMP_FORMS", "ComplementaryBranch", "bottom_center_uv", "center_objects", "HostObjects", "PLANE_SOURCES", "PaperHorizonHead", "Y_SOURCES",
    "clamp_depth", "complementary_depths_for", "compensated_depth_loss", "ground_height", "ground_planes",
    "grouped_depths", "horizon_hm_loss", "local_ground_height", "merge_depths", "keypoint_bottom_uv", "out_to_img", "training_y_glo",
]

#: Forms of the complementary depth (paper Table 4): Eq. 14 (segment midpoint row at ``y_glo - H/2``, the
#: model), "z_glo" (bottom row at ``y_glo``), Eq. 15 (top row at ``y_glo - H``).
COMP_FORMS: tuple[str, ...] = ("eq14", "z_glo", "eq15")
#: Where ``y`` comes from (paper Table 3): the plane of the predicted horizon ("gl."), the flat road at the
#: camera height ("fi."), a given plane, e.g. the ground truth ("gt."), or each object's own local estimate
#: (``local``, "lo.": the host's bottom centre unprojected at its own merged depth, no plane).
Y_SOURCES: tuple[str, ...] = ("horizon", "fixed", "plane", "local")
#: Plane sources among :data:`Y_SOURCES`.
PLANE_SOURCES: tuple[str, ...] = ("horizon", "fixed", "plane")


@dataclass(frozen=True)
class HostObjects:
    """What a host tells the complementary branch about its objects (batched over any leading ``[..]``).

    Attributes:
        depths: ``[.., D]`` the host's own depth estimates (m), in its branch order.
        log_sigmas: ``[.., D]`` their log sigmas (as the host's loss / decoder uses them).
        height: ``[..]`` predicted 3D height H (m).
        seg_v: ``[.., S, 2]`` image rows (img px) ``(bottom, top)`` of the S vertical segments.
        groups: which segments average into each of the ``G`` complementary depths.
        ground_uv: ``[.., 2]`` img px where ``y_glo`` is evaluated (the bottom centre).
        seg_valid: optional ``[.., G]`` bool, per-group validity (used when the host masks invalid groups).
        depth_valid: optional ``[.., D]`` bool, which host depths may take part in the merge.
    """

    depths: Tensor
    log_sigmas: Tensor
    height: Tensor
    seg_v: Tensor
    groups: tuple[tuple[int, ...], ...]
    ground_uv: Tensor
    seg_valid: Tensor | None = None
    depth_valid: Tensor | None = None

    @property
    def num_comp(self) -> int:
        """``G``, the number of complementary depths."""
        return len(self.groups)


def out_to_img(points: Tensor, pad: Tensor, down_ratio: int) -> Tensor:
    """Output-map px -> original-image px: ``p * down_ratio - pad`` (``pad`` broadcast to ``points``; pass
    ``pad[..., 1:2]`` for rows only)."""
    return points * down_ratio - pad


def clamp_depth(z: Tensor, depth_range: tuple[float, float]) -> Tensor:
    """Clamp to ``depth_range``; NaN / inf (degenerate rows) go to the far end / the matching end."""
    lo, hi = depth_range
    return torch.nan_to_num(z, nan=hi, posinf=hi, neginf=lo).clamp(lo, hi)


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
    released: bool = False,
) -> tuple[Tensor | None, Tensor | None]:
    """``(horizon_line [B, 2], ground_plane [B, 4])`` per image, or ``(None, None)`` when unavailable.

    ``y_source``: ``horizon`` fits the predicted horizon heatmap ``outputs['horizon']`` (no gradient;
    ``released``: the release's fit, :func:`monocd.models.horizon_fit.fit_horizon`); ``fixed`` is the flat
    road ``y = camera_height``; ``plane`` uses the given ``plane [B, 4]``; ``local`` has no plane.
    """
    if y_source not in Y_SOURCES:
        raise ValueError(f"y_source must be one of {Y_SOURCES}, got {y_source!r}")
    B = pad.shape[0]
    if y_source == "local":
        return None, None
    if y_source == "horizon":
        if "horizon" not in outputs:
            return None, None
        k, b_h = fit_horizon(outputs["horizon"], pad=pad, image_size=image_size, down_ratio=down_ratio,
                             method=horizon_fit, seed=ransac_seed, released=released)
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


def ground_height(
    plane: Tensor,  # [B, 4]
    calib: Calibration,  # batch shape [B, 1]
    ground_uv: Tensor,  # [B, N, 2] img px
    y_range: tuple[float, float] = (-2.14, 4.09),
) -> Tensor:  # [B, N]
    """``y_glo`` (paper Eq. 12) of each object at ``ground_uv`` on its image's plane, clamped to ``y_range``
    (NaN / inf from rays parallel to the plane go to the far end)."""
    y = y_glo(plane[:, None, :], calib, ground_uv[..., 0], ground_uv[..., 1])
    return torch.nan_to_num(y, nan=y_range[1], posinf=y_range[1], neginf=y_range[0]).clamp(*y_range)


def local_ground_height(
    objects: HostObjects,
    calib: Calibration,  # batch shape broadcasting to [..]
    y_range: tuple[float, float] = (-2.14, 4.09),
) -> Tensor:  # [..]
    """The "lo." ``y`` of paper Table 3: the camera-frame y of the host's bottom centre ``ground_uv``
    unprojected at the host's own uncertainty-merged depth (:func:`merge_depths` of its D branches), no
    gradient, clamped to ``y_range``."""
    with torch.no_grad():
        z = merge_depths(objects.depths, objects.log_sigmas, valid=objects.depth_valid)[0]
        y = calib.unproject(objects.ground_uv[..., 0], objects.ground_uv[..., 1], z)[..., 1]
        return torch.nan_to_num(y, nan=y_range[1], posinf=y_range[1], neginf=y_range[0]).clamp(*y_range)


def _segment_depth(v_b: Tensor, v_t: Tensor, height: Tensor, y_ground: Tensor, calib: Calibration,
                   form: str) -> Tensor:
    if form == "eq14":
        return complementary_depth(v_b, v_t, height, y_ground, calib)
    if form == "z_glo":
        return depth_from_height(y_ground, v_b, calib)
    return depth_from_height(y_ground - height, v_t, calib)


def grouped_depths(
    seg_v: Tensor,  # [.., S, 2] (bottom, top) img px
    height: Tensor,  # [..]
    groups: tuple[tuple[int, ...], ...],
    y_ground: Tensor,  # [..]
    calib: Calibration,
    form: str = "eq14",
) -> Tensor:  # [.., G], unclamped
    """The complementary depth of every segment in ``form``, averaged within each group (unclamped)."""
    if form not in COMP_FORMS:
        raise ValueError(f"comp_form must be one of {COMP_FORMS}, got {form!r}")
    out = []
    for members in groups:
        zs = [_segment_depth(seg_v[..., s, 0], seg_v[..., s, 1], height, y_ground, calib, form) for s in members]
        out.append(torch.stack(zs, dim=-1).mean(-1))
    return torch.stack(out, dim=-1)


def complementary_depths_for(
    objects: HostObjects,
    y_ground: Tensor,  # [..]
    calib: Calibration,  # batch shape broadcasting to [..]
    form: str = "eq14",
    depth_range: tuple[float, float] | None = (0.1, 100.0),
    *,
    detach_inputs: bool = False,
) -> Tensor:  # [.., G]
    """The ``G`` complementary depths of the host's objects, each clamped to ``depth_range`` (``None``:
    unclamped). ``detach_inputs`` stops their gradient into ``seg_v`` and ``height`` (only the sigmas
    then learn from them; the ``model.comp_gradient=false`` ablation)."""
    seg_v, height = objects.seg_v, objects.height
    if detach_inputs:
        seg_v, height = seg_v.detach(), height.detach()
    z = grouped_depths(seg_v, height, objects.groups, y_ground, calib, form)
    return z if depth_range is None else clamp_depth(z, depth_range)


def merge_depths(
    host_depths: Tensor,  # [.., D]
    host_log_sigmas: Tensor,  # [.., D]
    comp_depths: Tensor | None = None,  # [.., G]
    comp_log_sigmas: Tensor | None = None,  # [.., G]
    valid: Tensor | None = None,  # [.., D + G] bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Uncertainty-weighted merge (paper Eq. 2) of the host's depths and the complementary ones.

    Returns ``(z [..], sigma [..], depths [.., n], sigmas [.., n])`` with the branches in the order
    host first, complementary last (``n = D + G``, or ``D`` without complementary depths).
    """
    depths, log_sigmas = [host_depths], [host_log_sigmas]
    if comp_depths is not None:
        if comp_log_sigmas is None:
            raise ValueError("merge_depths: comp_depths need comp_log_sigmas")
        depths.append(comp_depths)
        log_sigmas.append(comp_log_sigmas)
    z_all = torch.cat(depths, dim=-1)
    sig_all = torch.exp(torch.cat(log_sigmas, dim=-1))
    z, sigma = depth_ensemble(z_all, sig_all, valid)
    return z, sigma, z_all, sig_all


def compensated_depth_loss(
    comp_depths: Tensor,  # [B, M, G]
    comp_log_sigmas: Tensor,  # [B, M, G], clamped
    depth_gt: Tensor,  # [B, M]
    *,
    group_valid: Tensor,  # [B, M, G] bool (object slot used and group valid)
    group_invalid: Tensor,  # [B, M, G] bool (object slot used and group invalid)
    n_valid: Tensor,
    n_invalid: Tensor,
    weight: float,
    sum_invalid: bool = False,
) -> Tensor:
    """MonoCD's ``compensated_depth_loss``: the uncertainty-aware depth loss of the complementary depths
    (:func:`monocd.models.terms.uncertain_depth_loss`), weighted. ``sum_invalid`` is the release's sum
    (not mean) over the invalid groups (spec bug 2)."""
    return weight * uncertain_depth_loss(comp_depths, comp_log_sigmas, depth_gt, valid=group_valid,
                                         invalid=group_invalid, n_valid=n_valid, n_invalid=n_invalid,
                                         sum_invalid=sum_invalid)


def horizon_hm_loss(horizon_logits: Tensor, target: Tensor, *, weight: float, norm) -> Tensor:
    """``horizon_hm_loss``: focal loss of the horizon heatmap ``[B, 1, Ho, Wo]`` normalised by
    ``norm(num_positives)`` (the host's count normaliser, DDP-aware), weighted."""
    total, pos = focal_loss(horizon_logits, target)
    return weight * total / norm(pos)


def bottom_center_uv(center_uv: Tensor, depth: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """The bottom-face centre ``[.., 2]`` img px of boxes whose 3D centre projects to ``center_uv [.., 2]`` at
    camera depth ``depth [..]``: unprojected there (full ``P2``), moved down by ``height / 2``, projected."""
    centre = calib.unproject(center_uv[..., 0], center_uv[..., 1], depth)  # [.., 3]
    down = torch.stack((torch.zeros_like(height), height / 2, torch.zeros_like(height)), dim=-1)
    return calib.project(centre + down)[0]


def center_objects(
    depth: Tensor,  # [..] the host's direct depth (m)
    log_sigma: Tensor,  # [..] its log sigma (on the Laplace scale of the complementary sigmas)
    height: Tensor,  # [..] predicted 3D height H (m)
    center_uv: Tensor,  # [.., 2] img px of the projected 3D box centre
    calib: Calibration,  # batch shape broadcasting to [..]
    image_size: Tensor | None = None,  # [B, 2] (W, H), with [..] = [B, N]
) -> HostObjects:
    """The :class:`HostObjects` of a host without keypoints: D = 1 (its direct depth), S = 1 segment with
    bottom = top = the projected 3D-centre row (Eq. 14 at the box centre), G = 1; ``y_glo`` at the bottom-face
    centre at the direct depth (:func:`bottom_center_uv`: a depth error moves it only along the object's
    vertical); ``seg_valid [.., 1]`` (with ``image_size``): the 3D centre projects inside the image."""
    seg_valid = None
    if image_size is not None:
        lim = (image_size.to(center_uv) - 1)[:, None, :]  # [B, 1, 2]
        seg_valid = ((center_uv >= 0) & (center_uv <= lim)).all(-1, keepdim=True)  # [B, N, 1]
    v = center_uv[..., 1]
    return HostObjects(depths=depth[..., None], log_sigmas=log_sigma[..., None], height=height,
                       seg_v=torch.stack((v, v), dim=-1)[..., None, :], groups=((0,),),
                       ground_uv=bottom_center_uv(center_uv, depth, height, calib), seg_valid=seg_valid)


def keypoint_bottom_uv(batch: dict[str, Tensor], *, down_ratio: int = 4, doubled_center: bool = False,
                       device: torch.device | None = None) -> Tensor:
    """``[B, M, 2]`` img px: the ground-truth bottom-centre keypoint ``center + keypoints[8]`` of every slot.
    ``doubled_center`` reproduces the release (spec §5.8 / §9.2 bug 1): the pixel
    ``(2 center + keypoints[8]) * down_ratio - pad``, the centre added twice."""
    pad = batch["pad"].to(device=device, dtype=torch.float32)
    center = batch["center"].to(device=device, dtype=torch.float32)
    kp8 = batch["keypoints"].to(device=device, dtype=torch.float32)[..., 8, :]
    if doubled_center:
        kp8 = kp8 + center  # the release passes absolute keypoints and adds the centre again
    return out_to_img(center + kp8, pad[:, None, :], down_ratio)


def training_y_glo(
    outputs: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    camera_height: float = 1.65,
    down_ratio: int = 4,
    y_range: tuple[float, float] = (-2.14, 4.09),
    y_source: str = "horizon",
    horizon_fit: str = "ls",
    doubled_center: bool = False,
    bottom_uv: Tensor | None = None,
) -> Tensor:
    """The training-time ground height ``y_glo [B, M]`` (no gradient; DESIGN §3): the one path every host's
    loss uses (through the host base class).

    Evaluated once at each object's ground-truth bottom centre, on the plane of its own image: fitted to the
    current predicted horizon heatmap (``y_source='horizon'``), the flat road (``fixed``) or
    ``batch['ground_plane']`` (``plane``); clamped to ``y_range``. The bottom centre is ``bottom_uv [B, M, 2]``
    (img px) when the host gives it, else the keypoint ``center + keypoints[8]``
    (:func:`keypoint_bottom_uv`, with the release's ``doubled_center``).
    """
    device = outputs["heatmap"].device
    P2 = batch["P2"].to(device=device, dtype=torch.float32)
    pad = batch["pad"].to(device=device, dtype=torch.float32)
    with torch.no_grad():
        _, plane = ground_planes(
            outputs, Calibration(P2), pad=pad, image_size=batch["image_size"].to(device), down_ratio=down_ratio,
            camera_height=camera_height, y_source=y_source, plane=batch.get("ground_plane"),
            horizon_fit=horizon_fit)
        if plane is None:
            raise ValueError("complementary losses need outputs['horizon'] (or y_source 'fixed' / 'plane')")
        if bottom_uv is not None:
            bottom = bottom_uv.to(device=device, dtype=torch.float32)
        else:
            bottom = keypoint_bottom_uv(batch, down_ratio=down_ratio, doubled_center=doubled_center, device=device)
        return ground_height(plane, Calibration(P2[:, None]), bottom, y_range)
