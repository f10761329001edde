"""Loss terms shared by every host and by the complementary branch (pure tensor functions).

:func:`focal_loss` (CenterNet heatmaps), :func:`giou_loss_ltrb` (FCOS-style 2D boxes), :func:`masked_sum`
and :func:`uncertain_depth_loss` (the depth-with-uncertainty term of MonoFlex / MonoCD, spec §5). A host
composes its own objective from these; nothing here knows about a config or a host.
"""

from __future__ import annotations

import torch
from torch import Tensor

HEAT_CLAMP = 1e-4


def sigmoid_clamped(logits: Tensor) -> Tensor:
    """``sigmoid`` clamped to ``[1e-4, 1 - 1e-4]`` (the heatmaps' activation, spec §3.2)."""
    return torch.sigmoid(logits).clamp(HEAT_CLAMP, 1 - HEAT_CLAMP)


def masked_sum(values: Tensor, mask: Tensor) -> Tensor:
    """Sum of ``values`` where ``mask`` (same shape) is True; masked entries contribute exact zeros."""
    return torch.where(mask, values, torch.zeros_like(values)).sum()


def focal_loss(logits: Tensor, target: Tensor, *, alpha: float = 2.0, beta: float = 4.0) -> tuple[Tensor, Tensor]:
    """Penalty-reduced focal loss (CenterNet; spec §5.1), summed: ``(loss_sum, num_positives)``.

    Positives are the pixels where the target is 1. Computed in float32 even under autocast.
    """
    with torch.autocast(device_type=logits.device.type, enabled=False):
        p = sigmoid_clamped(logits.float())
        t = target.float()
        pos = t >= 1.0
        pos_term = (1 - p).pow(alpha) * torch.log(p)
        neg_term = (1 - t).pow(beta) * p.pow(alpha) * torch.log(1 - p)
        total = -(torch.where(pos, pos_term, torch.zeros_like(p)).sum()
                  + torch.where(pos, torch.zeros_like(p), neg_term).sum())
    return total, pos.sum()


def giou_loss_ltrb(pred: Tensor, target: Tensor) -> Tensor:
    """``1 - GIoU`` ``[...]`` of boxes given as FCOS distances (l, t, r, b) from one shared point (spec §5.2)."""
    pl, pt, pr, pb = pred.unbind(-1)
    tl, tt, tr, tb = target.unbind(-1)
    area_p = (pl + pr) * (pt + pb)
    area_t = (tl + tr) * (tt + tb)
    inter = (torch.minimum(pl, tl) + torch.minimum(pr, tr)) * (torch.minimum(pt, tt) + torch.minimum(pb, tb))
    union = area_p + area_t - inter
    iou = (inter + 1) / (union + 1)
    enclose = (torch.maximum(pl, tl) + torch.maximum(pr, tr)) * (torch.maximum(pt, tt) + torch.maximum(pb, tb))
    enclose = enclose + 1e-7
    return 1 - (iou - (enclose - union) / enclose)


def uncertain_depth_loss(
    z: Tensor,  # [.., G] predicted depths
    log_sigma: Tensor,  # [.., G] their (clamped) log sigmas
    z_gt: Tensor,  # [..] ground-truth depth
    *,
    valid: Tensor,  # [.., G] bool: object slot used and the group valid
    invalid: Tensor,  # [.., G] bool: object slot used and the group invalid
    n_valid: Tensor,
    n_invalid: Tensor,
    sum_invalid: bool = False,
) -> Tensor:
    """``|z - z*| e^-u + u`` averaged over the valid groups, plus ``|z - z*| e^-u`` (no depth gradient, no
    ``+u``: it only pushes the sigma up) over the invalid ones, averaged by ``n_invalid`` or, with
    ``sum_invalid`` (the released complementary-depth loss, spec bug 2), summed."""
    good = (z - z_gt[..., None]).abs() * torch.exp(-log_sigma) + log_sigma
    bad = (z.detach() - z_gt[..., None]).abs() * torch.exp(-log_sigma)
    bad_term = masked_sum(bad, invalid)
    return masked_sum(good, valid) / n_valid + (bad_term if sum_invalid else bad_term / n_invalid)


def decode_direct_depth(raw: Tensor, depth_range: tuple[float, float] = (0.1, 100.0)) -> Tensor:
    """Direct depth (MonoFlex, MonoDLE, MonoCon) ``1 / sigmoid(o) - 1`` (computed as its equal ``exp(-o)``, which does not round to 0
    for large ``o``), clamped to ``depth_range``."""
    return torch.exp(-raw).clamp(*depth_range)
