"""Horizon line from the predicted horizon heatmap, fitted batched on the device (spec §6.2, DESIGN §3).

The released code takes, for every unpadded column of the output map, the row of the heatmap maximum,
then fits a line with ``cv2.fitLine`` (orthogonal least squares) on the CPU, one image at a time. Here the
same fit is a closed form over the whole batch: the line through the centroid along the principal axis of
the 2x2 covariance of the column maxima (total least squares). ``ransac`` first finds the line with the
most inliers among many random point pairs (drawn with a seeded generator, so runs repeat), then refits
total least squares on those inliers; it ignores columns whose maximum sits on clutter far from the line.

Coordinates: the fit runs in output-map pixels (``v_out = k u_out + b_out``); :func:`fit_horizon`
returns the line in original-image pixels, ``v = k u + b_h`` with ``b_h = down b_out + k pad_x - pad_y``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from monocd.models.terms import sigmoid_clamped

HORIZON_FIT_METHODS: tuple[str, ...] = ("ls", "ransac")


def valid_columns(pad: Tensor, image_size: Tensor, width_out: int, down_ratio: int) -> Tensor:
    """Mask ``[B, Wo]`` of the output-map columns that lie on the real image (spec §1.4).

    Columns ``ceil(pad_x / r) .. (pad_x + W - 1) // r`` inclusive; ``pad [B, 2]``, ``image_size [B, 2]``
    (W, H) in image pixels.
    """
    pad_x = pad[:, 0].to(torch.long)
    x_min = torch.div(pad_x + down_ratio - 1, down_ratio, rounding_mode="floor")  # ceil
    x_max = torch.div(pad_x + image_size[:, 0].to(torch.long) - 1, down_ratio, rounding_mode="floor")
    cols = torch.arange(width_out, device=pad.device)
    return (cols[None, :] >= x_min[:, None]) & (cols[None, :] <= x_max[:, None])  # [B, Wo]


def released_columns(pad: Tensor, width_out: int, down_ratio: int) -> Tensor:
    """The release's fit columns ``[B, Wo]``: ``ceil(pad_x / r) <= u < Wo - ceil(pad_x / r)`` (spec §6.2; it
    drops the last column on the image when the padding is odd in output px)."""
    pad_x = pad[:, 0].to(torch.long)
    x_min = torch.div(pad_x + down_ratio - 1, down_ratio, rounding_mode="floor")  # ceil
    cols = torch.arange(width_out, device=pad.device)
    return (cols[None, :] >= x_min[:, None]) & (cols[None, :] < width_out - x_min[:, None])  # [B, Wo]


def column_maxima(horizon: Tensor, column_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Row of the maximum of every column: ``(u [B, Wo], v [B, Wo], weight [B, Wo])`` in output px.

    ``horizon [B, 1, Ho, Wo]`` may be logits or probabilities (argmax is the same; logits avoid the ties
    that the probability clamp creates). ``weight`` is the float column mask.
    """
    B, _, _, Wo = horizon.shape
    v = horizon[:, 0].argmax(dim=1).to(torch.float32)  # [B, Wo]
    u = torch.arange(Wo, device=horizon.device, dtype=torch.float32).expand(B, Wo)
    return u, v, column_mask.to(torch.float32)


def fit_line_tls(u: Tensor, v: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted total-least-squares line ``v = k u + b`` through the points ``[B, N]`` (each row one fit).

    The direction is the principal eigenvector of the weighted 2x2 covariance, angle
    ``theta = atan2(2 s_uv, s_uu - s_vv) / 2``. A row with fewer than two distinct points gives a
    horizontal line through their mean; a vertical fit gives a very large but finite slope.
    """
    w_sum = weight.sum(dim=1).clamp(min=1e-12)  # [B]
    mu_u = (weight * u).sum(dim=1) / w_sum
    mu_v = (weight * v).sum(dim=1) / w_sum
    du, dv = u - mu_u[:, None], v - mu_v[:, None]
    s_uu = (weight * du * du).sum(dim=1)
    s_vv = (weight * dv * dv).sum(dim=1)
    s_uv = (weight * du * dv).sum(dim=1)
    theta = 0.5 * torch.atan2(2 * s_uv, s_uu - s_vv)  # [B], in (-pi/2, pi/2]
    k = torch.tan(theta).clamp(-1e6, 1e6)
    return k, mu_v - k * mu_u


def fit_line_ransac(
    u: Tensor,
    v: Tensor,
    weight: Tensor,
    *,
    num_hypotheses: int = 256,
    inlier_threshold: float = 1.0,
    seed: int = 0,
) -> tuple[Tensor, Tensor]:
    """Batched RANSAC line fit, then total least squares on the inliers of the best hypothesis.

    Each hypothesis is the line through two points drawn uniformly among the row's valid points; its
    score is the number of valid points within ``inlier_threshold`` (orthogonal distance, output px).
    Draws use a ``torch.Generator`` seeded with ``seed`` on the points' device, so results repeat.
    """
    B, N = u.shape
    device = u.device
    valid = weight > 0  # [B, N]
    n_valid = valid.sum(dim=1)  # [B]
    # index of the j-th valid point of each row: valid points first, in column order
    order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices  # [B, N]
    gen = torch.Generator(device=device)
    gen.manual_seed(seed)
    draws = torch.rand((B, num_hypotheses, 2), generator=gen, device=device)
    j = (draws * n_valid.clamp(min=1)[:, None, None]).floor().to(torch.long)
    j = j.clamp(max=N - 1)
    idx = torch.gather(order, 1, j.reshape(B, -1)).reshape(B, num_hypotheses, 2)  # [B, S, 2]
    pu = torch.gather(u, 1, idx.reshape(B, -1)).reshape(B, num_hypotheses, 2)
    pv = torch.gather(v, 1, idx.reshape(B, -1)).reshape(B, num_hypotheses, 2)
    du, dv = pu[..., 1] - pu[..., 0], pv[..., 1] - pv[..., 0]  # [B, S]
    norm = torch.sqrt(du * du + dv * dv)
    ok = norm > 0
    norm = torch.where(ok, norm, torch.ones_like(norm))
    # orthogonal distance of every point to every hypothesis line, |dv (u - u0) - du (v - v0)| / norm, as one
    # batched product of the line coefficients [B, S, 3] with the homogeneous points [B, 3, N]
    coef = torch.stack((dv, -du, du * pv[..., 0] - dv * pu[..., 0]), dim=-1) / norm[..., None]
    points = torch.stack((u, v, torch.ones_like(u)), dim=1)  # [B, 3, N]
    dist = torch.bmm(coef, points).abs()  # [B, S, N]
    inlier = (dist <= inlier_threshold) & valid[:, None, :]
    score = torch.where(ok, inlier.sum(dim=2), torch.full_like(n_valid[:, None].expand(B, num_hypotheses), -1))
    best = score.argmax(dim=1)  # [B]
    best_inlier = inlier[torch.arange(B, device=device), best]  # [B, N]
    # rows with no usable hypothesis (all points identical) fall back to the plain fit
    use = best_inlier & (score.amax(dim=1) > 0)[:, None]
    w = torch.where(use, weight, torch.zeros_like(weight))
    w = torch.where(use.any(dim=1, keepdim=True), w, weight)
    return fit_line_tls(u, v, w)


def fit_horizon(
    horizon: Tensor,
    *,
    pad: Tensor,
    image_size: Tensor,
    down_ratio: int = 4,
    method: str = "ls",
    ransac_hypotheses: int = 256,
    ransac_threshold: float = 1.0,
    seed: int = 0,
    released: bool = False,
) -> tuple[Tensor, Tensor]:
    """Horizon ``(k [B], b_h [B])`` in image pixels from the heatmap ``horizon [B, 1, Ho, Wo]``.

    ``released``: as the release (spec §6.2): the maxima of the clamped probabilities (saturated columns
    tie and the first row wins; ``torch.argmax`` returns the first maximum) over the columns of
    :func:`released_columns`.

    Only the columns on the real image are used (the padded border would add rows of arbitrary argmax);
    all rows are searched (the horizon may lie above the image). ``method`` is ``ls`` or ``ransac``.
    Runs without gradient: the horizon reaches the detector only through this argmax and fit.
    """
    if method not in HORIZON_FIT_METHODS:
        raise ValueError(f"horizon fit method must be one of {HORIZON_FIT_METHODS}, got {method!r}")
    with torch.no_grad():
        if released:
            mask = released_columns(pad, horizon.shape[-1], down_ratio)
            heat = sigmoid_clamped(horizon.detach().float())
        else:
            mask = valid_columns(pad, image_size, horizon.shape[-1], down_ratio)
            heat = horizon.detach()
        u, v, w = column_maxima(heat, mask)
        if method == "ls":
            k, b_out = fit_line_tls(u, v, w)
        else:
            k, b_out = fit_line_ransac(u, v, w, num_hypotheses=ransac_hypotheses,
                                       inlier_threshold=ransac_threshold, seed=seed)
        pad_f = pad.to(torch.float32)
        b_h = down_ratio * b_out + k * pad_f[:, 0] - pad_f[:, 1]
    return k, b_h
