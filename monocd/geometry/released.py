"""The released code's camera shortcuts (spec §6.3, §6.6, Appendix B step 8), for
``decode.released_semantics``: each is the exact formula of this package on a calibration that drops part
of ``P2``'s translation column, or, for the keypoint depth, with the release's denominator guard.

- ``y_glo`` (``decode_y3d_from_ground_plane``): ``n = (fv/fu)(U - cu)/(V - cv)``, ``m = fv/(V - cv)``,
  ``y = -d / (a n + c m + b)``: the ray through ``(U, V)`` of a camera at the origin, i.e. :func:`y_glo` with
  ``P2[:, 3] = 0`` (:func:`ground_calibration`).
- 3D centre (``project_image_to_rect``): ``x = (u - cu) z / fu - P2[0,3]/fu``, ``y = (v - cv) z / fv -
  P2[1,3]/fv``: :meth:`Calibration.unproject` with ``P2[2, 3] = 0`` (:func:`location_calibration`).
- keypoint depth: ``z = fu H / (relu(v_b - v_t) + 1e-3)`` (``4 relu(h_out) + 1e-3`` in output px), no
  ``- tz`` and ``fu`` for ``fy`` (:func:`keypoint_depth_released`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from monocd.geometry.boxes import DEPTH_GROUPS
from monocd.geometry.camera import Calibration

RELEASED_KEYPOINT_EPS = 1e-3


def ground_calibration(calib: Calibration) -> Calibration:
    """``calib`` with its translation column ``P2[:, 3]`` zeroed (the release's ``y_glo``)."""
    P = calib.P.clone()
    P[..., :, 3] = 0
    return Calibration(P)


def location_calibration(calib: Calibration) -> Calibration:
    """``calib`` with ``P2[2, 3]`` zeroed (the release's image -> camera unprojection)."""
    P = calib.P.clone()
    P[..., 2, 3] = 0
    return Calibration(P)


def keypoint_depth_released(v_bottom: Tensor, v_top: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """The release's keypoint depth ``fu H / (relu(v_b - v_t) + 1e-3)`` (rows in img px)."""
    return calib.fx * height / (torch.relu(v_bottom - v_top) + RELEASED_KEYPOINT_EPS)


def keypoint_depths_released(kp_v: Tensor, height: Tensor, calib: Calibration) -> Tensor:
    """The release's 3 keypoint depths ``[..., 3]`` (groups of :data:`DEPTH_GROUPS`, corner groups averaged)
    from the 10 keypoint rows ``kp_v [..., 10]`` (img px)."""
    groups = [torch.stack([keypoint_depth_released(kp_v[..., b], kp_v[..., t], height, calib) for b, t in pairs],
                          dim=-1).mean(-1) for pairs in DEPTH_GROUPS]
    return torch.stack(groups, dim=-1)
