"""Hand-computed cases aimed at the surviving mutants of ``evaluate`` in monocd/eval/kitti.py.

Most cases use ``sampling="recall"`` on one or two objects, where the curve can be written out point by
point: with n valid objects point k uses the ceil(k n / 40)-th best true positive, so with n = 1 all 41
points use the only true positive, and with n = 2 points 0..20 use the best one and 21..40 the second one.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pytest

from monocd.errors import MonocdError
from monocd.eval.kitti import evaluate
from tests.eval.test_kitti import arrays, easy_objects

LOC = [0.0, 1.6, 20.0]  # one 3D place for boxes that should overlap completely in 3D
FAR = [10.0, 1.6, 50.0]  # a 3D place far from LOC (no 3D overlap)
ZEROS = np.zeros(41)


def one_point(value: float, n_points: int = 1) -> np.ndarray:
    """A 41-point curve whose first n_points are value and the rest 0."""
    out = np.zeros(41)
    out[:n_points] = value
    return out


# --- argument errors ----------------------------------------------------------------------------------------


def test_error_messages_name_the_bad_argument_and_the_choices():
    """kills x_evaluate__mutmut_9, 20, 24, 26, 27, 28, 32, 43, 44: each error message in full."""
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


# --- result bookkeeping -------------------------------------------------------------------------------------


def test_num_frames_and_seconds():
    """kills x_evaluate__mutmut_49, 51, 445: num_frames is the number of ground-truth frames (3, one without
    detections) and seconds is a duration measured inside the call (not the sum of two clock readings)."""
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
    """kills x_evaluate__mutmut_53, 54, 55, 56, 57, 58, 59, 60, 61: the flag appears exactly when some
    detection has alpha = -10, with its text; AOS is still computed with the 10 rad error."""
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


# --- metric subsets -----------------------------------------------------------------------------------------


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
    """kills x_evaluate__mutmut_86, 87, 88, 89, 90, 144, 145, 146, 147, 148, 149, 150, 409, 410, 411, 415,
    416, 417: each metric can be asked for alone (AOS matches on the 2D box without reporting it).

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


# --- a curve point with no TP and no FP ---------------------------------------------------------------------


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
    """kills x_evaluate__mutmut_85, 91, 343, 352, 359, 367, 381, 388, 397, 404, 418, 419, 420, 421, 422,
    423: the tp + fp = 0 point of van_takes_the_valid_detection has precision, AOS and recall exactly 0 and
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
    """kills x_evaluate__mutmut_356, 401: at the tp + fp = 0 point the precision and AOS are set to 0 without
    computing 0 / 0 (which numpy reports as a RuntimeWarning 'invalid value encountered in divide')."""
    gt, dt = van_takes_the_valid_detection()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = evaluate(gt, dt, classes=("Car",), settings=("strict",), metrics=("bbox", "aos"))
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], ZEROS)
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["aos"]["easy"], ZEROS)


# --- recall -------------------------------------------------------------------------------------------------


def test_recall_at_the_curve_thresholds():
    """kills x_evaluate__mutmut_361, 364, 365, 366, 371, 373, 374, 379, 380, 431: recall = tp / (tp + fn)
    at each threshold. Devkit sampling; two easy Cars, one detected (score 0.9): one threshold, tp = 1,
    fn = 1, recall 1/2; one Car detected: recall 1/1."""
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


# --- n_gt flags ---------------------------------------------------------------------------------------------


def test_small_set_and_empty_class_flags():
    """kills x_evaluate__mutmut_202, 203, 204, 205, 210, 212, 213, 214, 215, 216, 217: the 'no valid ground
    truth' flag for n = 0, the 'only n' flag for 0 < n < 41 with devkit sampling only, its R40 figure
    100 (n - 1) / 40 (n = 10: 22.50, which is what a perfect detector scores)."""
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


# --- detection height exactly at the easy limit -------------------------------------------------------------


def test_detection_exactly_40px_is_valid_for_easy():
    """kills x_evaluate__mutmut_219, 227: a detection exactly 40 px high is not below the easy minimum, so it
    is valid: a TP on a 50 px Car (2D IoU 40 * 100 / 5000 = 0.8), and a FP when it matches nothing.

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


# --- overlaps exactly at the threshold ----------------------------------------------------------------------


def test_dontcare_overlap_exactly_at_threshold_does_not_absorb():
    """kills x_evaluate__mutmut_234: a FP [300, 100, 400, 150] (area 5000) meets the DontCare region
    [330, 90, 500, 200] in 70 x 50 = 3500: 3500 / 5000 = 0.7, not above the Car threshold 0.7, so it stays a
    2D FP (bbox precision 1 / 2 at every point, AP 50); at the loose 0.5 it is absorbed (AP 100)."""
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
    """kills x_evaluate__mutmut_241: detection [100, 100, 170, 150] inside the Car [100, 100, 200, 150]:
    2D IoU 3500 / 5000 = 0.7, not above 0.7. Two Cars, the other detected exactly (score 0.9), this one
    scoring 0.8: strict 2D has one TP of two (recall sampling: points 0..20 = 1, 21..40 = 0 -> R40 50) and
    the 0.7 box is a FP below every threshold; loose 2D (0.5) and strict 3D (exact 3D boxes) have both
    (AP 100)."""
    gt = {"0": arrays(["Car", "Car"], [[100, 100, 200, 150], [300, 100, 400, 150]], loc=[LOC, FAR])}
    dt = {"0": arrays(["Car", "Car"], [[300, 100, 400, 150], [100, 100, 170, 150]], loc=[FAR, LOC],
                      score=[0.9, 0.8])}
    res = evaluate(gt, dt, classes=("Car",), sampling="recall")
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["bbox"]["easy"], one_point(1.0, 21))
    assert res.ap["Car"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(50.0)
    assert res.ap["Car"]["loose"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == pytest.approx(100.0)


# --- a class without a neighbour ----------------------------------------------------------------------------


def test_class_without_neighbour_ignores_no_other_type():
    """kills x_evaluate__mutmut_100, 108: Cyclist has no neighbouring class, so no other object type (here
    'XXXX' and the empty type '') is ignored: a Cyclist detection on either is a FP. One Cyclist detected
    at 0.5, FPs at 0.9 and 0.8 on the two other objects: precision 1 / 3 at all 41 points (AP 33.33)."""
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
