"""Where the ground plane behind the horizon target comes from (DESIGN §3): ``planes``, ``labels`` or ``auto``.

- ``planes``: the frame's road-plane file (``<split dir>/planes/<id>.txt``, the released code's source).
- ``labels``: the plane fitted through the bottom-face centres of the frame's annotated objects, as the
  paper describes (no extra data). Every labelled object except ``DontCare`` counts (cars, vans, people,
  ... all stand on the road). The fit is robust to one bad object: exhaustive (or, for many objects,
  seeded) 3-point RANSAC on the perpendicular distance, then least squares on the inliers, twice. With
  fewer than 3 usable objects, points (nearly) on one line in the bird's-eye view, or an implausible
  result (tilt or height far from a car camera's), it falls back to the flat plane at ``camera_height``
  and says why.
- ``auto``: the planes file when it exists, else ``labels``.

The horizon only depends on the plane's normal; ``d`` is the fitted camera height (or ``camera_height``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from monocd.data.kitti import LabelArrays, read_plane
from monocd.errors import MonocdError

HORIZON_SOURCES: tuple[str, ...] = ("planes", "labels", "auto")


@dataclass(frozen=True)
class PlaneEstimate:
    """A ground plane with where it came from.

    ``source`` is ``'planes'``, ``'labels'`` or ``'flat'`` (the fallback); ``reason`` says why a fallback
    happened (empty otherwise); ``inliers`` is the number of objects the ``labels`` fit used.
    """

    plane: np.ndarray  # [4] float64, unit normal, b < 0
    source: str
    reason: str = ""
    inliers: int = 0


def flat_plane_np(camera_height: float) -> np.ndarray:
    return np.array([0.0, -1.0, 0.0, float(camera_height)])


def _plane_through(pts: np.ndarray) -> np.ndarray | None:
    """Least-squares plane ``[4]`` (unit normal, b < 0) through points ``[N, 3]``: the normal is the
    right singular vector of the centred points with the smallest singular value (orthogonal fit)."""
    c = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[-1]
    if abs(n[1]) < 1e-9:
        return None
    if n[1] > 0:
        n = -n
    return np.array([n[0], n[1], n[2], -float(n @ c)])


def fit_ground_plane(
    points: np.ndarray,
    *,
    camera_height: float = 1.65,
    inlier_threshold: float = 0.3,
    min_spread: float = 0.5,
    max_tilt_deg: float = 10.0,
    max_height_error: float = 1.0,
    max_triples: int = 2000,
    seed: int = 0,
) -> PlaneEstimate:
    """Fit the ground plane through object bottom centres ``[N, 3]`` (camera frame, metres).

    Args:
        inlier_threshold: perpendicular distance (m) under which a point supports a candidate plane.
        min_spread: the inliers' bird's-eye-view extent across their main direction (RMS, m) below which
            they lie on a line and the roll is not observable: fall back.
        max_tilt_deg, max_height_error: a fit tilted more than this from the camera's vertical, or with
            ``|d - camera_height|`` above this, is implausible for a car camera: fall back.
        max_triples: above this many 3-point subsets, that many are drawn with ``seed``.
    Returns:
        A :class:`PlaneEstimate` with ``source='labels'`` or ``'flat'`` (and the reason).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    n = len(pts)

    def flat(reason: str, used: int = 0) -> PlaneEstimate:
        return PlaneEstimate(flat_plane_np(camera_height), "flat", reason, used)

    if n < 3:
        return flat(f"only {n} usable object{'s' if n != 1 else ''} (need 3)")
    # candidate planes from 3-point subsets
    n_all = math.comb(n, 3)
    if n_all <= max_triples:
        tri = np.array(list(itertools.combinations(range(n), 3)), dtype=np.int64)
    else:
        rng = np.random.default_rng(seed)
        tri = np.stack([rng.choice(n, 3, replace=False) for _ in range(max_triples)])
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normal = np.cross(b - a, c - a)  # [T, 3]
    norm = np.linalg.norm(normal, axis=1)
    good = norm > 1e-9
    normal = normal[good] / norm[good, None]
    a = a[good]
    if len(normal) == 0:
        return flat("degenerate: the object bottoms are (nearly) on one line")
    d = -(normal * a).sum(1)
    dist = np.abs(pts @ normal.T + d[None, :])  # [N, T]
    inl = dist < inlier_threshold
    count = inl.sum(0)
    cost = np.where(inl, dist ** 2, inlier_threshold ** 2).sum(0)  # MSAC-style tie break
    best = np.lexsort((cost, -count))[0]
    mask = inl[:, best]
    plane = None
    for _ in range(2):  # least squares on the inliers, then re-select inliers once
        if mask.sum() < 3:
            break
        plane = _plane_through(pts[mask])
        if plane is None:
            break
        new_mask = np.abs(pts @ plane[:3] + plane[3]) < inlier_threshold
        if new_mask.sum() < 3 or (new_mask == mask).all():
            break
        mask = new_mask
    used = int(mask.sum())
    if plane is None or used < 3:
        return flat(f"degenerate: fewer than 3 objects agree on a plane (within {inlier_threshold} m)", used)
    # bird's-eye-view spread of the inliers across their main direction
    bev = pts[mask][:, [0, 2]]
    sv = np.linalg.svd(bev - bev.mean(0), compute_uv=False)
    spread = sv[-1] / math.sqrt(used)
    if spread < min_spread:
        return flat(f"degenerate: the {used} object bottoms lie on a line in bird's-eye view "
                    f"(spread {spread:.2f} m < {min_spread} m)", used)
    tilt = math.degrees(math.acos(min(1.0, -plane[1])))
    if tilt > max_tilt_deg:
        return flat(f"implausible fit: tilt {tilt:.1f} deg > {max_tilt_deg} deg", used)
    if abs(plane[3] - camera_height) > max_height_error:
        return flat(f"implausible fit: camera height {plane[3]:.2f} m (expected {camera_height} "
                    f"+- {max_height_error} m)", used)
    return PlaneEstimate(plane, "labels", "", used)


def usable_bottoms(objects: LabelArrays) -> np.ndarray:
    """Bottom-face centres ``[N, 3]`` of the objects that stand on the road: all but ``DontCare``, in front
    of the camera."""
    if len(objects) == 0:
        return np.zeros((0, 3))
    loc = np.asarray(objects.location, dtype=np.float64).reshape(-1, 3)
    ok = np.array([t != "DontCare" for t in objects.types]) & (loc[:, 2] > 0) & np.isfinite(loc).all(1)
    return loc[ok]


def plane_from_labels(objects: LabelArrays, *, camera_height: float = 1.65, **fit_kwargs) -> PlaneEstimate:
    """The ``labels`` source: :func:`fit_ground_plane` on :func:`usable_bottoms`."""
    return fit_ground_plane(usable_bottoms(objects), camera_height=camera_height, **fit_kwargs)


def ground_truth_plane(
    source: str,
    *,
    plane_path: str | Path | None,
    objects: LabelArrays | None,
    camera_height: float = 1.65,
    **fit_kwargs,
) -> PlaneEstimate:
    """The frame's ground plane from ``source`` (``planes`` / ``labels`` / ``auto``).

    ``planes`` needs the file (a missing or malformed one raises :class:`FileFormatError` naming it);
    ``auto`` uses it when it exists, else the labels; no labels at all (a test split) falls back to flat.
    """
    if source not in HORIZON_SOURCES:
        raise MonocdError(f"horizon source must be one of {', '.join(HORIZON_SOURCES)}, got {source!r}")
    if source == "planes" or (source == "auto" and plane_path is not None and Path(plane_path).is_file()):
        if plane_path is None:
            raise MonocdError("horizon source 'planes' needs a planes folder (<split>/planes/<id>.txt)")
        return PlaneEstimate(read_plane(plane_path), "planes")
    if objects is None:
        return PlaneEstimate(flat_plane_np(camera_height), "flat", "no labels (test split)")
    return plane_from_labels(objects, camera_height=camera_height, **fit_kwargs)


def horizon_gap_px(plane_a: np.ndarray, plane_b: np.ndarray, P2: np.ndarray, width: int) -> tuple[float, float]:
    """``(mean, max)`` over the image columns ``u = 0 .. W-1`` of the vertical distance (img px) between the
    horizons of two planes seen by ``P2``."""
    import torch

    from monocd.geometry import Calibration, plane_to_horizon

    calib = Calibration(torch.as_tensor(np.asarray(P2, np.float64)))
    u = np.arange(int(width), dtype=np.float64)
    vs = []
    for p in (plane_a, plane_b):
        k, b = (float(t) for t in plane_to_horizon(torch.as_tensor(np.asarray(p, np.float64)), calib))
        vs.append(k * u + b)
    gap = np.abs(vs[0] - vs[1])
    return float(gap.mean()), float(gap.max())


def compare_sources(root: str | Path, ids: list[str] | None = None, *, subset: str = "training",
                    camera_height: float = 1.65) -> dict:
    """How far the ``labels`` horizon is from the ``planes`` horizon on a KITTI-format root (frames with a
    planes file): per frame ``(id, source, reason, mean px, max px)`` and summaries over all frames and
    over the frames where the fit did not fall back."""
    import cv2

    from monocd.data.kitti import objects_to_arrays, read_label, read_p2

    base = Path(root) / subset
    if ids is None:
        ids = sorted(p.stem for p in (base / "planes").glob("*.txt"))
    rows = []
    for fid in ids:
        planes = read_plane(base / "planes" / f"{fid}.txt")
        est = plane_from_labels(objects_to_arrays(read_label(base / "label_2" / f"{fid}.txt")),
                                camera_height=camera_height)
        P2 = read_p2(base / "calib" / f"{fid}.txt")
        img = cv2.imread(str(base / "image_2" / f"{fid}.png"), cv2.IMREAD_UNCHANGED)
        width = img.shape[1] if img is not None else 1242
        mean, worst = horizon_gap_px(est.plane, planes, P2, width)
        rows.append({"id": fid, "source": est.source, "reason": est.reason, "inliers": est.inliers,
                     "mean_px": round(mean, 2), "max_px": round(worst, 2)})

    def summary(sel: list[dict]) -> dict:
        if not sel:
            return {"frames": 0}
        m = np.array([r["mean_px"] for r in sel])
        return {"frames": len(sel), "mean_px": round(float(m.mean()), 2), "median_px": round(float(np.median(m)), 2),
                "p90_px": round(float(np.percentile(m, 90)), 2), "max_px": round(float(max(r["max_px"] for r in sel)), 2)}

    return {"root": str(root), "all": summary(rows), "fitted": summary([r for r in rows if r["source"] == "labels"]),
            "fallback": summary([r for r in rows if r["source"] != "labels"]), "frames": rows}


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="labels-vs-planes horizon distance (px) on a KITTI-format root")
    ap.add_argument("root")
    ap.add_argument("--per-frame", action="store_true")
    a = ap.parse_args()
    res = compare_sources(a.root)
    if not a.per_frame:
        res.pop("frames")
    print(json.dumps(res, indent=1))
