"""The vectorised evaluator against a literal transcription of the devkit rules, plus hand-made frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from monocd.data.kitti import LabelArrays
from monocd.errors import MonocdError
from monocd.eval.kitti import DIFFICULTIES, METRICS, OVERLAPS, OVERLAPS_2D_STRICT, evaluate
from tests.eval.reference_devkit import reference_curves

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
