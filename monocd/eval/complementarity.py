"""Complementarity metrics of the paper (Sec. 3.2 and 4.3, supplementary tables), on plain arrays.

The functions take per-object arrays (numpy, lists, or CPU/GPU torch tensors, which are copied to the host)
of predicted and ground-truth values for a set of objects that the caller has already matched (e.g. the
ground-truth target centres of a validation split, spec §8); they do no matching themselves. Depths are
in metres.

* **MAE** per depth branch; **y_glo MAE**.
* **ESOP** (error sign opposite proportion) of two branches: the share, in %, of objects whose errors
  ``z_a - z*`` and ``z_b - z*`` have strictly opposite signs (an exact prediction has no sign and never
  counts as opposite).
* **CS** (complementarity score) = ESOP [%] / MAE [m] of the complementary branch (paper Eq. CS; Table 3:
  38.19 / 3.09 = 12.36).
* Depth MAE by ground-truth distance (0-20, 20-40, 40+ m: supplementary cross-dataset table) and the
  robustness table binned by the absolute y_glo error (0-0.1, ..., 0.4+ m, with sample shares:
  supplementary last table).
* The flip of Sec. 3.2: reflect a branch about the ground truth, ``z' = z* - (z - z*)``, for a chosen,
  seeded fraction of the objects. It keeps every absolute error and flips the error sign.

An empty object set gives ``nan`` for means and shares (there is nothing to average), never an exception.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

DISTANCE_BINS: tuple[float, ...] = (0.0, 20.0, 40.0, math.inf)
Y_ERROR_BINS: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, math.inf)


def _np(x) -> np.ndarray:
    """float64 numpy copy of an array-like (torch tensors are detached and moved to the host)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _mean(x: np.ndarray, axis: int = 0):
    if x.shape[axis] == 0:
        shape = x.shape[:axis] + x.shape[axis + 1:]
        return float("nan") if not shape else np.full(shape, np.nan)
    m = x.mean(axis=axis)
    return float(m) if np.ndim(m) == 0 else m


def _bin_label(lo: float, hi: float) -> str:
    return f"{lo:g}+" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def depth_mae(pred, gt):
    """Mean absolute depth error. ``pred [N]`` -> float; ``pred [N, K]`` (K branches) -> ``[K]``."""
    p, g = _np(pred), _np(gt)
    err = np.abs(p - (g[:, None] if p.ndim == 2 else g))  # [N] or [N, K]
    return _mean(err)


def branch_maes(depths: Mapping[str, object], gt) -> dict[str, float]:
    """MAE of every named branch, e.g. ``{"direct": z_dir, "comp_0": z_c0, ...}``."""
    return {name: depth_mae(z, gt) for name, z in depths.items()}


def esop(z_a, z_b, z_gt) -> float:
    """Share in % of objects whose errors in branches a and b have strictly opposite signs ([N] each)."""
    a, b, g = _np(z_a), _np(z_b), _np(z_gt)
    opposite = (a - g) * (b - g) < 0  # [N]
    return 100.0 * _mean(opposite.astype(np.float64))


def esop_table(depths: Mapping[str, object], reference: str, gt) -> dict[str, float]:
    """ESOP of every branch against the ``reference`` branch (supplementary Table 1 uses ``direct``)."""
    if reference not in depths:
        raise KeyError(f"reference branch {reference!r} not among {', '.join(depths)}")
    ref = depths[reference]
    return {name: esop(z, ref, gt) for name, z in depths.items() if name != reference}


def complementarity_score(esop_percent: float, mae_m: float) -> float:
    """CS = ESOP [%] / MAE [m]; infinite for a zero MAE."""
    if mae_m == 0:
        return math.inf
    return float(esop_percent) / float(mae_m)


def complementarity(z_comp, z_ref, z_gt) -> dict[str, float]:
    """ESOP between the complementary branch and a reference (the direct depth), the complementary
    branch's MAE, and CS (the last three columns of the paper's Table 3)."""
    e = esop(z_comp, z_ref, z_gt)
    m = depth_mae(z_comp, z_gt)
    return {"esop": e, "mae": m, "cs": complementarity_score(e, m) if not math.isnan(m) else math.nan}


def y_glo_mae(pred, gt) -> float:
    """Mean absolute error of the ground height y_glo (metres)."""
    return _mean(np.abs(_np(pred) - _np(gt)))


def mae_by_distance(pred, gt, edges: Sequence[float] = DISTANCE_BINS) -> dict[str, dict[str, float]]:
    """Depth MAE per ground-truth depth bin ``[lo, hi)``: ``{"0-20": {"mae":, "count":}, ..., "40+": ...}``,
    then ``"overall"``."""
    p, g = _np(pred), _np(gt)
    err = np.abs(p - g)
    out: dict[str, dict[str, float]] = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (g >= lo) & (g < hi)
        out[_bin_label(lo, hi)] = {"mae": _mean(err[sel]), "count": int(sel.sum())}
    out["overall"] = {"mae": _mean(err), "count": int(len(err))}
    return out


def robustness_table(depth_pred, depth_gt, y_glo_pred, y_glo_gt,
                     edges: Sequence[float] = Y_ERROR_BINS) -> dict[str, dict[str, float]]:
    """Combined-depth MAE per level of the absolute y_glo error ``[lo, hi)``, with each level's share of
    the samples in %: ``{"0-0.1": {"share":, "count":, "depth_mae":}, ..., "0.4+": ..., "overall": ...}``."""
    err_z = np.abs(_np(depth_pred) - _np(depth_gt))
    err_y = np.abs(_np(y_glo_pred) - _np(y_glo_gt))
    n = len(err_z)
    out: dict[str, dict[str, float]] = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (err_y >= lo) & (err_y < hi)
        out[_bin_label(lo, hi)] = {"share": 100.0 * sel.sum() / n if n else math.nan, "count": int(sel.sum()),
                                   "depth_mae": _mean(err_z[sel])}
    out["overall"] = {"share": 100.0 if n else math.nan, "count": n, "depth_mae": _mean(err_z)}
    return out


def flip_depths(depths, z_gt, fraction: float, seed: int = 0,
                branches: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reflect depth predictions about the ground truth, ``z' = z* - (z - z*)``, for a fraction of objects.

    Args:
        depths: ``[N]`` one branch, or ``[N, K]`` K branches.
        z_gt: ``[N]`` ground-truth depths.
        fraction: share of the objects to flip, in [0, 1]; ``round(fraction * N)`` objects are chosen
            uniformly without replacement by a ``numpy`` generator seeded with ``seed``.
        branches: for ``[N, K]`` input, the columns to flip (default all); the same objects are flipped in
            every chosen column (the paper's multi-branch flips use one sample subset).

    Returns ``(flipped copy, mask [N] of the flipped objects)``.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    z, g = _np(depths).copy(), _np(z_gt)
    n = len(g)
    k = int(math.floor(fraction * n + 0.5))
    mask = np.zeros(n, dtype=bool)
    mask[np.random.default_rng(seed).permutation(n)[:k]] = True
    if z.ndim == 1:
        z[mask] = 2 * g[mask] - z[mask]
    else:
        cols = list(range(z.shape[1])) if branches is None else list(branches)
        sub = z[:, cols]
        sub[mask] = 2 * g[mask, None] - sub[mask]
        z[:, cols] = sub
    return z, mask
