"""KITTI 3D-object average precision, equal to the official devkit and vectorised over all frames.

Written from the devkit's documented rules (``evaluate_object.cpp`` of the KITTI object benchmark and its
readme); the rules, in the devkit's own order:

1. **Cleaning, per class and difficulty.** A ground-truth object of the evaluated class is *valid* unless
   its occlusion, truncation or 2D height exceed the difficulty (easy / moderate / hard: occlusion
   <= 0 / 1 / 2, truncation <= 0.15 / 0.30 / 0.50, height ``y2 - y1`` > 40 / 25 / 25 px; note the strict
   ``>``: a 40.0 px object is not easy). An invalid object of the class, and every object of the
   neighbouring class (Van for Car, Person_sitting for Pedestrian), is *ignored*: a detection may be
   assigned to it, but it is neither a true positive nor a miss. Every other object is not evaluated. A
   detection is *ignored* when its 2D height is below the difficulty's minimum (whatever its class),
   *valid* when it is of the class, and not evaluated otherwise. Class names compare case-insensitively.
2. **Matching, per frame, ground truth in file order.** Each ground-truth object (valid or ignored) takes
   one not-yet-assigned candidate with overlap strictly above the class threshold. When choosing the
   *score thresholds* every candidate competes and the highest score wins; when computing a
   precision/recall point only detections scoring at least the threshold compete, the valid one with the
   largest overlap wins and an ignored detection is taken only when no valid one overlaps. A valid object
   matched to a valid detection is a true positive; a valid object left without a detection is a miss.
3. **False positives** are valid detections (score >= threshold) assigned to nothing, except those whose
   2D box lies inside a DontCare region (intersection / detection area above the class threshold).
   DontCare regions have no 3D extent in KITTI labels (``-1000`` location), so, as in the devkit, they
   only affect the 2D metrics (bbox, AOS).
4. **Score thresholds**: the scores of the true positives of step 2 (over all frames), sorted
   descending, sampled so that recall steps 0, 1/40, ..., 1 are approximated from the left
   (``getThresholds``); at most 41 thresholds.
5. **Curves**: precision ``tp / (tp + fp)`` and orientation similarity
   ``sum_TP (1 + cos(alpha_gt - alpha_det)) / 2 / (tp + fp)`` at every threshold, padded with zeros to 41
   points, made monotone (``p[i] = max(p[i:])``). **AP|R40** is the mean of points 1..40, **AP|R11** the
   mean of points 0, 4, ..., 40 of the same curve, both in percent.

Overlaps: 2D IoU of the image boxes (no +1), BEV IoU of the rotated footprints in the x-z plane, 3D IoU =
BEV intersection x vertical overlap / union of volumes (:mod:`monocd.eval.iou`).

Behaviour we chose where the devkit has none (each is reported in :attr:`KittiEvalResult.flags`):

* a class with no valid ground truth at a difficulty, or without any detection, scores AP = 0 (the
  devkit skips such a class; a number is more useful in tables and logs);
* a curve point with ``tp + fp = 0`` (possible only when every candidate went to ignored objects) has
  precision 0 (the devkit divides 0 by 0);
* AOS is computed even when some detection has ``alpha = -10`` (the devkit then skips AOS);
* fewer than 41 valid objects: the devkit's point i is its i-th sampled threshold, so a perfect detector
  of n < 41 objects scores AP|R40 = (n - 1) / 40 (flagged). ``sampling="recall"`` fixes that for small
  sets (see :func:`evaluate`); the default stays the devkit's;
* the *loose* setting applies its thresholds (Car 0.5, Pedestrian / Cyclist 0.25) to all four metrics;
  the widely used python evaluators keep the 2D box at 0.7 / 0.5 / 0.5 in their second table - pass
  ``overlaps=OVERLAPS_2D_STRICT`` to get that.

Speed: IoUs are computed once per class and metric for all candidate pairs of all frames; the greedy
matching runs for all frames and all 41 thresholds at once, stepping through the ground-truth objects in
file order only where two of them compete for the same detection (elsewhere order cannot matter).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monocd.data.kitti import KITTI_TYPES, LabelArrays
from monocd.data.label_files import LabelFiles, read_label_files
from monocd.errors import MonocdError
from monocd.eval.iou import bev_and_3d_iou_pairs, box2d_overlap_pairs

CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
#: The neighbouring class of each evaluated class: its objects are ignored, not counted as misses.
NEIGHBOURS: dict[str, str] = {"Car": "Van", "Pedestrian": "Person_sitting"}
DIFFICULTIES: tuple[str, ...] = ("easy", "moderate", "hard")
MIN_HEIGHT: tuple[float, ...] = (40.0, 25.0, 25.0)
MAX_OCCLUSION: tuple[int, ...] = (0, 1, 2)
MAX_TRUNCATION: tuple[float, ...] = (0.15, 0.30, 0.50)
METRICS: tuple[str, ...] = ("bbox", "aos", "bev", "3d")
SETTINGS: tuple[str, ...] = ("strict", "loose")
#: Minimum overlap per setting and class, applied to every metric (see the module docstring). A value
#: may also be a ``{metric: threshold}`` dict ("bbox", "bev", "3d"; AOS uses "bbox").
OVERLAPS: dict[str, dict[str, float | dict[str, float]]] = {
    "strict": {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5},
    "loose": {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25},
}
#: The second table of the widely used python evaluators: loose BEV / 3D, but the 2D box stays strict.
OVERLAPS_2D_STRICT: dict[str, dict[str, float | dict[str, float]]] = {
    "strict": dict(OVERLAPS["strict"]),
    "loose": {c: {"bbox": OVERLAPS["strict"][c], "bev": t, "3d": t} for c, t in OVERLAPS["loose"].items()},
}
N_SAMPLE_PTS = 41
_NO_DETECTION = -10000000.0  # the devkit's "no candidate yet" score
_BIG = np.iinfo(np.int64).max


# ----------------------------------------------------------------------------------------------------------
# result


@dataclass
class KittiEvalResult:
    """Scores of one evaluation.

    ``ap[cls][setting][metric][R40|R11][difficulty]`` is AP in percent; ``precision[cls][setting][metric]
    [difficulty]`` the monotone 41-point curve (orientation similarity for ``aos``), ``recall`` the matching
    recall at each of the curve's thresholds (zeros where there is no threshold).
    ``overlaps[setting][cls][bbox|bev|3d]`` are the thresholds used; ``num_gt[cls][difficulty]`` the valid
    ground-truth objects; ``seconds`` the wall time of the scoring (the files already read); ``flags``
    lists every result that was decided by a convention rather than by data (see the module docstring).
    """

    ap: dict = field(default_factory=dict)
    precision: dict = field(default_factory=dict)
    recall: dict = field(default_factory=dict)
    overlaps: dict = field(default_factory=dict)
    num_gt: dict = field(default_factory=dict)
    num_frames: int = 0
    seconds: float = 0.0
    flags: list[str] = field(default_factory=list)

    def to_json_dict(self) -> dict:
        """``{class: {setting: {metric: {"R40"|"R11": {difficulty: AP}}}}}`` plus top-level ``"seconds"``."""
        out: dict = {cls: {s: {m: {r: dict(d) for r, d in per_r.items()} for m, per_r in per_m.items()}
                           for s, per_m in per_s.items()} for cls, per_s in self.ap.items()}
        out["seconds"] = self.seconds
        return out

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_json_dict(), indent=indent)

    def format_table(self) -> str:
        """The familiar text table: per class and setting, R40 then R11, one line per metric."""
        lines: list[str] = []
        for cls, per_s in self.ap.items():
            for setting, per_m in per_s.items():
                thr = self.overlaps[setting][cls]
                for rec in ("R40", "R11"):
                    lines.append(f"{cls} AP_{rec}@{thr['bbox']:.2f}, {thr['bev']:.2f}, {thr['3d']:.2f} "
                                 f"({setting}):")
                    for metric in METRICS:
                        if metric not in per_m:
                            continue
                        vals = ", ".join(f"{per_m[metric][rec][d]:.4f}" for d in DIFFICULTIES)
                        lines.append(f"{metric:<4} AP:{vals}")
        counts = "; ".join(f"{c}: " + "/".join(str(self.num_gt[c][d]) for d in DIFFICULTIES)
                           for c in self.num_gt)
        lines.append(f"frames: {self.num_frames}; valid ground truth easy/moderate/hard: {counts}")
        lines.extend(f"note: {f}" for f in self.flags)
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# flattening


@dataclass
class _Flat:
    """All objects of all frames, concatenated in frame order (then file order)."""

    frame: np.ndarray  # [N] int64
    type_lower: np.ndarray  # [N] object, lower-cased type names
    truncated: np.ndarray  # [N]
    occluded: np.ndarray  # [N]
    alpha: np.ndarray  # [N]
    box2d: np.ndarray  # [N, 4]
    dims: np.ndarray  # [N, 3] h w l
    location: np.ndarray  # [N, 3]
    ry: np.ndarray  # [N]
    score: np.ndarray  # [N]

    def __len__(self) -> int:
        return len(self.frame)

    def box3d(self, idx: np.ndarray) -> np.ndarray:  # [n, 7] x y z h w l ry
        return np.concatenate((self.location[idx], self.dims[idx], self.ry[idx, None]), axis=1)


def _flatten(frames: Sequence[LabelArrays | None]) -> _Flat:
    arrays = [a for a in frames if a is not None and len(a)]
    counts = [0 if a is None else len(a) for a in frames]
    total = sum(counts)

    def cat(name: str, shape: tuple[int, ...]) -> np.ndarray:
        if not arrays:
            return np.zeros((0, *shape))
        parts = [getattr(a, name) for a in arrays]
        try:
            out = np.concatenate(parts, axis=0)
        except ValueError:  # ragged or oddly shaped fields: let the size check below explain
            out = np.concatenate([np.ravel(p) for p in parts])
        out = out.astype(np.float64, copy=False)
        if out.size != total * int(np.prod(shape)):
            raise MonocdError(f"LabelArrays field {name!r} does not hold {shape or 1} values per object")
        return out.reshape(total, *shape)

    scores = []
    for a in arrays:
        s = np.ravel(a.score)
        scores.append(s if len(s) == len(a) else np.ones(len(a)))
    types = [t.lower() for a in arrays for t in a.types]
    return _Flat(
        frame=np.repeat(np.arange(len(frames)), counts),
        type_lower=np.array(types, dtype=object),
        truncated=cat("truncated", ()), occluded=cat("occluded", ()), alpha=cat("alpha", ()),
        box2d=cat("box2d", (4,)), dims=cat("dims", (3,)), location=cat("location", (3,)), ry=cat("ry", ()),
        score=np.concatenate(scores) if scores else np.zeros(0),
    )


def _flat_of(files: LabelFiles) -> _Flat:
    """The :class:`_Flat` of parsed label files (file ``i`` is frame ``i``): what :func:`_flatten` makes of
    their per-file frames, without making them."""
    table, file_of, _ = files.table()
    return _Flat(frame=file_of.astype(np.int64), type_lower=np.array([t.lower() for t in table.types], dtype=object),
                 truncated=table.truncated, occluded=table.occluded.astype(np.float64), alpha=table.alpha,
                 box2d=table.box2d, dims=table.dims, location=table.location, ry=table.ry, score=table.score)


def _frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (i, j) with ``frame_a[i] == frame_b[j]``; both inputs sorted; pairs ordered by (i, j)."""
    count_b = np.bincount(frame_b, minlength=n_frames)
    start_b = np.cumsum(count_b) - count_b
    reps = count_b[frame_a]  # [Na] pairs of each a
    ia = np.repeat(np.arange(len(frame_a)), reps)
    block = np.cumsum(reps) - reps
    ib = start_b[frame_a][ia] + (np.arange(len(ia)) - np.repeat(block, reps))
    return ia, ib


# ----------------------------------------------------------------------------------------------------------
# the devkit's steps, vectorised


def _thresholds(tp_scores: np.ndarray, n_gt: int) -> np.ndarray:
    """The devkit's ``getThresholds``: scores that sample recall 0, 1/40, ..., 1 from the left."""
    v = np.sort(tp_scores)[::-1]
    m = len(v)
    if m == 0 or n_gt == 0:
        return np.zeros(0)
    j = np.arange(m)
    l_rec = (j + 1) / float(n_gt)
    r_rec = np.where(j < m - 1, (j + 2) / float(n_gt), l_rec)
    out = []
    current, i = 0.0, 0
    step = 1.0 / (N_SAMPLE_PTS - 1.0)
    while i < m:
        # first index from i on that is not skipped: skip while the right-hand recall is closer
        take = ~((r_rec[i:] - current) < (current - l_rec[i:]))
        take[-1] = True  # the last score is never skipped
        i += int(np.argmax(take))
        out.append(v[i])
        current += step
        i += 1
    return np.array(out)


def _recall_thresholds(tp_scores: np.ndarray, n_gt: int) -> np.ndarray:
    """``sampling="recall"``: point k uses the score of the ceil(k n / 40)-th best true positive, i.e. the
    lowest threshold whose recall reaches k / 40; unreachable points are left out (precision 0)."""
    v = np.sort(tp_scores)[::-1]
    if len(v) == 0 or n_gt == 0:
        return np.zeros(0)
    k = np.arange(N_SAMPLE_PTS)
    j = np.maximum(-(-k * n_gt // (N_SAMPLE_PTS - 1)) - 1, 0)
    return v[j[j < len(v)]]


def _steps(e_gt: np.ndarray, e_det: np.ndarray,
           gt_frame: np.ndarray) -> tuple[np.ndarray, list[tuple[np.ndarray, int, int]]]:
    """Order edges into steps that reproduce the devkit's sequential, file-order matching.

    A ground-truth object competes with another only through a shared candidate detection. The common
    case, an object with a single candidate that no other object shares, is *simple*: it is matched
    at a threshold exactly when the candidate's score reaches it, whatever the order (returned as an edge
    mask). The other objects with no shared candidate are all processed in the first step; the rest step
    through their rank among the competing objects of their frame (file order), so competing objects meet
    in devkit order and no step holds two objects that share a detection. Returns ``(simple [E], steps)``
    with steps as ``(edge order, lo, hi)`` slices over the non-simple edges.
    """
    if len(e_gt) == 0:
        return np.zeros(0, dtype=bool), []
    deg = np.bincount(e_det)
    simple = (np.bincount(e_gt, minlength=len(gt_frame))[e_gt] == 1) & (deg[e_det] == 1)
    if simple.all():
        return simple, []
    conflict = np.zeros(len(gt_frame), dtype=bool)
    conflict[e_gt[deg[e_det] > 1]] = True
    ids = np.flatnonzero(conflict)
    rank_gt = np.zeros(len(gt_frame), dtype=np.int64)
    if len(ids):
        f = gt_frame[ids]
        first = np.r_[True, f[1:] != f[:-1]]
        start = np.maximum.accumulate(np.where(first, np.arange(len(ids)), 0))
        rank_gt[ids] = np.arange(len(ids)) - start
    rest = np.flatnonzero(~simple)
    step = rank_gt[e_gt[rest]]
    order = rest[np.argsort(step, kind="stable")]
    bounds = np.searchsorted(np.sort(step, kind="stable"), np.arange(step.max() + 2))
    return simple, [(order, int(bounds[s]), int(bounds[s + 1])) for s in range(len(bounds) - 1)
                    if bounds[s + 1] > bounds[s]]


def _segments(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start positions of the runs of equal ground-truth ids and the run id of every edge."""
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    seg = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(g)]))
    return starts, seg


@dataclass
class _Edges:
    """Candidate pairs (overlap above the threshold) of one class / metric / setting / difficulty."""

    gt: np.ndarray  # [E] index into the ground-truth selection
    det: np.ndarray  # [E] compact detection index
    iou: np.ndarray  # [E]
    score: np.ndarray  # [E] detection score
    det_valid: np.ndarray  # [E] detection ignored flag == 0
    det_ignored: np.ndarray  # [E] detection ignored flag == 1 (too small)
    delta_alpha: np.ndarray  # [E] alpha_gt - alpha_det
    det_counted: np.ndarray  # [E] a valid detection outside DontCare (counts as FP when unassigned)
    n_det: int


def _tp_scores(edges: _Edges, simple: np.ndarray, steps, gt_valid: np.ndarray) -> np.ndarray:
    """First devkit pass: greedy highest-score matching without threshold; scores of the true positives."""
    assigned = np.zeros(edges.n_det, dtype=bool)
    fast = simple & gt_valid[edges.gt] & edges.det_valid & (edges.score > _NO_DETECTION)
    out = [edges.score[fast]]
    for order, lo, hi in steps:
        e = order[lo:hi]
        g, d = edges.gt[e], edges.det[e]
        starts, seg = _segments(g)
        score = edges.score[e]
        avail = ~assigned[d] & (score > _NO_DETECTION)
        key = np.where(avail, score, -np.inf)
        best = avail & (key == np.maximum.reduceat(key, starts)[seg])
        first = np.minimum.reduceat(np.where(best, np.arange(len(e)), _BIG), starts)
        chosen = first[first < _BIG]
        assigned[d[chosen]] = True
        tp = gt_valid[g[chosen]] & edges.det_valid[e][chosen]
        out.append(score[chosen][tp])
    return np.concatenate(out) if out else np.zeros(0)


def _above(score: np.ndarray, weights: list[np.ndarray], thresholds: np.ndarray) -> list[np.ndarray]:
    """For every threshold, the sum of each weight over the entries with ``score >= threshold``."""
    order = np.argsort(score, kind="stable")
    first = np.searchsorted(score[order], thresholds, side="left")  # [T]
    out = []
    for w in weights:
        suffix = np.r_[np.cumsum(w[order][::-1])[::-1], 0.0]  # suffix[i] = sum of sorted w[i:]
        out.append(suffix[first])
    return out


def _curve_counts(edges: _Edges, simple: np.ndarray, steps, gt_valid: np.ndarray, thresholds: np.ndarray,
                  with_aos: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Second devkit pass for all thresholds at once: per threshold the true positives, the valid
    counted detections that were assigned, the valid ground truth that was matched, and the summed
    orientation similarity of the true positives."""
    t = len(thresholds)
    # simple objects: matched to their only candidate exactly when its score reaches the threshold
    gv = gt_valid[edges.gt[simple]]
    is_tp = gv & edges.det_valid[simple]
    w = np.zeros(len(gv))
    if with_aos:
        w = np.where(is_tp, (1.0 + np.cos(edges.delta_alpha[simple])) / 2.0, 0.0)
    counted = edges.det_counted[simple].astype(float)
    tp, used, matched, sim = _above(edges.score[simple], [is_tp.astype(float), counted, gv.astype(float), w],
                                    thresholds)
    assigned = np.zeros((t, edges.n_det), dtype=bool)
    for order, lo, hi in steps:
        e = order[lo:hi]
        g, d = edges.gt[e], edges.det[e]
        n = len(e)
        starts, seg = _segments(g)
        dv, di = edges.det_valid[e], edges.det_ignored[e]
        avail = ~assigned[:, d] & (edges.score[e][None, :] >= thresholds[:, None])  # [T, n]
        vkey = np.where(avail & dv, edges.iou[e], -1.0)
        best = (vkey == np.maximum.reduceat(vkey, starts, axis=1)[:, seg]) & avail & dv
        pos = np.arange(n)
        first_v = np.minimum.reduceat(np.where(best, pos, _BIG), starts, axis=1)  # [T, G]
        first_i = np.minimum.reduceat(np.where(avail & di, pos, _BIG), starts, axis=1)
        chosen = np.where(first_v < _BIG, first_v, first_i)
        tt, _ = np.nonzero(chosen < _BIG)
        ce = chosen[chosen < _BIG]  # row-major, aligned with tt
        assigned[tt, d[ce]] = True
        gv = gt_valid[g[ce]]
        is_tp = gv & dv[ce]
        tp += np.bincount(tt[is_tp], minlength=t)
        matched += np.bincount(tt[gv], minlength=t)
        used += np.bincount(tt[edges.det_counted[e][ce]], minlength=t)
        if with_aos:
            w = (1.0 + np.cos(edges.delta_alpha[e][ce][is_tp])) / 2.0
            sim += np.bincount(tt[is_tp], weights=w, minlength=t)
    return tp, used, matched, sim


def _per_metric(value, setting: str, cls: str) -> dict[str, float]:
    """A setting's threshold for a class as ``{"bbox", "bev", "3d"}`` (one number means all three)."""
    if isinstance(value, Mapping):
        missing = [m for m in ("bbox", "bev", "3d") if m not in value]
        if missing:
            raise MonocdError(f"{setting} overlaps of {cls} lack {', '.join(missing)}")
        return {m: float(value[m]) for m in ("bbox", "bev", "3d")}
    return {m: float(value) for m in ("bbox", "bev", "3d")}


def _ap(curve: np.ndarray) -> dict[str, float]:
    s40 = 0.0
    for v in curve[1:]:
        s40 += float(v)
    s11 = 0.0
    for v in curve[0::4]:
        s11 += float(v)
    return {"R40": s40 / 40 * 100, "R11": s11 / 11 * 100}


# ----------------------------------------------------------------------------------------------------------
# public entry points


def evaluate(
    gt: Mapping[str, LabelArrays],
    dt: Mapping[str, LabelArrays],
    classes: Sequence[str] = CLASSES,
    *,
    metrics: Sequence[str] = METRICS,
    settings: Sequence[str] = SETTINGS,
    overlaps: Mapping[str, Mapping[str, float]] = OVERLAPS,
    sampling: str = "devkit",
) -> KittiEvalResult:
    """Score detections against ground truth, KITTI-devkit style.

    Args:
        gt: ground truth per frame id (all objects of the label file, DontCare included).
        dt: detections per frame id (with scores); a frame of ``gt`` missing here has no detections. A
            frame id of ``dt`` that is not in ``gt`` is an error (it usually means a wrong folder or split).
        classes: any of ``overlaps``' classes (default Car, Pedestrian, Cyclist); case as in KITTI.
        metrics: a subset of ``("bbox", "aos", "bev", "3d")``.
        settings: a subset of ``overlaps``' keys (``"strict"``, ``"loose"``).
        overlaps: minimum overlap per setting and class (a number, or ``{metric: number}`` for bbox / bev /
            3d; :data:`OVERLAPS_2D_STRICT` reproduces the python evaluators' second table).
        sampling: ``"devkit"`` (default) takes the curve's score thresholds exactly as the devkit does. Its
            point i is the i-th sampled threshold, which sits at recall i/40 only when a class has at least
            41 valid objects: with n < 41 objects even a perfect detector gets only n curve points
            (AP|R40 = (n - 1) / 40, one object gives R40 = 0 and R11 = 9.09), which is what the official
            code reports. ``"recall"`` puts point k at the lowest threshold whose recall reaches k / 40,
            which is right for small sets (a perfect detector scores 100) and close to the devkit for
            large ones; use it for tiny validation sets, never for numbers compared with papers.
    """
    t0 = time.perf_counter()
    _check_options(classes, metrics=metrics, settings=settings, overlaps=overlaps, sampling=sampling)
    extra = [k for k in dt if k not in gt]
    if extra:
        raise MonocdError(f"{len(extra)} detection frame(s) have no ground truth, e.g. {sorted(extra)[:3]}")
    frame_ids = list(gt)
    g = _flatten([gt[k] for k in frame_ids])
    d = _flatten([dt.get(k) for k in frame_ids])
    return _evaluate_flat(g, d, len(frame_ids), classes, metrics=metrics, settings=settings, overlaps=overlaps,
                          sampling=sampling, t0=t0)


def _check_options(classes: Sequence[str], *, metrics: Sequence[str], settings: Sequence[str],
                   overlaps: Mapping[str, Mapping[str, float]], sampling: str) -> None:
    if sampling not in ("devkit", "recall"):
        raise MonocdError(f"sampling must be 'devkit' or 'recall', got {sampling!r}")
    for m in metrics:
        if m not in METRICS:
            raise MonocdError(f"unknown metric {m!r}; expected some of {', '.join(METRICS)}")
    for s in settings:
        if s not in overlaps:
            raise MonocdError(f"unknown overlap setting {s!r}; expected some of {', '.join(overlaps)}")
        for c in classes:
            if c not in overlaps[s]:
                raise MonocdError(f"no {s} overlap threshold for class {c!r}; "
                                  f"known: {', '.join(overlaps[s])}")


def _evaluate_flat(g: _Flat, d: _Flat, n_frames: int, classes: Sequence[str], *, metrics: Sequence[str],
                   settings: Sequence[str], overlaps: Mapping[str, Mapping[str, float]], sampling: str,
                   t0: float) -> KittiEvalResult:
    """:func:`evaluate` on frames already flattened (``evaluate_folders`` flattens its parse directly)."""
    sample = _thresholds if sampling == "devkit" else _recall_thresholds
    thresholds_of = {s: {c: _per_metric(overlaps[s][c], s, c) for c in classes} for s in settings}
    result = KittiEvalResult(num_frames=n_frames, overlaps=thresholds_of)
    if len(d) and np.any(d.alpha == -10):
        result.flags.append("some detections have alpha = -10 (no orientation): AOS is not meaningful")

    g_height = g.box2d[:, 3] - g.box2d[:, 1]  # [Ng] devkit: y2 - y1
    d_height = np.abs(d.box2d[:, 1] - d.box2d[:, 3])  # [Nd]
    dontcare = np.flatnonzero(g.type_lower == "dontcare")
    match_metrics = [m for m in ("bbox", "bev", "3d") if m in metrics or (m == "bbox" and "aos" in metrics)]

    for cls in classes:
        name = cls.lower()
        neighbour = NEIGHBOURS.get(cls, "").lower()
        g_sel = np.flatnonzero((g.type_lower == name) | ((g.type_lower == neighbour) & (neighbour != "")))
        g_is_cls = g.type_lower[g_sel] == name  # [G] valid class (else neighbour)
        d_is_cls_all = d.type_lower == name  # [Nd]
        # candidates: detections of the class, and any small detection (ignored, matchable: devkit)
        d_sel = np.flatnonzero(d_is_cls_all | (d_height < max(MIN_HEIGHT)))
        d_is_cls = d_is_cls_all[d_sel]
        if not d_is_cls_all.any():
            result.flags.append(f"{cls}: no detections - every AP is 0")
        ia, ib = _frame_pairs(g.frame[g_sel], d.frame[d_sel], n_frames)
        gi, di = g_sel[ia], d_sel[ib]
        ious: dict[str, np.ndarray] = {}
        if "bbox" in match_metrics:
            ious["bbox"] = box2d_overlap_pairs(d.box2d[di], g.box2d[gi], "union")
        if "bev" in match_metrics or "3d" in match_metrics:
            ious["bev"], ious["3d"] = bev_and_3d_iou_pairs(d.box3d(di), g.box3d(gi))
        # DontCare: valid-class detections against the frame's DontCare boxes (2D metrics only)
        cls_det = np.flatnonzero(d_is_cls_all)
        ja, jb = _frame_pairs(d.frame[cls_det], g.frame[dontcare], n_frames)
        dc_overlap = box2d_overlap_pairs(d.box2d[cls_det[ja]], g.box2d[dontcare[jb]], "a")

        result.ap[cls] = {s: {m: {"R40": {}, "R11": {}} for m in metrics} for s in settings}
        result.precision[cls] = {s: {m: {} for m in metrics} for s in settings}
        result.recall[cls] = {s: {m: {} for m in metrics} for s in settings}
        result.num_gt[cls] = {}
        for k, diff in enumerate(DIFFICULTIES):
            ignore = ((g.occluded[g_sel] > MAX_OCCLUSION[k]) | (g.truncated[g_sel] > MAX_TRUNCATION[k])
                      | (g_height[g_sel] <= MIN_HEIGHT[k]))
            gt_valid = g_is_cls & ~ignore  # [G]
            n_gt = int(gt_valid.sum())
            result.num_gt[cls][diff] = n_gt
            if n_gt == 0:
                result.flags.append(f"{cls} {diff}: no valid ground truth - every AP is 0")
            elif n_gt < N_SAMPLE_PTS and sampling == "devkit":
                result.flags.append(
                    f"{cls} {diff}: only {n_gt} valid object(s): with the devkit's sampling even a perfect "
                    f"detector scores AP|R40 {100 * (n_gt - 1) / 40:.2f} "
                    "(use sampling 'recall' for small sets)")
            small = d_height[d_sel] < MIN_HEIGHT[k]
            det_valid = d_is_cls & ~small  # ignored flag 0
            det_active = det_valid | small  # ignored flag != -1
            valid_all = d_is_cls_all & (d_height >= MIN_HEIGHT[k])  # [Nd] valid detections, all frames
            for s in settings:
                in_dc = np.zeros(len(d), dtype=bool)
                in_dc[cls_det[ja[dc_overlap > thresholds_of[s][cls]["bbox"]]]] = True
                for m in match_metrics:
                    thr = thresholds_of[s][cls][m]
                    keep = (ious[m] > thr) & det_active[ib]
                    cd = d_sel[ib[keep]]  # detection row of each edge
                    uniq, det_local = np.unique(ib[keep], return_inverse=True)
                    # valid detections that are false positives when assigned to nothing
                    counted_all = valid_all & ~in_dc if m == "bbox" else valid_all
                    edges = _Edges(
                        gt=ia[keep], det=det_local.reshape(-1), iou=ious[m][keep], score=d.score[cd],
                        det_valid=det_valid[ib[keep]], det_ignored=small[ib[keep]],
                        delta_alpha=g.alpha[gi[keep]] - d.alpha[cd], det_counted=counted_all[cd],
                        n_det=len(uniq),
                    )
                    simple, steps = _steps(edges.gt, edges.det, g.frame[g_sel])
                    thresholds = sample(_tp_scores(edges, simple, steps, gt_valid), n_gt)
                    with_aos = m == "bbox" and "aos" in metrics
                    tp, used, matched, sim = _curve_counts(edges, simple, steps, gt_valid, thresholds,
                                                           with_aos)
                    counted_scores = np.sort(d.score[counted_all])
                    n_counted = len(counted_scores) - np.searchsorted(counted_scores, thresholds, side="left")
                    fp = n_counted - used
                    denom = tp + fp
                    nt = len(thresholds)
                    prec = np.zeros(N_SAMPLE_PTS)
                    prec[:nt] = np.where(denom > 0, tp / np.where(denom > 0, denom, 1), 0.0)
                    fn = n_gt - matched
                    rec = np.zeros(N_SAMPLE_PTS)
                    rec[:nt] = np.where(tp + fn > 0, tp / np.maximum(tp + fn, 1), 0.0)
                    curves = {m: prec}
                    if with_aos:
                        aos = np.zeros(N_SAMPLE_PTS)
                        aos[:nt] = np.where(denom > 0, sim / np.where(denom > 0, denom, 1), 0.0)
                        curves["aos"] = aos
                    if m == "bbox" and "bbox" not in metrics:
                        curves.pop("bbox")
                    if np.any(denom[:nt] == 0):
                        result.flags.append(f"{cls} {diff} {s} {m}: a curve point with no TP and no FP "
                                            "(precision set to 0)")
                    for name_m, curve in curves.items():
                        curve = np.maximum.accumulate(curve[::-1])[::-1].copy()
                        result.precision[cls][s][name_m][diff] = curve
                        result.recall[cls][s][name_m][diff] = rec
                        ap = _ap(curve)
                        result.ap[cls][s][name_m]["R40"][diff] = ap["R40"]
                        result.ap[cls][s][name_m]["R11"][diff] = ap["R11"]
    result.seconds = time.perf_counter() - t0
    return result


def _label_ids(folder: Path) -> list[str]:
    """The stems of ``folder``'s ``*.txt`` files, sorted (``Path.glob`` made one Path per file: 4x slower)."""
    return sorted(n[:-4] if n != ".txt" else n for n in os.listdir(folder) if n.endswith(".txt"))


def _paths(folder: str | Path, ids: Sequence[str]) -> list[str]:
    """``<folder>/<id>.txt`` for every id, as ``os.path.join`` spells them (one join, then concatenation)."""
    prefix = os.path.join(folder, "")
    return [f"{prefix}{i}.txt" for i in ids]


def read_folder(
    folder: str | Path, ids: Iterable[str], *, results: bool, missing_ok: bool
) -> tuple[dict[str, LabelArrays], list[str]]:
    """Read ``<folder>/<id>.txt`` for every id as :class:`LabelArrays`; returns them and the missing ids.

    ``results=True`` reads result files (a 16th score field is required). Missing files are an error
    unless ``missing_ok``. All files are parsed at once (:func:`~monocd.data.label_files.read_label_files`);
    the first bad one raises the error :func:`~monocd.data.kitti.read_label` would.
    """
    ids = list(ids)
    base = os.fspath(Path(folder))
    labels = read_label_files(_paths(base, ids), require_score=results)
    err = labels.first_error(missing_ok=missing_ok)
    if err is not None:
        raise err
    out = {i: a for i, a, ok in zip(ids, labels.frames, labels.found) if ok}
    missing = [i for i, ok in zip(ids, labels.found) if not ok]
    return out, missing


def evaluate_folders(
    gt_dir: str | Path,
    pred_dir: str | Path,
    split_ids: Sequence[str] | None = None,
    classes: Sequence[str] = CLASSES,
    *,
    metrics: Sequence[str] = METRICS,
    settings: Sequence[str] = SETTINGS,
    overlaps: Mapping[str, Mapping[str, float]] = OVERLAPS,
    sampling: str = "devkit",
    check_ground_truth: Callable[[LabelFiles], None] | None = None,
) -> KittiEvalResult:
    """Score a folder of KITTI result files (``<id>.txt``, 16 fields with the score) against ``label_2``.

    The frames are ``split_ids`` when given (their ground-truth files must exist; result files of other
    frames are not read), else every ``*.txt`` of ``gt_dir`` (then a result file without ground truth is
    an error). A frame without a result file has no detections; the count of such frames is added to
    ``flags``. ``sampling`` as in :func:`evaluate`. A malformed result line raises
    :class:`~monocd.errors.FileFormatError` naming file and line. ``check_ground_truth`` is called with the
    parsed ground-truth files (any type allowed) before anything else uses them, e.g. the label check of
    ``monocd eval`` (:func:`monocd.data.check.check_label_files`), so the files are parsed only once.
    """
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    for p, what in ((gt_dir, "ground-truth"), (pred_dir, "prediction")):
        if not p.is_dir():
            raise MonocdError(f"{p}: {what} folder not found")
    extra: list[str] = []
    if split_ids is None:
        ids = _label_ids(gt_dir)
        if not ids:
            raise MonocdError(f"{gt_dir}: no label files (*.txt)")
        known = set(ids)
        extra = [i for i in _label_ids(pred_dir) if i not in known]
    else:
        ids = list(dict.fromkeys(split_ids))
    _check_options(classes, metrics=metrics, settings=settings, overlaps=overlaps, sampling=sampling)
    gt_files = read_label_files(_paths(gt_dir, ids), known_types=None)
    if check_ground_truth is not None:
        check_ground_truth(gt_files)
    if extra:
        raise MonocdError(f"{pred_dir}: {len(extra)} result file(s) have no ground truth in {gt_dir}, "
                          f"e.g. {extra[0]}.txt (pass a split to evaluate a subset)")
    err = gt_files.first_error(narrow_types=KITTI_TYPES)
    if err is None:
        dt_files = read_label_files(_paths(pred_dir, ids), require_score=True)
        err = dt_files.first_error(missing_ok=True)
    if err is not None:
        raise err
    missing = [i for i, ok in zip(ids, dt_files.found) if not ok]
    t0 = time.perf_counter()
    result = _evaluate_flat(_flat_of(gt_files), _flat_of(dt_files), len(ids), classes, metrics=metrics,
                            settings=settings, overlaps=overlaps, sampling=sampling, t0=t0)
    if missing:
        result.flags.append(f"{len(missing)} of {len(ids)} frames have no result file (no detections), "
                            f"e.g. {missing[0]}")
    return result


def ap_summary(result: KittiEvalResult, cls: str = "Car", metric: str = "3d", setting: str = "strict",
               recall: str = "R40") -> dict[str, float]:
    """``{difficulty: AP}`` of one line of the table (e.g. Car 3D AP|R40 at 0.7), for logs."""
    return dict(result.ap[cls][setting][metric][recall])
