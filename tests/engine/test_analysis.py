"""The report pipeline's numbers on constructed cases with known answers: ``depth_metrics`` (Table 3
quantities), ``rebuild_objects`` (a detection moved along its ray) and ``flip_and_score`` (the flip
experiment's AP)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monocd.data.kitti import KittiObject, objects_to_arrays
from monocd.engine.analysis import flip_and_score, rebuild_objects
from monocd.engine.inference import BranchRecords, DetectionRecords, SplitPredictions, depth_metrics

P2 = np.array([[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 180.0, -0.3], [0.0, 0.0, 1.0, 0.005]])
BRANCHES = ("direct", "key_center", "key_02", "key_13", "comp_center", "comp_02", "comp_13")


def test_depth_metrics_by_hand():
    z = np.array([10.0, 20.0, 30.0, 40.0])
    err = np.array([  # per object, per branch: z - z*
        [1.0, -1.0, 2.0, 0.0, -2.0, 1.0, 0.5],
        [-2.0, -1.0, 1.0, 1.0, 3.0, -1.0, -0.5],
        [0.5, 0.5, -0.5, -1.0, -1.0, 0.0, 2.0],
        [-1.0, 2.0, 1.0, 1.0, -1.0, 1.0, -1.0],
    ])
    rec = BranchRecords(branches=BRANCHES, depths=z[:, None] + err, sigmas=np.ones((4, 7)),
                        depth=z + np.array([0.2, -0.4, 0.0, 0.6]), z_true=z,
                        y_glo=np.array([1.6, 1.7, 1.5, 1.9]), y_true=np.array([1.65, 1.65, 1.65, 1.65]))
    m = depth_metrics(rec)
    assert m["objects"] == 4
    assert m["combined_mae"] == pytest.approx((0.2 + 0.4 + 0.0 + 0.6) / 4)
    assert m["direct_mae"] == pytest.approx((1 + 2 + 0.5 + 1) / 4)
    assert m["comp_center_mae"] == pytest.approx((2 + 3 + 1 + 1) / 4)
    assert m["key_13_mae"] == pytest.approx((0 + 1 + 1 + 1) / 4)
    # ESOP vs direct (strict opposite signs): comp_center opposite in objects 0, 1, 2 -> 75 %
    assert m["esop_comp_center"] == pytest.approx(75.0)
    assert m["esop_key_center"] == pytest.approx(50.0)  # objects 0 and 3
    assert m["esop_key_13"] == pytest.approx(75.0)  # object 0 exact: never opposite; 1, 2, 3 opposite
    assert m["esop_comp_02"] == pytest.approx(25.0)  # object 3 only; object 2 exact
    assert m["cs"] == pytest.approx(75.0 / 1.75)
    assert m["y_glo_mae"] == pytest.approx((0.05 + 0.05 + 0.15 + 0.25) / 4)
    # the baseline (4 branches): CS of the keypoint centre depth vs direct, no y_glo
    base = BranchRecords(branches=BRANCHES[:4], depths=rec.depths[:, :4], sigmas=rec.sigmas[:, :4],
                         depth=rec.depth, z_true=z, y_glo=np.full(4, np.nan), y_true=rec.y_true)
    mb = depth_metrics(base)
    assert mb["cs"] == pytest.approx(50.0 / ((1 + 1 + 0.5 + 2) / 4))
    assert "y_glo_mae" not in mb
    assert depth_metrics(None) == {"objects": 0}


# -- flip experiment ------------------------------------------------------------------------------------------
def _project(X):
    p = P2 @ np.append(X, 1.0)
    return p[:2] / p[2]


def car(x, z, ry, h=1.5, w=1.6, l=3.9, y=1.65):
    """A fully visible, unoccluded car: label with its true 2D box (height > 40 px: easy and moderate)."""
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for dx, dz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        for dy in (0.0, -h):
            pts.append(_project(np.array([x + c * dx + s * dz, y + dy, z - s * dx + c * dz])))
    pts = np.array(pts)
    box = (*pts.min(0), *pts.max(0))
    alpha = ry - math.atan2(x, z)
    return KittiObject("Car", 0.0, 0, alpha, tuple(map(float, box)), (h, w, l), (x, y, z), ry)


FRAMES = {"a": [car(-6.0, 12.0, 0.3), car(0.0, 15.0, -1.2), car(5.0, 18.0, 2.0), car(-2.0, 25.0, 0.0)],
          "b": [car(-5.0, 14.0, 1.0), car(1.0, 11.0, 0.1), car(6.0, 20.0, -2.5), car(2.0, 30.0, -0.4)]}
ERR = 5.0  # metres: a flipped car moves 2 * 5 m along its ray, no overlap with any car left


def predictions(scores):
    """Detections = the ground truth, with 2 branches: z* + ERR and z* - ERR at equal sigmas (the
    combined depth is exact); ``z_match`` = z*."""
    frames, start = {}, 0
    for fid, objs in FRAMES.items():
        n = len(objs)
        z = np.array([o.location[2] for o in objs])
        frames[fid] = DetectionRecords(
            cls=np.zeros(n, int), score=np.asarray(scores[start:start + n], float), heat=np.ones(n),
            box2d=np.array([o.box2d for o in objs]), dims=np.array([o.dims for o in objs]),
            location=np.array([o.location for o in objs]), alpha=np.array([o.alpha for o in objs]),
            depths=np.stack([z + ERR, z - ERR], -1), sigmas=np.ones((n, 2)), z_match=z, P2=P2)
        start += n
    return SplitPredictions(detections={}, records=None, horizons={}, frames=frames)


GT = {fid: objects_to_arrays(objs) for fid, objs in FRAMES.items()}
METRIC = "Car/strict/3d/R40/moderate"


def test_rebuild_objects_moves_the_centre_along_its_ray():
    rec = predictions(np.linspace(0.9, 0.2, 8)).frames["a"]
    same = rebuild_objects(rec, rec.z_match, ("Car",))
    np.testing.assert_allclose(same.location, rec.location, atol=1e-9)
    np.testing.assert_allclose(same.ry, [o.ry for o in FRAMES["a"]], atol=1e-9)
    # new depth z' for the box centre (x, y - h/2, z): it stays on the ray through its pixel, so
    # x' = (u (z' + tz) - tx - cx z') / fx and y' likewise; the yaw follows: ry' = alpha + atan2(x', z')
    new_z = rec.z_match + np.array([2.0, -3.0, 1.0, 4.0])
    moved = rebuild_objects(rec, new_z, ("Car",))
    for i, o in enumerate(FRAMES["a"]):
        h = o.dims[0]
        u, v = _project(np.array([o.location[0], o.location[1] - h / 2, o.location[2]]))
        zz = new_z[i]
        x = (u * (zz + P2[2, 3]) - P2[0, 3] - P2[0, 2] * zz) / P2[0, 0]
        y = (v * (zz + P2[2, 3]) - P2[1, 3] - P2[1, 2] * zz) / P2[1, 1]
        np.testing.assert_allclose(moved.location[i], [x, y + h / 2, zz], atol=1e-9)
        ry = (o.alpha + math.atan2(x, zz) + math.pi) % (2 * math.pi) - math.pi
        assert moved.ry[i] == pytest.approx(ry, abs=1e-9)
    assert list(moved.score) == pytest.approx(list(rec.score))


def test_flip_and_score_known_aps():
    # sampling "recall": R40 point k uses the ceil(k n / 40)-th best true positive (the devkit's own
    # sampling caps a perfect set of 8 at 7 / 40)
    n = 8
    seed = 3
    # the flip draws round(f n) objects by np.random.default_rng(seed).permutation(n)
    flipped = np.zeros(n, bool)
    flipped[np.random.default_rng(seed).permutation(n)[:4]] = True
    # unflipped cars score higher than the flipped ones, so precision is 1 up to recall 0.5
    scores = np.where(flipped, 0.3, 0.9) - 0.01 * np.arange(n)
    preds = predictions(scores)
    classes = ("Car",)
    # no flip, or both branches flipped: the combined depth stays exact -> AP 100
    assert flip_and_score(preds, GT, classes, [0, 1], 0.0, seed, METRIC, sampling="recall") == pytest.approx(100.0)
    assert flip_and_score(preds, GT, classes, [0, 1], 1.0, seed, METRIC, sampling="recall") == pytest.approx(100.0)
    assert flip_and_score(preds, GT, classes, [], 1.0, seed, METRIC, sampling="recall") == pytest.approx(100.0)
    # one branch flipped for every car: all combined depths off by ERR -> no true positive
    assert flip_and_score(preds, GT, classes, [0], 1.0, seed, METRIC, sampling="recall") == pytest.approx(0.0)
    # half of them: 4 of 8 cars found with precision 1, then only false positives -> R40 AP = 20 / 40
    assert flip_and_score(preds, GT, classes, [1], 0.5, seed, METRIC, sampling="recall") == pytest.approx(50.0)
    # the other half scored higher instead: the same 4 true positives rank below 4 false positives;
    # R40 precision at recall r <= 0.5 is then 4 / 8 -> AP = 20 / 40 * 50
    preds_low = predictions(np.where(flipped, 0.9, 0.3) - 0.01 * np.arange(n))
    assert flip_and_score(preds_low, GT, classes, [1], 0.5, seed, METRIC, sampling="recall") == pytest.approx(25.0)
