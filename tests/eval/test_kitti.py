"""The vectorised evaluator (monocd.eval.kitti) against a literal transcription of the devkit rules, plus hand-made
frames; then ``evaluate``'s errors, flags and exact limits, its helpers and the folder reader, each by hand in a
section of its own."""

from __future__ import annotations

import json
import math
import re
import time
import warnings

import numpy as np
import pytest

from monocd.data.kitti import LabelArrays
from monocd.errors import FileFormatError, MonocdError
from monocd.eval.kitti import (
    DIFFICULTIES,
    METRICS,
    OVERLAPS,
    OVERLAPS_2D_STRICT,
    KittiEvalResult,
    _flatten,
    _per_metric,
    _recall_thresholds,
    _steps,
    _thresholds,
    ap_summary,
    evaluate,
    evaluate_folders,
    read_folder,
)
from tests.eval.reference_devkit import _get_thresholds, reference_curves

TYPES_GT = ["Car", "Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person_sitting", "Cyclist", "Truck",
            "DontCare"]


def arrays(types, box2d, dims=None, loc=None, ry=None, alpha=None, trunc=None, occ=None, score=None):
    n = len(types)
    return LabelArrays(
        types=list(types),
        truncated=np.zeros(n) if trunc is None else np.asarray(trunc, float),
        occluded=np.zeros(n, np.int64) if occ is None else np.asarray(occ, np.int64),
        alpha=np.zeros(n) if alpha is None else np.asarray(alpha, float),
        box2d=np.asarray(box2d, float).reshape(n, 4),
        dims=np.tile([1.5, 1.6, 3.9], (n, 1)) if dims is None else np.asarray(dims, float).reshape(n, 3),
        location=(np.c_[np.arange(n) * 5.0, np.full(n, 1.6), np.full(n, 20.0)] if loc is None
                  else np.asarray(loc, float).reshape(n, 3)),
        ry=np.zeros(n) if ry is None else np.asarray(ry, float),
        score=np.ones(n) if score is None else np.asarray(score, float),
    )


def random_set(seed: int, n_frames: int = 16):
    """Crowded random frames: competing detections, ties, neighbour classes, DontCare, size boundaries."""
    rng = np.random.default_rng(seed)
    gts, dts = [], []
    for _ in range(n_frames):
        n = rng.integers(0, 9)
        types = list(rng.choice(TYPES_GT, n))
        c = rng.uniform([300, 150], [340, 170], (n, 2))
        hgt = rng.choice([24.5, 25.0, 30.0, 39.99, 40.0, 41.0, 60.0, 60.0, 60.0, 60.0], n)
        box = np.c_[c[:, 0], c[:, 1], c[:, 0] + rng.uniform(20, 60, n), c[:, 1] + hgt]
        loc = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(1.4, 1.8, n), rng.uniform(19, 23, n)]
        dims = np.c_[rng.uniform(1.3, 1.7, n), rng.uniform(1.4, 1.8, n), rng.uniform(3, 4.5, n)]
        ry = rng.uniform(-np.pi, np.pi, n)
        gt = arrays(types, box, dims, loc, ry, alpha=rng.uniform(-np.pi, np.pi, n),
                    trunc=rng.choice([0.0, 0.0, 0.0, 0.15, 0.2, 0.3, 0.4, 0.6], n),
                    occ=rng.choice([0, 0, 0, 1, 2, 3], n))
        # detections: jittered copies (some twice), class swaps, and free false positives
        src = rng.integers(0, max(n, 1), rng.integers(0, 2 * n + 3)) if n else np.zeros(0, int)
        m = len(src)
        k = rng.integers(0, 3)
        dt_types = [rng.choice(["Car", "Pedestrian", "Cyclist"]) if (rng.uniform() < 0.2 or not n)
                    else ("Car" if types[s] in ("Van", "Truck") else
                          "Pedestrian" if types[s] in ("Person_sitting", "DontCare") else types[s])
                    for s in src] + list(rng.choice(["Car", "Pedestrian", "Cyclist"], k))
        if n:
            dbox = box[src] + rng.normal(0, 2.5, (m, 4))
            dloc = loc[src] + rng.normal(0, 0.2, (m, 3))
            ddims = dims[src] * rng.uniform(0.85, 1.15, (m, 3))
            dry = ry[src] + rng.normal(0, 0.3, m)
        else:
            dbox, dloc, ddims, dry = np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        fb = rng.uniform(300, 360, (k, 2))
        dbox = np.r_[dbox, np.c_[fb, fb + rng.uniform(20, 50, (k, 2))]]
        dloc = np.r_[dloc, np.c_[rng.uniform(-2, 2, k), np.full(k, 1.6), rng.uniform(18, 24, k)]]
        ddims = np.r_[ddims, np.tile([1.5, 1.6, 3.9], (k, 1))]
        dry = np.r_[dry, rng.uniform(-3, 3, k)]
        score = rng.choice([0.2, 0.5, 0.5, 0.7, 0.9, 0.95], m + k)  # ties on purpose
        dts.append(arrays(dt_types, dbox, ddims, dloc, dry, alpha=rng.uniform(-np.pi, np.pi, m + k),
                          score=score))
        gts.append(gt)
    return gts, dts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equals_literal_devkit(seed):
    gts, dts = random_set(seed)
    gt = {f"{i:06d}": a for i, a in enumerate(gts)}
    dt = {f"{i:06d}": a for i, a in enumerate(dts)}
    res = evaluate(gt, dt)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        for setting in ("strict", "loose"):
            thr = OVERLAPS[setting][cls]
            for metric in ("bbox", "bev", "3d"):
                for k, diff in enumerate(DIFFICULTIES):
                    prec, aos = reference_curves(gts, dts, cls, metric, thr, k)
                    np.testing.assert_allclose(res.precision[cls][setting][metric][diff], prec, atol=1e-12,
                                               err_msg=f"{cls} {setting} {metric} {diff}")
                    if metric == "bbox":
                        np.testing.assert_allclose(res.precision[cls][setting]["aos"][diff], aos, atol=1e-12)


def test_reference_comparison_is_not_trivial(monkeypatch):
    """The random sets exercise real curves and competing objects (ordered matching steps)."""
    import monocd.eval.kitti as kitti

    n_steps = []
    steps = kitti._steps
    monkeypatch.setattr(kitti, "_steps", lambda *a: n_steps.append(len(steps(*a)[1])) or steps(*a))
    gts, dts = random_set(0)
    evaluate({str(i): a for i, a in enumerate(gts)}, {str(i): a for i, a in enumerate(dts)})
    assert max(n_steps) >= 3
    points = [(reference_curves(gts, dts, "Car", m, 0.5, 1)[0] > 0).sum() for m in ("bbox", "bev", "3d")]
    assert min(points) >= 3


def easy_objects(n: int, cls: str = "Car", height: float = 50.0):
    """n easy objects, one per frame, 3D boxes at distinct places."""
    gt = {}
    for i in range(n):
        gt[f"{i:06d}"] = arrays([cls], [[100, 100, 150, 100 + height]], loc=[[i * 0.1, 1.6, 20 + i]],
                                ry=[0.3 * i], alpha=[0.1 * i])
    return gt


def test_perfect_detector_scores_100_everywhere():
    gt = {}
    for i in range(45):
        types = ["Car", "Pedestrian", "Cyclist", "DontCare"]
        box = [[100, 100, 200, 160], [300, 100, 330, 170], [400, 100, 440, 160], [600, 100, 640, 130]]
        loc = [[-4, 1.6, 20 + i], [0, 1.6, 15], [4, 1.6, 25], [-1000, -1000, -1000]]
        gt[f"{i:06d}"] = arrays(types, box, loc=loc, ry=[0.1 * i, 1.0, -2.0, -10],
                                alpha=[0.5, -0.5, 2.0, -10])
    dt = {k: arrays(v.types[:3], v.box2d[:3], v.dims[:3], v.location[:3], v.ry[:3], v.alpha[:3])
          for k, v in gt.items()}
    res = evaluate(gt, dt)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        for s in ("strict", "loose"):
            for m in METRICS:
                for r in ("R40", "R11"):
                    for d in DIFFICULTIES:
                        assert res.ap[cls][s][m][r][d] == pytest.approx(100.0), (cls, s, m, r, d)
    # the ground truth itself as detections (identical boxes, DontCare rows included) also gives 100
    res2 = evaluate(gt, gt)
    assert res2.ap["Car"]["strict"]["3d"]["R40"]["moderate"] == pytest.approx(100.0)
    assert res2.ap["Car"]["strict"]["bev"]["R40"]["moderate"] == pytest.approx(100.0)


def test_no_detections_give_zero_and_a_flag():
    gt = easy_objects(45)
    res = evaluate(gt, {})
    assert all(v == 0 for s in res.ap["Car"].values() for m in s.values() for r in m.values()
               for v in r.values())
    assert any("Car: no detections" in f for f in res.flags)
    assert res.num_gt["Car"] == {"easy": 45, "moderate": 45, "hard": 45}


def test_small_set_devkit_sampling_and_recall_sampling():
    """With n < 41 objects the devkit's sampling has n curve points; 'recall' sampling gives 100."""
    gt = easy_objects(10)
    res = evaluate(gt, gt, classes=("Car",))
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100 * 9 / 40)
    assert res.ap["Car"]["strict"]["3d"]["R11"]["easy"] == pytest.approx(100 * 3 / 11)
    assert any("only 10 valid" in f for f in res.flags)
    res = evaluate(gt, gt, classes=("Car",), sampling="recall")
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)


def test_one_false_positive_above_every_true_positive():
    n = 41
    gt = easy_objects(n)
    dt = {k: arrays(["Car"], v.box2d, v.dims, v.location, v.ry, v.alpha, score=[0.5 - 0.01 * i])
          for i, (k, v) in enumerate(gt.items())}
    # a false positive in frame 0 scoring above everything, far from every object
    f0 = gt["000000"]
    dt["000000"] = arrays(["Car", "Car"], [f0.box2d[0], [700, 100, 760, 160]],
                          loc=[f0.location[0], [10, 1.6, 50]], ry=[f0.ry[0], 0], alpha=[f0.alpha[0], 0],
                          score=[0.5, 0.99])
    res = evaluate(gt, dt, classes=("Car",))
    # precision at threshold k is tp_k / (tp_k + 1), increasing; the monotone filter lifts every point to
    # the last one, n / (n + 1)
    for m in ("bbox", "bev", "3d"):
        for r in ("R40", "R11"):
            assert res.ap["Car"]["strict"][m][r]["easy"] == pytest.approx(100 * n / (n + 1))


def test_dontcare_absorbs_a_2d_false_positive_only():
    n = 41
    gt = easy_objects(n)
    f0 = gt["000000"]
    gt["000000"] = arrays(["Car", "DontCare"], [f0.box2d[0], [690, 90, 800, 200]],
                          loc=[f0.location[0], [-1000, -1000, -1000]], dims=[f0.dims[0], [-1, -1, -1]],
                          ry=[f0.ry[0], -10], alpha=[f0.alpha[0], -10])
    dt = {k: arrays(["Car"], v.box2d[:1], v.dims[:1], v.location[:1], v.ry[:1], v.alpha[:1], score=[0.5])
          for k, v in gt.items()}
    dt["000000"] = arrays(["Car", "Car"], [f0.box2d[0], [700, 100, 760, 160]],
                          loc=[f0.location[0], [10, 1.6, 50]], ry=[f0.ry[0], 0], alpha=[f0.alpha[0], 0],
                          score=[0.5, 0.99])
    res = evaluate(gt, dt, classes=("Car",))
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100 * n / (n + 1))


def test_neighbour_class_is_ignored_not_counted():
    n = 41
    gt = easy_objects(n)
    f0 = gt["000000"]
    van = [[400, 100, 460, 170]]
    gt["000000"] = arrays(["Car", "Van", "Truck"], [f0.box2d[0], van[0], [800, 100, 900, 180]],
                          loc=[f0.location[0], [5, 1.6, 30], [-6, 1.6, 40]], ry=[f0.ry[0], 0, 0])
    dt = {k: arrays(["Car"], v.box2d[:1], v.dims[:1], v.location[:1], v.ry[:1], v.alpha[:1], score=[0.5])
          for k, v in gt.items()}
    # a Car detection on the Van (ignored: not a FP), nothing on the Truck (not a miss)
    dt["000000"] = arrays(["Car", "Car"], [f0.box2d[0], van[0]], loc=[f0.location[0], [5, 1.6, 30]],
                          ry=[f0.ry[0], 0], alpha=[f0.alpha[0], 0], score=[0.5, 0.9])
    res = evaluate(gt, dt, classes=("Car",))
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)
    assert res.num_gt["Car"]["easy"] == n
    # the same detection on the Truck is a false positive
    dt["000000"] = arrays(["Car", "Car"], [f0.box2d[0], [800, 100, 900, 180]],
                          loc=[f0.location[0], [-6, 1.6, 40]], ry=[f0.ry[0], 0], alpha=[f0.alpha[0], 0],
                          score=[0.5, 0.9])
    res = evaluate(gt, dt, classes=("Car",))
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100 * n / (n + 1))


@pytest.mark.parametrize(("field", "value", "easy", "moderate"), [
    ("height", 40.0, 0, 1), ("height", 40.01, 1, 1), ("height", 39.99, 0, 1), ("height", 25.0, 0, 0),
    ("trunc", 0.15, 1, 1), ("trunc", 0.16, 0, 1), ("trunc", 0.30, 0, 1), ("trunc", 0.31, 0, 0),
    ("occ", 0, 1, 1), ("occ", 1, 0, 1), ("occ", 2, 0, 0),
])
def test_difficulty_boundaries(field, value, easy, moderate):
    h = value if field == "height" else 50.0
    gt = {"0": arrays(["Car"], [[100, 100.0, 150, 100.0 + h]], trunc=[value if field == "trunc" else 0.0],
                      occ=[value if field == "occ" else 0])}
    res = evaluate(gt, {}, classes=("Car",))
    assert res.num_gt["Car"]["easy"] == easy
    assert res.num_gt["Car"]["moderate"] == moderate


def test_detection_below_min_height_is_ignored():
    """A 39 px detection of a 41 px object: ignored for easy (neither TP nor FP), a TP for moderate."""
    n = 41
    gt = {f"{i}": arrays(["Car"], [[100, 100, 150, 141]], loc=[[0, 1.6, 20 + i]]) for i in range(n)}
    dt = {f"{i}": arrays(["Car"], [[100, 101, 150, 140]], loc=[[0, 1.6, 20 + i]]) for i in range(n)}
    res = evaluate(gt, dt, classes=("Car",))
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == 0.0
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["moderate"] == pytest.approx(100.0)


def test_r40_and_r11_from_the_same_curve_and_aos():
    gts, dts = random_set(5, 30)
    gt = {str(i): a for i, a in enumerate(gts)}
    dt = {str(i): a for i, a in enumerate(dts)}
    res = evaluate(gt, dt, classes=("Car",))
    for m in METRICS:
        curve = res.precision["Car"]["loose"][m]["moderate"]
        assert np.all(np.diff(curve) <= 0)
        assert res.ap["Car"]["loose"][m]["R40"]["moderate"] == pytest.approx(curve[1:].mean() * 100)
        assert res.ap["Car"]["loose"][m]["R11"]["moderate"] == pytest.approx(curve[::4].mean() * 100)
    assert np.all(res.precision["Car"]["loose"]["aos"]["moderate"]
                  <= res.precision["Car"]["loose"]["bbox"]["moderate"] + 1e-12)


def test_aos_equals_ap_with_exact_alpha_and_half_with_right_angle_error():
    gt = easy_objects(45)
    res = evaluate(gt, gt, classes=("Car",))
    strict = res.ap["Car"]["strict"]
    assert strict["aos"]["R40"]["easy"] == pytest.approx(strict["bbox"]["R40"]["easy"])
    dt = {k: arrays(v.types, v.box2d, v.dims, v.location, v.ry, v.alpha + np.pi / 2) for k, v in gt.items()}
    res = evaluate(gt, dt, classes=("Car",))
    assert res.ap["Car"]["strict"]["aos"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)


def test_json_schema():
    gt = easy_objects(3)
    out = json.loads(evaluate(gt, gt).to_json())
    assert set(out) == {"Car", "Pedestrian", "Cyclist", "seconds"}
    assert isinstance(out["seconds"], float)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        assert set(out[cls]) == {"strict", "loose"}
        for s in out[cls].values():
            assert set(s) == {"bbox", "aos", "bev", "3d"}
            for m in s.values():
                assert set(m) == {"R40", "R11"}
                for r in m.values():
                    assert set(r) == {"easy", "moderate", "hard"}
                    assert all(isinstance(v, float) for v in r.values())


def test_bad_arguments():
    gt = easy_objects(2)
    with pytest.raises(MonocdError, match="no ground truth"):
        evaluate(gt, {"999999": gt["000000"]})
    with pytest.raises(MonocdError, match="class"):
        evaluate(gt, gt, classes=("Tram",))
    with pytest.raises(MonocdError, match="metric"):
        evaluate(gt, gt, metrics=("iou",))
    bad = arrays(["Car"], [[100, 100, 150, 150]])
    bad.dims = np.zeros(2)
    with pytest.raises(MonocdError, match="dims"):
        evaluate(gt, {"000000": bad})


def test_per_metric_overlaps_python_tools_table():
    """Loose 3D, strict 2D: a box with 2D IoU ~0.6 is a TP in loose 3D under both tables, but a 2D TP
    only with the issue's loose setting (0.5), not with OVERLAPS_2D_STRICT (0.7)."""
    n = 41
    gt = easy_objects(n)
    dt = {k: arrays(["Car"], v.box2d + [[0, 0, -20, 0]], v.dims, v.location, v.ry, v.alpha)
          for k, v in gt.items()}  # 2D IoU 30/50 = 0.6
    loose = evaluate(gt, dt, classes=("Car",))
    tools = evaluate(gt, dt, classes=("Car",), overlaps=OVERLAPS_2D_STRICT)
    assert loose.ap["Car"]["loose"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert tools.ap["Car"]["loose"]["bbox"]["R40"]["easy"] == 0.0
    assert tools.ap["Car"]["loose"]["3d"]["R40"]["easy"] == pytest.approx(100.0)
    assert tools.overlaps["loose"]["Car"] == {"bbox": 0.7, "bev": 0.5, "3d": 0.5}
    assert "Car AP_R40@0.70, 0.50, 0.50 (loose):" in tools.format_table()
    with pytest.raises(MonocdError, match="lack"):
        evaluate(gt, dt, classes=("Car",), overlaps={"strict": {"Car": {"bbox": 0.7}}}, settings=("strict",))


# ------------------------------------------------------------------------------------------------------------
# evaluate: errors, bookkeeping, metric subsets, curve points, flags and every limit hit exactly.
# Most cases use sampling='recall' on one or two objects, where the curve can be written out point by
# point: with n valid objects point k uses the ceil(k n / 40)-th best true positive, so with n = 1 all 41
# points use the only true positive, and with n = 2 points 0..20 use the best one and 21..40 the second one.
# ------------------------------------------------------------------------------------------------------------
LOC = [0.0, 1.6, 20.0]  # one 3D place for boxes that should overlap completely in 3D
FAR = [10.0, 1.6, 50.0]  # a 3D place far from LOC (no 3D overlap)
ZEROS = np.zeros(41)


def one_point(value: float, n_points: int = 1) -> np.ndarray:
    """A 41-point curve whose first n_points are value and the rest 0."""
    out = np.zeros(41)
    out[:n_points] = value
    return out


def test_error_messages_name_the_bad_argument_and_the_choices():
    """Each error message in full."""
    gt = easy_objects(2)
    with pytest.raises(MonocdError) as e:
        evaluate(gt, gt, sampling="bogus")
    assert str(e.value) == "sampling must be 'devkit' or 'recall', got 'bogus'"
    # four unknown frames: the message counts all four and shows the first three, sorted
    extra = {k: gt["000000"] for k in ("d", "b", "a", "c")}
    with pytest.raises(MonocdError) as e:
        evaluate(gt, extra)
    assert str(e.value) == "4 detection frame(s) have no ground truth, e.g. ['a', 'b', 'c']"
    with pytest.raises(MonocdError) as e:
        evaluate(gt, gt, metrics=("iou",))
    assert str(e.value) == "unknown metric 'iou'; expected some of bbox, aos, bev, 3d"
    with pytest.raises(MonocdError) as e:
        evaluate(gt, gt, settings=("medium",))
    assert str(e.value) == "unknown overlap setting 'medium'; expected some of strict, loose"
    with pytest.raises(MonocdError) as e:
        evaluate(gt, gt, classes=("Tram",), settings=("strict",))
    assert str(e.value) == "no strict overlap threshold for class 'Tram'; known: Car, Pedestrian, Cyclist"
    with pytest.raises(MonocdError) as e:
        evaluate(gt, gt, classes=("Car",), settings=("strict",), overlaps={"strict": {"Car": {"bbox": 0.7}}})
    assert str(e.value) == "strict overlaps of Car lack bev, 3d"


def test_num_frames_and_seconds():
    """``num_frames`` is the number of ground-truth frames (3, one without detections) and seconds is a duration
    measured inside the call (not the sum of two clock readings)."""
    gt = easy_objects(3)
    dt = {k: gt[k] for k in ("000000", "000001")}
    t_a = time.perf_counter()
    res = evaluate(gt, dt, classes=("Car",))
    t_b = time.perf_counter()
    assert res.num_frames == 3
    assert "frames: 3;" in res.format_table()
    assert 0.0 < res.seconds <= t_b - t_a


ALPHA_FLAG = "some detections have alpha = -10 (no orientation): AOS is not meaningful"


def test_alpha_minus_ten_flag_and_aos_computed_anyway():
    """The flag appears exactly when some detection has alpha = -10, with its text; AOS is still computed with
    the 10 rad error."""
    gt = {"0": arrays(["Car"], [[100, 100, 200, 150]], loc=[LOC], alpha=[0.0])}
    good = {"0": arrays(["Car"], [[100, 100, 200, 150]], loc=[LOC], alpha=[0.3], score=[0.5])}
    res = evaluate(gt, good, classes=("Car",), sampling="recall")
    assert ALPHA_FLAG not in res.flags
    # no detections at all: no flag either
    assert ALPHA_FLAG not in evaluate(gt, {}, classes=("Car",), sampling="recall").flags
    bad = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [500, 100, 600, 150]], loc=[LOC, FAR],
                       alpha=[-10.0, 0.0], score=[0.5, 0.1])}
    res = evaluate(gt, bad, classes=("Car",), sampling="recall")
    assert res.flags.count(ALPHA_FLAG) == 1
    # one object, 41 points at score 0.5: the 0.1 detection is below every threshold, so precision 1 and
    # orientation similarity (1 + cos(0 - (-10))) / 2 = (1 + cos 10) / 2 = 0.0804642... at every point
    sim = (1.0 + math.cos(10.0)) / 2.0
    assert sim == pytest.approx(0.0804642, abs=1e-7)
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res.ap["Car"]["strict"]["aos"]["R40"]["easy"] == pytest.approx(100 * sim)
    assert res.ap["Car"]["strict"]["aos"]["R11"]["easy"] == pytest.approx(100 * sim)


def two_cars_one_lifted():
    """Two easy Cars; detection 0 is exact (score 0.9), detection 1 is the same box lifted 0.6 m (score 0.8):
    same 2D box and footprint (BEV IoU 1), vertical overlap 1.5 - 0.6 = 0.9 m, so
    3D IoU = 0.9 / (1.5 + 1.5 - 0.9) = 0.9 / 2.1 = 0.43 < 0.7."""
    box = [[100, 100, 200, 150], [300, 100, 400, 150]]
    loc = [LOC, [5.0, 1.6, 20.0]]
    gt = {"0": arrays(["Car", "Car"], box, loc=loc, alpha=[0.0, 0.0])}
    dt = {"0": arrays(["Car", "Car"], box, loc=[LOC, [5.0, 1.0, 20.0]], alpha=[np.pi / 2, np.pi / 2],
                      score=[0.9, 0.8])}
    return gt, dt


def test_aos_alone_bev_alone_3d_alone():
    """Each metric can be asked for alone (AOS matches on the 2D box without reporting it).

    Two objects, recall sampling: a curve with both TPs is 1 at all 41 points; with only the 0.9 TP it is
    1 at points 0..20 (threshold 0.9, no FP above it) and 0 at 21..40: R40 = 20/40 = 50, R11 = 6/11
    (points 0, 4, ..., 20). AOS: both TPs with a right-angle error, (1 + cos(pi/2)) / 2 = 0.5 everywhere."""
    gt, dt = two_cars_one_lifted()
    kw = dict(classes=("Car",), settings=("strict",), sampling="recall")
    res = evaluate(gt, dt, metrics=("aos",), **kw)
    assert set(res.ap["Car"]["strict"]) == {"aos"}
    assert set(res.precision["Car"]["strict"]) == {"aos"}
    np.testing.assert_allclose(res.precision["Car"]["strict"]["aos"]["easy"], np.full(41, 0.5), atol=1e-15)
    assert res.ap["Car"]["strict"]["aos"]["R40"]["easy"] == pytest.approx(50.0)
    res = evaluate(gt, dt, metrics=("bev",), **kw)
    assert set(res.ap["Car"]["strict"]) == {"bev"}
    assert res.ap["Car"]["strict"]["bev"]["R40"]["easy"] == pytest.approx(100.0)
    res = evaluate(gt, dt, metrics=("3d",), **kw)
    assert set(res.ap["Car"]["strict"]) == {"3d"}
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["3d"]["easy"], one_point(1.0, 21))
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["strict"]["3d"]["R11"]["easy"] == pytest.approx(100 * 6 / 11)
    res = evaluate(gt, dt, metrics=("aos", "3d"), **kw)
    assert set(res.ap["Car"]["strict"]) == {"aos", "3d"}
    assert res.ap["Car"]["strict"]["aos"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(50.0)


def van_takes_the_valid_detection():
    """A Van and then a Car on the same 2D box [100, 100, 200, 142] (42 px high) and the same 3D box. D1 is a
    39 px Car detection [100, 101, 200, 140] scoring 0.9, D2 the exact box scoring 0.5; 2D IoUs 1 and
    3900 / 4200 = 0.93, 3D IoUs all 1.

    Easy (D1 below 40 px, ignored): the threshold pass gives the Van the highest score (D1) and the Car
    D2, a TP: one threshold, 0.5. At 0.5 the Van takes the valid D2 and the Car is left with the ignored D1:
    tp = 0, fp = 0 (D1 ignored, D2 assigned), fn = 0 (the Car is matched): precision, AOS and recall 0.
    Moderate / hard (D1 valid): at 0.5 the Car gets the other valid detection: tp = 1, fp = 0."""
    box = [[100, 100, 200, 142], [100, 100, 200, 142]]
    gt = {"0": arrays(["Van", "Car"], box, loc=[LOC, LOC], alpha=[0.0, 0.0])}
    dt = {"0": arrays(["Car", "Car"], [[100, 101, 200, 140], [100, 100, 200, 142]], loc=[LOC, LOC],
                      alpha=[0.0, 0.0], score=[0.9, 0.5])}
    return gt, dt


def only_one(diff: str) -> str:
    return (f"Car {diff}: only 1 valid object(s): with the devkit's sampling even a perfect detector scores "
            "AP|R40 0.00 (use sampling 'recall' for small sets)")


def no_tp_no_fp(diff: str, m: str) -> str:
    return f"Car {diff} strict {m}: a curve point with no TP and no FP (precision set to 0)"


def test_point_with_no_tp_and_no_fp_is_zero_and_flagged():
    """The tp + fp = 0 point of van_takes_the_valid_detection has precision, AOS and recall exactly 0 and
    one flag per matched metric; a 2D flag only when a 2D metric was asked for."""
    gt, dt = van_takes_the_valid_detection()
    kw = dict(classes=("Car",), settings=("strict",))
    res = evaluate(gt, dt, metrics=("bbox", "aos", "3d"), **kw)
    assert res.flags == [only_one("easy"), no_tp_no_fp("easy", "bbox"), no_tp_no_fp("easy", "3d"),
                         only_one("moderate"), only_one("hard")]
    for m in ("bbox", "aos", "3d"):
        np.testing.assert_array_equal(res.precision["Car"]["strict"][m]["easy"], ZEROS)
        np.testing.assert_array_equal(res.recall["Car"]["strict"][m]["easy"], ZEROS)
        assert res.ap["Car"]["strict"][m]["R11"]["easy"] == 0.0
        # moderate: one threshold with tp = 1, fp = 0, fn = 0 -> point 0 is 1: R40 = 0, R11 = 1/11
        np.testing.assert_array_equal(res.precision["Car"]["strict"][m]["moderate"], one_point(1.0))
        np.testing.assert_array_equal(res.recall["Car"]["strict"][m]["moderate"], one_point(1.0))
        assert res.ap["Car"]["strict"][m]["R11"]["moderate"] == pytest.approx(100 / 11)
    res = evaluate(gt, dt, metrics=("3d",), **kw)
    assert res.flags == [only_one("easy"), no_tp_no_fp("easy", "3d"), only_one("moderate"), only_one("hard")]


def test_point_with_no_tp_and_no_fp_does_not_divide_by_zero():
    """At the tp + fp = 0 point the precision and AOS are set to 0 without computing 0 / 0
    (which numpy reports as a RuntimeWarning 'invalid value encountered in divide')."""
    gt, dt = van_takes_the_valid_detection()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = evaluate(gt, dt, classes=("Car",), settings=("strict",), metrics=("bbox", "aos"))
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], ZEROS)
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["aos"]["easy"], ZEROS)


def test_recall_at_the_curve_thresholds():
    """Recall = tp / (tp + fn) at each threshold. Devkit sampling; two easy Cars, one detected (score 0.9): one
    threshold, tp = 1, fn = 1, recall 1/2; one Car detected: recall 1/1."""
    gt = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [300, 100, 400, 150]], loc=[LOC, FAR])}
    dt = {"0": arrays(["Car"], [[100, 100, 200, 150]], loc=[LOC], score=[0.9])}
    res = evaluate(gt, dt, classes=("Car",), settings=("strict",))
    for m in ("bbox", "aos", "bev", "3d"):
        np.testing.assert_array_equal(res.recall["Car"]["strict"][m]["easy"], one_point(0.5))
        np.testing.assert_array_equal(res.precision["Car"]["strict"][m]["easy"], one_point(1.0))
    gt = {"0": arrays(["Car"], [[100, 100, 200, 150]], loc=[LOC])}
    res = evaluate(gt, dt, classes=("Car",), settings=("strict",))
    for m in ("bbox", "aos", "bev", "3d"):
        np.testing.assert_array_equal(res.recall["Car"]["strict"][m]["easy"], one_point(1.0))


def test_small_set_and_empty_class_flags():
    """The 'no valid ground truth' flag for n = 0, the 'only n' flag for 0 < n < 41 with devkit sampling only,
    its R40 figure 100 (n - 1) / 40 (n = 10: 22.50, which is what a perfect detector scores)."""
    van = {"0": arrays(["Van"], [[100, 100, 200, 150]], loc=[LOC])}
    res = evaluate(van, {}, classes=("Car",), settings=("strict",))
    assert [f for f in res.flags if "valid" in f] == [
        f"Car {d}: no valid ground truth - every AP is 0" for d in ("easy", "moderate", "hard")]
    gt = easy_objects(10)
    res = evaluate(gt, gt, classes=("Car",), settings=("strict",))
    assert res.flags == [
        f"Car {d}: only 10 valid object(s): with the devkit's sampling even a perfect detector scores "
        "AP|R40 22.50 (use sampling 'recall' for small sets)" for d in ("easy", "moderate", "hard")]
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(22.5)
    assert evaluate(gt, gt, classes=("Car",), settings=("strict",), sampling="recall").flags == []
    gt = easy_objects(41)
    res = evaluate(gt, gt, classes=("Car",), settings=("strict",))
    assert res.flags == []
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)


def test_detection_exactly_40px_is_valid_for_easy():
    """A detection exactly 40 px high is not below the easy minimum, so it is valid: a TP on a 50 px Car
    (2D IoU 40 * 100 / 5000 = 0.8), and a FP when it matches nothing.

    Recall sampling, one object: 41 points at the TP score 0.5. Alone: precision 1 (AP 100); with the
    unmatched 40 px detection scoring 0.9 above it: 1 / (1 + 1) = 0.5 at every point (AP 50)."""
    gt = {"0": arrays(["Car"], [[100, 100, 200, 150]], loc=[LOC])}
    tp = {"0": arrays(["Car"], [[100, 105, 200, 145]], loc=[LOC], score=[0.5])}
    res = evaluate(gt, tp, classes=("Car",), settings=("strict",), sampling="recall")
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], np.ones(41))
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)
    fp = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [500, 100, 600, 140]], loc=[LOC, FAR],
                      score=[0.5, 0.9])}
    res = evaluate(gt, fp, classes=("Car",), settings=("strict",), sampling="recall")
    for m in ("bbox", "bev", "3d"):
        np.testing.assert_array_equal(res.precision["Car"]["strict"][m]["easy"], np.full(41, 0.5))
        assert res.ap["Car"]["strict"][m]["R40"]["easy"] == pytest.approx(50.0)


def test_dontcare_overlap_exactly_at_threshold_does_not_absorb():
    """A FP [300, 100, 400, 150] (area 5000) meets the DontCare region [330, 90, 500, 200] in 70 x 50 = 3500:
    3500 / 5000 = 0.7, not above the Car threshold 0.7, so it stays a 2D FP
    (bbox precision 1 / 2 at every point, AP 50); at the loose 0.5 it is absorbed (AP 100)."""
    gt = {"0": arrays(["Car", "DontCare"], [[100, 100, 200, 150], [330, 90, 500, 200]],
                      loc=[LOC, [-1000, -1000, -1000]], dims=[[1.5, 1.6, 3.9], [-1, -1, -1]])}
    dt = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [300, 100, 400, 150]], loc=[LOC, FAR],
                      score=[0.5, 0.9])}
    assert 3500.0 / 5000.0 == 0.7
    res = evaluate(gt, dt, classes=("Car",), sampling="recall")
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], np.full(41, 0.5))
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["loose"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)


def test_iou_exactly_at_threshold_is_not_a_match():
    """Detection [100, 100, 170, 150] inside the Car [100, 100, 200, 150]: 2D IoU 3500 / 5000 = 0.7, not above
    0.7. Two Cars, the other detected exactly (score 0.9), this one scoring 0.8: strict 2D has one TP of two
    (recall sampling: points 0..20 = 1, 21..40 = 0 -> R40 50) and the 0.7 box is a FP below every threshold;
    loose 2D (0.5) and strict 3D (exact 3D boxes) have both (AP 100)."""
    gt = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [300, 100, 400, 150]], loc=[LOC, FAR])}
    dt = {"0": arrays(["Car", "Car"], [[300, 100, 400, 150], [100, 100, 170, 150]], loc=[FAR, LOC],
                      score=[0.9, 0.8])}
    res = evaluate(gt, dt, classes=("Car",), sampling="recall")
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], one_point(1.0, 21))
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["loose"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)


def test_class_without_neighbour_ignores_no_other_type():
    """Cyclist has no neighbouring class, so no other object type (here 'XXXX' and the empty type '') is
    ignored: a Cyclist detection on either is a FP. One Cyclist detected at 0.5, FPs at 0.9 and 0.8 on the two
    other objects: precision 1 / 3 at all 41 points (AP 33.33)."""
    boxes = [[100, 100, 200, 150], [300, 100, 400, 150], [500, 100, 600, 150]]
    locs = [LOC, FAR, [-10.0, 1.6, 40.0]]
    gt = {"0": arrays(["Cyclist", "XXXX", ""], boxes, loc=locs)}
    dt = {"0": arrays(["Cyclist"] * 3, boxes, loc=locs, score=[0.5, 0.9, 0.8])}
    res = evaluate(gt, dt, classes=("Cyclist",), settings=("strict",), sampling="recall")
    for m in ("bbox", "3d"):
        np.testing.assert_allclose(res.precision["Cyclist"]["strict"][m]["easy"], np.full(41, 1 / 3),
                                   rtol=1e-15)
        assert res.ap["Cyclist"]["strict"][m]["R40"]["easy"] == pytest.approx(100 / 3)
    assert res.num_gt["Cyclist"]["easy"] == 1


# ------------------------------------------------------------------------------------------------------------
# evaluate's matching passes: the matched count of the second pass (_curve_counts) and the devkit's
# no-detection score in the first (_tp_scores)
# ------------------------------------------------------------------------------------------------------------
def _cars(*objs):
    """One frame of Cars, each ``(box2d, z)`` or ``(box2d, z, score)``, all at x = 0 with the default size."""
    return arrays(["Car"] * len(objs), [o[0] for o in objs], loc=[[0.0, 1.6, o[1]] for o in objs],
                  score=[o[2] for o in objs] if len(objs[0]) == 3 else None)


BIG_BOX = [100.0, 100.0, 150.0, 160.0]  # 60 px: easy
SMALL_BOX = [100.0, 100.0, 150.0, 130.0]  # 30 px: an ignored detection for easy (below 40 px)


def test_second_pass_counts_matched_objects_for_recall():
    """The matched count behind ``recall`` in the second pass.

    Three easy Cars, 3D metric, exact 3D boxes. Frame 0: object G with a valid detection V (0.3) and a small
    one S (0.2, ignored). Frame 1: object H with one detection D (0.9, simple). Frame 2: object K with a valid
    V2 (0.3) and a small S2 (0.95). First pass: G takes V (TP 0.3), H takes D (TP 0.9), K takes S2 (no TP).
    Thresholds (n = 3, m = 2): [0.9, 0.3].
    At 0.9: H is a TP; G has nothing at or above 0.9; K takes S2 (ignored: matched, not a TP) -> tp 1,
    matched 2, fn 1, recall 1 / (1 + 1) = 0.5; FP: counted detections >= 0.9 are D only, assigned -> 0.
    At 0.3: H, G (V) and K (V2, the valid candidate wins over S2) are TPs -> recall 1, precision 1.
    """
    gt = {"0": _cars((BIG_BOX, 20)), "1": _cars((BIG_BOX, 25)), "2": _cars((BIG_BOX, 30))}
    dt = {"0": _cars((BIG_BOX, 20, 0.3), (SMALL_BOX, 20, 0.2)),
          "1": _cars((BIG_BOX, 25, 0.9)),
          "2": _cars((BIG_BOX, 30, 0.3), (SMALL_BOX, 30, 0.95))}
    res = evaluate(gt, dt, classes=("Car",), metrics=("3d",), settings=("strict",))
    np.testing.assert_array_equal(res.recall["Car"]["strict"]["3d"]["easy"], [0.5, 1.0] + [0.0] * 39)
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["3d"]["easy"], [1.0, 1.0] + [0.0] * 39)


def test_detection_scoring_the_no_detection_sentinel_is_never_matched():
    """As in the devkit (``thresh > valid_detection``, which starts at -10000000), a detection scoring exactly
    -10000000 is no true positive in the first pass, so no threshold exists and every point is 0 - frame 0 on
    the simple path, frame 1 (two candidates) on the step path."""
    gt = {"0": _cars((BIG_BOX, 20)), "1": _cars((BIG_BOX, 30))}
    dt = {"0": _cars((BIG_BOX, 20, -1e7)),
          "1": _cars((BIG_BOX, 30, -1e7), (BIG_BOX, 30, -1e7))}
    res = evaluate(gt, dt, classes=("Car",), metrics=("3d",), settings=("strict",))
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["3d"]["easy"], np.zeros(41))
    assert res.ap["Car"]["strict"]["3d"]["R11"]["easy"] == 0.0


# ------------------------------------------------------------------------------------------------------------
# KittiEvalResult.format_table / to_json, ap_summary, _per_metric
# ------------------------------------------------------------------------------------------------------------
def _small_result() -> KittiEvalResult:
    """Two classes, one setting, two of the four metrics (aos and bev left out), two notes."""
    def per_r(base):
        return {"R40": {"easy": base, "moderate": base / 2, "hard": base / 4},
                "R11": {"easy": base + 1, "moderate": 0.0, "hard": 1 / 3}}
    return KittiEvalResult(
        ap={"Car": {"strict": {"bbox": per_r(90.0), "3d": per_r(50.0)}},
            "Pedestrian": {"strict": {"bbox": per_r(10.0), "3d": per_r(2.5)}}},
        overlaps={"strict": {"Car": {"bbox": 0.7, "bev": 0.6, "3d": 0.55},
                             "Pedestrian": {"bbox": 0.5, "bev": 0.5, "3d": 0.25}}},
        num_gt={"Car": {"easy": 3, "moderate": 5, "hard": 8},
                "Pedestrian": {"easy": 0, "moderate": 1, "hard": 2}},
        num_frames=4, seconds=0.25, flags=["first note", "second note"],
    )


def test_format_table_exact_text():
    """Every line written out, a metric missing from the result (aos, bev) is skipped but the following one (3d)
    still printed."""
    expected = "\n".join([
        "Car AP_R40@0.70, 0.60, 0.55 (strict):",
        "bbox AP:90.0000, 45.0000, 22.5000",
        "3d   AP:50.0000, 25.0000, 12.5000",
        "Car AP_R11@0.70, 0.60, 0.55 (strict):",
        "bbox AP:91.0000, 0.0000, 0.3333",
        "3d   AP:51.0000, 0.0000, 0.3333",
        "Pedestrian AP_R40@0.50, 0.50, 0.25 (strict):",
        "bbox AP:10.0000, 5.0000, 2.5000",
        "3d   AP:2.5000, 1.2500, 0.6250",
        "Pedestrian AP_R11@0.50, 0.50, 0.25 (strict):",
        "bbox AP:11.0000, 0.0000, 0.3333",
        "3d   AP:3.5000, 0.0000, 0.3333",
        "frames: 4; valid ground truth easy/moderate/hard: Car: 3/5/8; Pedestrian: 0/1/2",
        "note: first note",
        "note: second note",
    ])
    assert _small_result().format_table() == expected


def test_to_json_indents_by_two_by_default():
    """The default indent is 2; ``indent=None`` gives one line."""
    res = KittiEvalResult(ap={"Car": {"strict": {"3d": {"R40": {"easy": 12.5}}}}}, seconds=0.25)
    assert res.to_json() == ('{\n  "Car": {\n    "strict": {\n      "3d": {\n        "R40": {\n'
                             '          "easy": 12.5\n        }\n      }\n    }\n  },\n  "seconds": 0.25\n}')
    assert res.to_json(indent=None) == '{"Car": {"strict": {"3d": {"R40": {"easy": 12.5}}}}, "seconds": 0.25}'


def test_ap_summary_defaults_are_car_3d_strict_r40():
    """The defaults select ap["Car"]["strict"]["3d"]["R40"], returned as a copy."""
    res = _small_result()
    out = ap_summary(res)
    assert out == {"easy": 50.0, "moderate": 25.0, "hard": 12.5}
    out["easy"] = -1.0
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == 50.0
    assert ap_summary(res, "Pedestrian", "bbox", "strict", "R11") == {"easy": 11.0, "moderate": 0.0,
                                                                       "hard": 1 / 3}


def test_per_metric_names_every_missing_metric():
    """The missing metrics are joined by ", "."""
    with pytest.raises(MonocdError, match=r"^strict overlaps of Car lack bev, 3d$"):
        _per_metric({"bbox": 0.7}, "strict", "Car")


# ------------------------------------------------------------------------------------------------------------
# _flatten
# ------------------------------------------------------------------------------------------------------------
def test_flatten_of_frames_without_objects_is_empty():
    """No frame with objects gives zero rows (and no score), not one."""
    flat = _flatten([None, arrays([], np.zeros((0, 4)))])
    assert len(flat) == 0
    assert flat.frame.shape == (0,)
    assert flat.truncated.shape == flat.alpha.shape == flat.ry.shape == flat.score.shape == (0,)
    assert flat.box2d.shape == (0, 4)
    assert flat.dims.shape == flat.location.shape == (0, 3)


def test_flatten_missing_scores_become_one():
    """A frame whose score does not hold one value per object (here none, as for ground truth) scores 1.0; the
    next frame keeps its own score."""
    a = arrays(["Car", "Van"], [[0, 0, 10, 50], [20, 0, 30, 50]])
    a.score = np.zeros(0)
    b = arrays(["Car"], [[0, 0, 10, 50]], score=[0.3])
    flat = _flatten([a, None, b])
    np.testing.assert_array_equal(flat.score, [1.0, 1.0, 0.3])
    np.testing.assert_array_equal(flat.frame, [0, 0, 2])


def test_flatten_accepts_a_flat_field_of_one_object():
    """Fields that cannot be stacked along axis 0 ((1, 3) and (3,) dims) are raveled in object order; the size
    check then accepts them (3 + 3 = 2 objects x 3)."""
    a = arrays(["Car"], [[0, 0, 10, 50]], dims=[[1.0, 2.0, 3.0]])
    b = arrays(["Car"], [[0, 0, 10, 50]], dims=[[4.0, 5.0, 6.0]])
    b.dims = np.array([4.0, 5.0, 6.0])
    flat = _flatten([a, b])
    np.testing.assert_array_equal(flat.dims, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])


def test_flatten_size_error_names_the_values_per_object():
    """A per-object scalar field says "1 value", a [3] field says "(3,)"."""
    a = arrays(["Car"], [[0, 0, 10, 50]])
    a.truncated = np.zeros(2)
    with pytest.raises(MonocdError, match=re.escape("field 'truncated' does not hold 1 values per object")):
        _flatten([a])
    b = arrays(["Car"], [[0, 0, 10, 50]])
    b.dims = np.zeros(2)
    with pytest.raises(MonocdError, match=re.escape("field 'dims' does not hold (3,) values per object")):
        _flatten([b])


# ------------------------------------------------------------------------------------------------------------
# _thresholds (the devkit's getThresholds) and _recall_thresholds. getThresholds walks the true-positive
# scores in descending order with ``current`` starting at 0: score i (left recall l = (i + 1) / n, right
# recall r = (i + 2) / n, r = l for the last score) is skipped while r - current < current - l, i.e. while
# the midpoint (l + r) / 2 is below ``current``; every kept score adds 1/40 to ``current``; the last
# score is always kept.
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n_gt", "m", "kept"), [
    # n = 90: i=0 kept (current 0); current 1/40 = 0.0250, i=1: l = 2/90 = 0.0222, r = 3/90 = 0.0333, midpoint
    # 0.0278 >= 0.025 -> kept; i=2 last -> kept.
    (90, 3, [0, 1, 2]),
    # n = 110: i=0 kept; current 0.025, i=1: l = 2/110 = 0.0182, r = 3/110 = 0.0273, midpoint 0.0227 < 0.025
    # -> skipped; i=2 last (r - current = 0.0023 >= current - l = -0.0023) -> kept.
    (110, 3, [0, 2]),
    # n = 160: i=0 kept; current 0.025, i=1: midpoint (2 + 3) / 320 = 0.0156 -> skipped; i=2: l = r = 3/160 =
    # 0.0188 < 0.025 would be skipped too, but the last score is always kept.
    (160, 3, [0, 2]),
    # n = 52: with i scores kept current is i/40 and score i is skipped iff i/40 > (2i + 3)/104, i.e. i > 5:
    # i = 0..4 kept; i = 5 is an exact tie (midpoint 13/104 = 0.125 = 5/40), kept by the strict "<"; i = 6
    # last.
    (52, 7, [0, 1, 2, 3, 4, 5, 6]),
])
def test_devkit_thresholds_hand_computed(n_gt, m, kept):
    """n = 90 pins the right recall of the next-to-last score, n = 110 the midpoint (not shifted by 1/(2n)),
    n = 160 the last score always kept, n = 52 a tie kept."""
    scores = np.linspace(0.9, 0.1, m)
    shuffled = scores[np.r_[1:m, 0]]  # the order of the input does not matter
    out = _thresholds(shuffled, n_gt)
    np.testing.assert_array_equal(out, scores[kept])
    assert _get_thresholds(list(scores), n_gt) == list(scores[kept])  # the literal devkit agrees


def test_devkit_thresholds_without_ground_truth_are_empty():
    """No valid ground truth gives no thresholds, whatever the scores."""
    out = _thresholds(np.array([0.5, 0.4]), 0)
    assert out.shape == (0,)


def test_recall_thresholds_hand_computed():
    """Point k takes the ceil(k n / 40)-th best score (point 0 the best). n = 4, scores 0.9 > 0.8 > 0.7 > 0.6
    (given unsorted): ceil(4k/40) = 1 for k = 0..10 (k = 0 clamped), 2 for k = 11..20, 3 for k = 21..30, 4 for k
    = 31..40."""
    out = _recall_thresholds(np.array([0.7, 0.9, 0.6, 0.8]), 4)
    np.testing.assert_array_equal(out, [0.9] * 11 + [0.8] * 10 + [0.7] * 10 + [0.6] * 10)


def test_recall_thresholds_unreachable_points_and_edge_cases():
    """Points past the last true positive are left out (no index 2 of 2 scores); a single true positive of a
    single object; no ground truth; no true positive (an empty float array)."""
    # n = 4, two true positives: points k = 0..20 (ceil(4k/40) <= 2) are reachable, k = 21..40 are left out
    np.testing.assert_array_equal(_recall_thresholds(np.array([0.8, 0.9]), 4), [0.9] * 11 + [0.8] * 10)
    # n = 1, one true positive: every point k reaches recall k/40 <= 1 with it
    np.testing.assert_array_equal(_recall_thresholds(np.array([0.4]), 1), [0.4] * 41)
    assert _recall_thresholds(np.array([0.4]), 0).shape == (0,)
    empty = _recall_thresholds(np.zeros(0), 3)
    assert empty.shape == (0,) and empty.dtype == np.float64


# ------------------------------------------------------------------------------------------------------------
# _steps
# ------------------------------------------------------------------------------------------------------------
def test_steps_rank_competing_objects_per_frame():
    """Only objects sharing a candidate are ranked, per frame, so the steps are as many as the most competing
    objects of one frame (2), not their total (4).

    Frame 0: objects 0 and 1 share detection 0; object 2 has two candidates of its own (1, 2). Frame 1:
    objects 3 and 4 share detection 3, object 4 also has detection 4; object 5 has detection 5 only (simple).
    Ranks: 0 -> 0, 1 -> 1, 3 -> 0, 4 -> 1; object 2 (no shared candidate) goes to the first step.
    """
    e_gt = np.array([0, 1, 2, 2, 3, 4, 4, 5])
    e_det = np.array([0, 0, 1, 2, 3, 3, 4, 5])
    gt_frame = np.array([0, 0, 0, 1, 1, 1])
    simple, steps = _steps(e_gt, e_det, gt_frame)
    assert simple.tolist() == [False] * 7 + [True]
    assert [order[lo:hi].tolist() for order, lo, hi in steps] == [[0, 2, 3, 4], [1, 5, 6]]


# ------------------------------------------------------------------------------------------------------------
# evaluate_folders, read_folder
# ------------------------------------------------------------------------------------------------------------
CAR_A = "Car 0.00 0 1.85 387.63 181.54 423.81 233.12 1.67 1.87 3.69 -6.53 2.39 28.49 1.57"
CAR_B = "Car 0.00 0 -1.67 657.39 190.13 700.07 243.39 1.41 1.58 4.36 3.18 2.27 34.38 -1.58"
PED = "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01"


def _folders(tmp_path, gt_files: dict, pred_files: dict):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    for folder, files in ((gt, gt_files), (pred, pred_files)):
        for name, lines in files.items():
            (folder / name).write_text("".join(f"{ln}\n" for ln in lines))
    return gt, pred


def test_evaluate_folders_defaults(tmp_path):
    """Every ``*.txt`` of the ground truth (15 fields, no score) is a frame; devkit sampling by default. Car: 2
    easy objects detected exactly (0.9, 0.7): thresholds [0.9, 0.7], precision [1, 1, 0, ...] -> R40 = 1/40 =
    2.5 %, R11 = point 0 only = 100/11 %. Pedestrian: 1 object -> R40 0, R11 100/11."""
    gt, pred = _folders(tmp_path, {"a.txt": [CAR_A, PED], "b.txt": [CAR_B], "notes.md": ["x"]},
                        {"a.txt": [CAR_A + " 0.9", PED + " 0.8"], "b.txt": [CAR_B + " 0.7"]})
    res = evaluate_folders(gt, pred)
    assert res.num_frames == 2
    assert set(res.ap) == {"Car", "Pedestrian", "Cyclist"}
    car = res.ap["Car"]["strict"]["3d"]
    assert car["R40"]["easy"] == pytest.approx(2.5)
    assert car["R11"]["easy"] == pytest.approx(100 / 11)
    assert res.ap["Pedestrian"]["loose"]["bbox"]["R40"]["easy"] == 0.0
    assert res.ap["Pedestrian"]["loose"]["bbox"]["R11"]["easy"] == pytest.approx(100 / 11)
    assert res.num_gt["Car"] == {"easy": 2, "moderate": 2, "hard": 2}


def test_evaluate_folders_passes_its_arguments_and_reports_missing_results(tmp_path):
    """Split order kept (repeats dropped), a missing result file (first in the split) means no detections and is
    reported; classes, metrics, settings, overlaps and sampling reach :func:`evaluate`
    (recall sampling: 1 object found = 100)."""
    gt, pred = _folders(tmp_path, {"a.txt": [CAR_A, PED], "b.txt": [CAR_B]}, {"a.txt": [PED + " 0.8"]})
    res = evaluate_folders(gt, pred, ["b", "a", "b"], classes=("Pedestrian",), metrics=("3d",),
                           settings=("loose",), overlaps={"loose": {"Pedestrian": 0.1}}, sampling="recall")
    assert res.num_frames == 2
    assert res.overlaps == {"loose": {"Pedestrian": {"bbox": 0.1, "bev": 0.1, "3d": 0.1}}}
    hundred = {"easy": 100.0, "moderate": 100.0, "hard": 100.0}
    assert res.ap == {"Pedestrian": {"loose": {"3d": {"R40": hundred, "R11": hundred}}}}
    assert res.flags == ["1 of 2 frames have no result file (no detections), e.g. b"]


def test_read_folder_returns_frames_and_missing_ids(tmp_path):
    """Every present file read in order, missing ids listed."""
    _, pred = _folders(tmp_path, {}, {"a.txt": [PED + " 0.8"], "c.txt": []})
    out, missing = read_folder(pred, ["b", "a", "c"], results=True, missing_ok=True)
    assert list(out) == ["a", "c"]
    assert missing == ["b"]
    assert out["a"].types == ["Pedestrian"]
    np.testing.assert_array_equal(out["a"].score, [0.8])
    assert len(out["c"]) == 0


def test_evaluate_folders_errors(tmp_path):
    """The exact messages of missing folders, an empty ground truth, an unmatched result file and a missing
    label file; a result line without a score is an error."""
    gt, pred = _folders(tmp_path, {"a.txt": [CAR_A]}, {"a.txt": [CAR_A + " 0.9"], "z.txt": []})
    no = re.escape(str(tmp_path / "no"))
    with pytest.raises(MonocdError, match=rf"^{no}: ground-truth folder not found$"):
        evaluate_folders(tmp_path / "no", pred)
    with pytest.raises(MonocdError, match=rf"^{no}: prediction folder not found$"):
        evaluate_folders(gt, tmp_path / "no")
    extra = (f"{pred}: 1 result file(s) have no ground truth in {gt}, e.g. z.txt "
             "(pass a split to evaluate a subset)")
    with pytest.raises(MonocdError, match=rf"^{re.escape(extra)}$"):
        evaluate_folders(gt, pred)
    with pytest.raises(MonocdError, match=rf"^{re.escape(str(gt / 'c.txt'))}: label file not found$"):
        evaluate_folders(gt, pred, ["a", "c"])
    (pred / "a.txt").write_text(CAR_A + "\n")
    with pytest.raises(FileFormatError, match="16th field 'score'"):
        evaluate_folders(gt, pred, ["a"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MonocdError, match=rf"^{re.escape(str(empty))}: no label files \(\*\.txt\)$"):
        evaluate_folders(empty, pred)
