"""Ground plane, horizon line and the depths MonoCD derives from them (paper Eqs. 2, 10-15).

A ground plane is ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, unit normal, ``b < 0`` (the normal
points up in the y-down camera frame) and ``d`` = camera height above the ground. A horizon line is
``v = k u + b_h`` in original-image pixels: the vanishing line of the ground plane.

The depth formulas all invert the projection ``v = (fy y + cy z + ty) / (z + tz)`` of the full ``P2``
(:func:`depth_from_height`), so that exactly projected boxes give back their exact depth; the paper's forms
(Eqs. 13-15) are these with ``ty = tz = 0``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from monocd.geometry.boxes import DEPTH_GROUPS
from monocd.geometry.camera import Calibration

#: KITTI's camera height above the road, metres (the paper's 1.65 in Eq. 11).
KITTI_CAMERA_HEIGHT = 1.65


def plane_from_pitch_roll(pitch: Tensor, roll: Tensor, height: Tensor) -> Tensor:
    """Road planes ``[..., 4]`` tilted by ``pitch`` (about the camera x axis) and ``roll`` (about z), radians,
    at ``height`` metres below the camera: ``(sin r, -cos r cos p, cos r sin p, height)`` (unit normal,
    ``b < 0``). A positive pitch makes the road drop away from the camera (``y`` grows with ``z``).
    Inverse of :func:`plane_pitch_roll`."""
    return torch.stack((torch.sin(roll), -torch.cos(roll) * torch.cos(pitch), torch.cos(roll) * torch.sin(pitch),
                        height), dim=-1)


def plane_pitch_roll(plane: Tensor) -> tuple[Tensor, Tensor]:
    """``(pitch [...], roll [...])`` in radians of unit road planes ``[..., 4]`` (:func:`plane_from_pitch_roll`):
    ``roll = asin(a)``, ``pitch = atan2(c, -b)``."""
    return torch.atan2(plane[..., 2], -plane[..., 1]), torch.asin(plane[..., 0].clamp(-1.0, 1.0))


def plane_to_horizon(plane: Tensor, calib: Calibration) -> tuple[Tensor, Tensor]:
    """Horizon ``(k [...], b_h [...])`` of ground planes ``[..., 4]`` (spec §4.1, inverse of Eq. 11).

    Directions ``d`` in the plane satisfy ``a dx + b dy + c dz = 0``; they project to
    ``u = fx dx/dz + cx``, ``v = fy dy/dz + cy`` (the translation column vanishes at infinity), giving
    ``k = a fy / (fx F)`` and ``b_h = c fy / F + cy - k cx`` with ``F = -b``.
    """
    a, b, c = plane[..., 0], plane[..., 1], plane[..., 2]
    F = -b
    k = a * calib.fy / (calib.fx * F)
    b_h = c * calib.fy / F + calib.cy - k * calib.cx
    return k, b_h


def horizon_to_plane(
    k: Tensor, b_h: Tensor, calib: Calibration, camera_height: float | Tensor = KITTI_CAMERA_HEIGHT
) -> Tensor:
    """Ground plane ``[..., 4]`` of a horizon line (paper Eq. 11, spec §6.2).

    ``m = k fx / fy``, ``n = (k cx + b_h - cy) / fy``, ``F = (1 + m^2 + n^2)^(-1/2)``,
    plane ``= (m F, -F, n F, camera_height)``.
    """
    m = k * calib.fx / calib.fy
    n = (k * calib.cx + b_h - calib.cy) / calib.fy
    F = torch.rsqrt(1 + m * m + n * n)
    d = torch.as_tensor(camera_height, dtype=F.dtype, device=F.device).expand_as(F)
    return torch.stack((m * F, -F, n * F, d), dim=-1)


def flat_plane(camera_height: float = KITTI_CAMERA_HEIGHT, dtype=torch.float64, device=None) -> Tensor:
    """The plane ``y = camera_height`` (camera looking parallel to a flat road)."""
    return torch.tensor([0.0, -1.0, 0.0, camera_height], dtype=dtype, device=device)


def ground_point(plane: Tensor, calib: Calibration, u: Tensor, v: Tensor) -> Tensor:
    """Where the camera ray through pixel ``(u, v)`` meets the plane: ``[..., 3]`` (spec §6.3, Eq. 12).

    Exact for the full ``P2``. Rays parallel to the plane (a pixel on the horizon) give inf / nan; rays
    meeting the plane behind the camera give a negative z. Callers clamp.
    """
    origin, direction = calib.ray(u, v)  # [..., 3] each
    normal, d = plane[..., :3], plane[..., 3]
    t = -((normal * origin).sum(-1) + d) / (normal * direction).sum(-1)
    return origin + t[..., None] * direction


def plane_y(plane: Tensor, x: Tensor, z: Tensor) -> Tensor:
    """Height ``y [...]`` of the plane ``[..., 4]`` above the ground position ``(x, z)``: the point
    ``(x, y, z)`` lies on it. Solves ``a x + b y + c z + d = 0`` for y (``b < 0``, so never degenerate for
    the road planes we use); used to stand objects on a tilted road."""
    return -(plane[..., 0] * x + plane[..., 2] * z + plane[..., 3]) / plane[..., 1]


def y_glo(plane: Tensor, calib: Calibration, u: Tensor, v: Tensor) -> Tensor:
    """Ground height ``y_glo [...]`` at the bottom-centre pixel ``(u_b, v_b)`` (paper Eq. 12)."""
    return ground_point(plane, calib, u, v)[..., 1]


def depth_from_height(y: Tensor, v: Tensor, calib: Calibration) -> Tensor:
    """Camera depth z of a point at height ``y`` that projects to image row ``v`` (paper Eq. 10).

    Inverts ``v = (fy y + cy z + ty) / (z + tz)``: ``z = (fy y + ty - v tz) / (v - cy)``. No guard on the
    denominator (rows at the principal point); callers clamp to their depth range.
    """
    return (calib.fy * y + calib.ty - v * calib.tz) / (v - calib.cy)


def keypoint_depth(v_bottom: Tensor, v_top: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """Depth from the pixel height of a vertical segment of 3D height ``height`` (paper Eq. 13).

    Both ends share z, so ``v_b - v_t = fy H / (z + tz)`` and ``z = fy H / (v_b - v_t) - tz``.
    """
    return calib.fy * height / (v_bottom - v_top) - calib.tz


def complementary_depth(v_bottom: Tensor, v_top: Tensor, height: Tensor, y_ground: Tensor,
                        calib: Calibration) -> Tensor:
    """MonoCD's complementary depth (paper Eq. 14, spec §6.4).

    The segment's midpoint row ``(v_b + v_t) / 2`` is the projection of the box centre at height
    ``y_glo - H/2``: ``z = (fy (y_glo - H/2) + ty - v_m tz) / (v_m - cy)``.
    """
    return depth_from_height(y_ground - height / 2, (v_bottom + v_top) / 2, calib)


def _group_depths(kp_v: Tensor, fn) -> Tensor:
    groups = []
    for pairs in DEPTH_GROUPS:
        groups.append(torch.stack([fn(kp_v[..., b], kp_v[..., t]) for b, t in pairs], dim=-1).mean(-1))
    return torch.stack(groups, dim=-1)


def keypoint_depths(kp_v: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """The 3 keypoint depths ``[..., 3]`` (centre, corners 0/2, corners 1/3; spec §2.3) from the image rows
    ``kp_v [..., 10]`` of the 10 keypoints, the 3D heights ``[...]`` and ``calib`` (batch shape ``[...]``).
    The corner groups average their two edges' depths."""
    return _group_depths(kp_v, lambda vb, vt: keypoint_depth(vb, vt, height, calib))


def complementary_depths(kp_v: Tensor, height: Tensor, y_ground: Tensor, calib: Calibration) -> Tensor:
    """The 3 complementary depths ``[..., 3]``, grouped as :func:`keypoint_depths`, all from one
    ``y_glo [...]`` (taken at the bottom centre)."""
    return _group_depths(kp_v, lambda vb, vt: complementary_depth(vb, vt, height, y_ground, calib))


def depth_ensemble(depths: Tensor, sigmas: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Uncertainty-weighted depth (paper Eq. 2, spec §6.5): ``w_i = (1/sigma_i) / sum_j (1/sigma_j)``.

    Args:
        depths: ``[..., n]``; sigmas: ``[..., n]`` positive (``exp`` of the predicted log-sigma).
        mask: optional ``[..., n]`` bool, branches to use; a row with no branch falls back to all of them.
    Returns:
        ``(z [...], sigma [...])`` with ``sigma = sum_i w_i sigma_i`` (the harmonic mean of the used sigmas).
    """
    inv = sigmas.reciprocal()
    if mask is not None:
        use = mask & mask.any(dim=-1, keepdim=True) | ~mask.any(dim=-1, keepdim=True)
        inv = torch.where(use, inv, torch.zeros_like(inv))
    w = inv / inv.sum(dim=-1, keepdim=True)
    return (w * depths).sum(-1), (w * sigmas).sum(-1)
