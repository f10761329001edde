"""Bootstrap confidence intervals of paired differences (the powered complementarity experiment, issue #12).

Two models (arms) scored on the same val objects give per-object values ``a [n]`` and ``b [n]`` (an absolute
depth error, or 1 / 0 for "within 5 % of the true depth"). The quantity of interest is the difference of
their means, ``mean(a) - mean(b)`` = the mean of the paired differences ``d = a - b``.

- :func:`paired_ci`: the bootstrap over objects: resample the objects with replacement (the same objects in
  both arms, so what the arms share cancels), B times; the 95 % interval is the 2.5 / 97.5 percentiles of
  the B resampled mean differences (the percentile bootstrap).
- :func:`unpaired_ci`: for comparison, each arm resampled on its own (what two unrelated val sets allow).
- :func:`two_level_ci`: seeds x objects. Per training seed ``s`` the paired differences ``d_s``. Each replicate
  resamples the seeds with replacement and then, within each drawn seed, the objects; the statistic is the
  mean over the drawn seeds of their object means (every seed weighs the same). With ``shared_objects`` (the
  same val objects in every seed, ``d [S, n]``) one object resample is used for all seeds of a replicate, so
  the objects' own difficulty is not counted as if it were independent per seed.
- :func:`depth_differences` turns depths into the per-object differences of the metrics we report, and
  :func:`compare_depths` gives their intervals.

Everything is vectorised numpy (the resamples are drawn in chunks of at most ~4 M indices) and seeded:
the same ``seed`` gives the same interval. The two-stage bootstrap's variance is known in closed form,
``Var* = ((1/S) sum_s (m_s - m)^2 + (1/S) sum_s v_s / n_s) / S`` (``m_s``, ``v_s``: seed ``s``'s mean and
population variance), which the tests check; it counts the within-seed variance a second time, so it is
slightly conservative.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from monocd.errors import MonocdError

_CHUNK = 4_000_000  # indices drawn at once


def _as_1d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise MonocdError(f"{name}: expected a non-empty 1-D array of per-object values, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise MonocdError(f"{name}: {int((~np.isfinite(a)).sum())} values are not finite")
    return a


def _interval(estimate: float, boot: np.ndarray, level: float) -> dict:
    if not 0.0 < level < 1.0:
        raise MonocdError(f"confidence level must be in (0, 1), got {level}")
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {"estimate": float(estimate), "low": float(lo), "high": float(hi), "boot_sd": float(boot.std()),
            "level": level, "n_boot": len(boot)}


def bootstrap_means(values: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``n_boot`` means ``[n_boot]`` of ``values [n]`` resampled with replacement."""
    n = len(values)
    out = np.empty(n_boot)
    step = max(1, _CHUNK // n)
    for start in range(0, n_boot, step):
        m = min(step, n_boot - start)
        out[start:start + m] = values[rng.integers(0, n, size=(m, n))].mean(axis=1)  # [m, n] -> [m]
    return out


def paired_ci(a, b, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """Interval of ``mean(a) - mean(b)`` for per-object values of the same objects (bootstrap over objects).
    Returns ``{"estimate", "low", "high", "boot_sd", "level", "n_boot", "n"}``."""
    a, b = _as_1d(a, "a"), _as_1d(b, "b")
    if a.shape != b.shape:
        raise MonocdError(f"paired values need the same objects: {a.size} values against {b.size}")
    d = a - b
    boot = bootstrap_means(d, n_boot, np.random.default_rng(seed))
    return {**_interval(d.mean(), boot, level), "n": d.size}


def unpaired_ci(a, b, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """Interval of ``mean(a) - mean(b)`` with each arm resampled on its own (ignores any pairing)."""
    a, b = _as_1d(a, "a"), _as_1d(b, "b")
    rng = np.random.default_rng(seed)
    boot = bootstrap_means(a, n_boot, rng) - bootstrap_means(b, n_boot, rng)
    return {**_interval(a.mean() - b.mean(), boot, level), "n": (a.size, b.size)}


def two_level_ci(d: Sequence | np.ndarray, *, shared_objects: bool = False, n_boot: int = 2000, seed: int = 0,
                 level: float = 0.95) -> dict:
    """Interval of the mean over seeds of the per-seed mean paired difference, resampling seeds, then objects.

    Args:
        d: per seed, the per-object paired differences: a list of 1-D arrays (``shared_objects=False``; their
            lengths may differ) or an array ``[S, n]`` (required for ``shared_objects``).
        shared_objects: the same objects (same order) in every seed: one object resample per replicate,
            applied to every drawn seed.
    """
    rng = np.random.default_rng(seed)
    if shared_objects:
        arr = np.asarray(d, dtype=np.float64)
        if arr.ndim != 2 or arr.size == 0:
            raise MonocdError(f"shared_objects needs an array [seeds, objects], got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise MonocdError("two_level_ci: some differences are not finite")
        S, n = arr.shape
        picks = rng.integers(0, S, size=(n_boot, S))  # [B, S] the drawn seeds of every replicate
        weights = np.stack([np.bincount(p, minlength=S) for p in picks]) / S  # [B, S]
        boot = np.empty(n_boot)
        step = max(1, _CHUNK // n)
        for start in range(0, n_boot, step):
            m = min(step, n_boot - start)
            per_object = weights[start:start + m] @ arr  # [m, n] the drawn seeds' mean per object
            idx = rng.integers(0, n, size=(m, n))
            boot[start:start + m] = np.take_along_axis(per_object, idx, axis=1).mean(axis=1)
        return {**_interval(arr.mean(axis=1).mean(), boot, level), "seeds": S, "n": n}
    seeds = [_as_1d(x, f"d[{i}]") for i, x in enumerate(d)]
    S = len(seeds)
    if S == 0:
        raise MonocdError("two_level_ci: no seeds")
    picks = rng.integers(0, S, size=(n_boot, S))  # [B, S]
    stat = np.empty((n_boot, S))
    for s in range(S):  # every time seed s is drawn it gets its own object resample
        chosen = picks == s
        stat[chosen] = bootstrap_means(seeds[s], int(chosen.sum()), rng)
    estimate = float(np.mean([x.mean() for x in seeds]))
    return {**_interval(estimate, stat.mean(axis=1), level), "seeds": S, "n": [x.size for x in seeds]}


#: Relative-error thresholds of the "share of cars within x % of the true depth" metrics.
SHARE_THRESHOLDS = (0.05, 0.10)


def depth_differences(z_true, z_a, z_b) -> dict[str, np.ndarray]:
    """Per-object paired differences (arm a minus arm b) of the depth metrics, any matching shape:
    ``mae_m`` = ``|z_a - z| - |z_b - z|`` (m; negative: a is better) and ``share_5pct`` / ``share_10pct`` = the
    difference of the indicators ``|dz| / z < 5 % / 10 %`` in percentage points (positive: a is better)."""
    z, za, zb = (np.asarray(v, dtype=np.float64) for v in (z_true, z_a, z_b))
    if not z.shape == za.shape == zb.shape:
        raise MonocdError(f"depth arrays differ in shape: {z.shape}, {za.shape}, {zb.shape}")
    if (z <= 0).any():
        raise MonocdError("true depths must be positive")
    ea, eb = np.abs(za - z), np.abs(zb - z)
    out = {"mae_m": ea - eb}
    for t in SHARE_THRESHOLDS:
        out[f"share_{round(t * 100)}pct"] = 100.0 * ((ea / z < t).astype(np.float64) - (eb / z < t))
    return out


def compare_depths(z_true, z_a, z_b, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """Intervals of each :func:`depth_differences` metric: 1-D inputs (one seed) use :func:`paired_ci`; inputs
    ``[S, n]`` (S seeds on the same n objects) use :func:`two_level_ci` with ``shared_objects``."""
    diffs = depth_differences(z_true, z_a, z_b)
    out = {}
    for j, (name, d) in enumerate(diffs.items()):
        if d.ndim == 1:
            out[name] = paired_ci(d, np.zeros_like(d), n_boot=n_boot, seed=seed + j, level=level)
        elif d.ndim == 2:
            out[name] = two_level_ci(d, shared_objects=True, n_boot=n_boot, seed=seed + j, level=level)
        else:
            raise MonocdError(f"depths must be [objects] or [seeds, objects], got shape {d.shape}")
    return out
