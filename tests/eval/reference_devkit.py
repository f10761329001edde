"""A literal, loop-by-loop transcription of the devkit's documented rules, one frame and one object at a time.

Slow on purpose: it is the oracle for the vectorised :mod:`monocd.eval.kitti` (same rules, no cleverness).
Overlaps come from :mod:`monocd.eval.iou`, tested separately against shapely.
"""

from __future__ import annotations

import math

import numpy as np

from monocd.data.kitti import LabelArrays
from monocd.eval.iou import bev_iou, box2d_overlap_pairs, iou2d, iou3d

MIN_HEIGHT = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
NO_DETECTION = -10000000.0


def _overlaps(metric: str, det: LabelArrays, gt: LabelArrays) -> np.ndarray:
    """[n_det, n_gt]"""
    if metric == "bbox":
        return iou2d(det.box2d, gt.box2d)
    if metric == "bev":
        d = np.c_[det.location[:, 0], det.location[:, 2], det.dims[:, 1], det.dims[:, 2], det.ry]
        g = np.c_[gt.location[:, 0], gt.location[:, 2], gt.dims[:, 1], gt.dims[:, 2], gt.ry]
        return bev_iou(d, g)
    d = np.c_[det.location, det.dims, det.ry]
    g = np.c_[gt.location, gt.dims, gt.ry]
    return iou3d(d, g)


def _clean(cls: str, gt: LabelArrays, det: LabelArrays, difficulty: int):
    ignored_gt, dc, ignored_det = [], [], []
    n_gt = 0
    for i in range(len(gt)):
        height = gt.box2d[i, 3] - gt.box2d[i, 1]
        t = gt.types[i].lower()
        if t == cls.lower():
            valid = 1
        elif (cls == "Pedestrian" and t == "person_sitting") or (cls == "Car" and t == "van"):
            valid = 0
        else:
            valid = -1
        ignore = (gt.occluded[i] > MAX_OCCLUSION[difficulty] or gt.truncated[i] > MAX_TRUNCATION[difficulty]
                  or height <= MIN_HEIGHT[difficulty])
        if valid == 1 and not ignore:
            ignored_gt.append(0)
            n_gt += 1
        elif valid == 0 or (ignore and valid == 1):
            ignored_gt.append(1)
        else:
            ignored_gt.append(-1)
    for i in range(len(gt)):
        if gt.types[i].lower() == "dontcare":
            dc.append(i)
    for j in range(len(det)):
        valid = 1 if det.types[j].lower() == cls.lower() else -1
        height = int(abs(det.box2d[j, 1] - det.box2d[j, 3]))
        if height < MIN_HEIGHT[difficulty]:
            ignored_det.append(1)
        elif valid == 1:
            ignored_det.append(0)
        else:
            ignored_det.append(-1)
    return ignored_gt, dc, ignored_det, n_gt


def _statistics(gt, det, dc, ignored_gt, ignored_det, overlap, thr_overlap, metric, compute_fp, thresh=0.0):
    tp = fp = fn = 0
    v, delta = [], []
    assigned = [False] * len(det)
    ignored_thr = [compute_fp and det.score[j] < thresh for j in range(len(det))]
    for i in range(len(gt)):
        if ignored_gt[i] == -1:
            continue
        det_idx, valid_detection, max_iou, assigned_ignored = -1, NO_DETECTION, 0.0, False
        for j in range(len(det)):
            if ignored_det[j] == -1 or assigned[j] or ignored_thr[j]:
                continue
            o = overlap[j, i]
            if not compute_fp and o > thr_overlap and det.score[j] > valid_detection:
                det_idx, valid_detection = j, det.score[j]
            elif compute_fp and o > thr_overlap and (o > max_iou or assigned_ignored) and ignored_det[j] == 0:
                max_iou, det_idx, valid_detection, assigned_ignored = o, j, 1.0, False
            elif compute_fp and o > thr_overlap and valid_detection == NO_DETECTION and ignored_det[j] == 1:
                det_idx, valid_detection, assigned_ignored = j, 1.0, True
        if valid_detection == NO_DETECTION and ignored_gt[i] == 0:
            fn += 1
        elif valid_detection != NO_DETECTION and (ignored_gt[i] == 1 or ignored_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid_detection != NO_DETECTION:
            tp += 1
            v.append(det.score[det_idx])
            delta.append(gt.alpha[i] - det.alpha[det_idx])
            assigned[det_idx] = True
    similarity = 0.0
    if compute_fp:
        for j in range(len(det)):
            if not (assigned[j] or ignored_det[j] == -1 or ignored_det[j] == 1 or ignored_thr[j]):
                fp += 1
        nstuff = 0
        if metric == "bbox":
            for i in dc:
                for j in range(len(det)):
                    if assigned[j] or ignored_det[j] in (-1, 1) or ignored_thr[j]:
                        continue
                    o = box2d_overlap_pairs(det.box2d[j:j + 1], gt.box2d[i:i + 1], "a")[0]
                    if o > thr_overlap:
                        assigned[j] = True
                        nstuff += 1
        fp -= nstuff
        similarity = sum((1.0 + math.cos(d)) / 2.0 for d in delta)
    return tp, fp, fn, v, similarity


def _get_thresholds(v, n_gt):
    v = sorted(v, reverse=True)
    t, current = [], 0.0
    for i in range(len(v)):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < len(v) - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < len(v) - 1:
            continue
        t.append(v[i])
        current += 1.0 / 40.0
    return t


def reference_curves(gt_frames, dt_frames, cls, metric, thr_overlap, difficulty):
    """(precision [41], aos [41]) after the monotone filter, for one class / metric / difficulty."""
    frames = []
    n_gt_total, v = 0, []
    for gt, det in zip(gt_frames, dt_frames):
        ig, dc, idet, n_gt = _clean(cls, gt, det, difficulty)
        n_gt_total += n_gt
        ov = _overlaps(metric, det, gt) if len(det) and len(gt) else np.zeros((len(det), len(gt)))
        frames.append((gt, det, dc, ig, idet, ov))
        v += _statistics(gt, det, dc, ig, idet, ov, thr_overlap, metric, False)[3]
    thresholds = _get_thresholds(v, n_gt_total) if n_gt_total else []
    tp = np.zeros(len(thresholds))
    fp = np.zeros(len(thresholds))
    sim = np.zeros(len(thresholds))
    for gt, det, dc, ig, idet, ov in frames:
        for k, th in enumerate(thresholds):
            a, b, _, _, s = _statistics(gt, det, dc, ig, idet, ov, thr_overlap, metric, True, th)
            tp[k] += a
            fp[k] += b
            sim[k] += s
    prec = np.zeros(41)
    aos = np.zeros(41)
    for k in range(len(thresholds)):
        prec[k] = tp[k] / (tp[k] + fp[k]) if tp[k] + fp[k] > 0 else 0.0
        aos[k] = sim[k] / (tp[k] + fp[k]) if tp[k] + fp[k] > 0 else 0.0
    for k in range(len(thresholds)):
        prec[k] = prec[k:].max()
        aos[k] = aos[k:].max()
    return prec, aos
