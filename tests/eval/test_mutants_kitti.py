"""Hand-computed cases aimed at the surviving mutants of monocd/eval/kitti.py (helpers and folder mode).

The devkit's ``getThresholds`` walks the true-positive scores in descending order with ``current`` starting
at 0: score i (left recall ``l = (i + 1) / n``, right recall ``r = (i + 2) / n``, ``r = l`` for the last
score) is skipped while ``r - current < current - l``, i.e. while the midpoint ``(l + r) / 2`` is below
``current``; every kept score adds 1/40 to ``current``; the last score is always kept.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from monocd.errors import FileFormatError, MonocdError
from monocd.eval.kitti import (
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
from tests.eval.reference_devkit import _get_thresholds
from tests.eval.test_kitti import arrays

# --- result formatting ------------------------------------------------------------------------------------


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
    """kills xǁKittiEvalResultǁformat_table__mutmut_14/15/16/18/20/22/25/26/30: every line written out, a
    metric missing from the result (aos, bev) is skipped but the following one (3d) still printed."""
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
    """kills xǁKittiEvalResultǁto_json__mutmut_1/3/5: the default indent is 2; ``indent=None`` gives one
    line."""
    res = KittiEvalResult(ap={"Car": {"strict": {"3d": {"R40": {"easy": 12.5}}}}}, seconds=0.25)
    assert res.to_json() == ('{\n  "Car": {\n    "strict": {\n      "3d": {\n        "R40": {\n'
                             '          "easy": 12.5\n        }\n      }\n    }\n  },\n  "seconds": 0.25\n}')
    assert res.to_json(indent=None) == '{"Car": {"strict": {"3d": {"R40": {"easy": 12.5}}}}, "seconds": 0.25}'


def test_ap_summary_defaults_are_car_3d_strict_r40():
    """kills x_ap_summary__mutmut_1..10: the defaults select ap["Car"]["strict"]["3d"]["R40"], returned as a
    copy."""
    res = _small_result()
    out = ap_summary(res)
    assert out == {"easy": 50.0, "moderate": 25.0, "hard": 12.5}
    out["easy"] = -1.0
    assert res.ap["Car"]["strict"]["3d"]["R40"]["easy"] == 50.0
    assert ap_summary(res, "Pedestrian", "bbox", "strict", "R11") == {"easy": 11.0, "moderate": 0.0,
                                                                       "hard": 1 / 3}


def test_per_metric_names_every_missing_metric():
    """kills x__per_metric__mutmut_11: the missing metrics are joined by ", "."""
    with pytest.raises(MonocdError, match=r"^strict overlaps of Car lack bev, 3d$"):
        _per_metric({"bbox": 0.7}, "strict", "Car")


# --- _flatten ---------------------------------------------------------------------------------------------


def test_flatten_of_frames_without_objects_is_empty():
    """kills x__flatten__mutmut_13/132: no frame with objects gives zero rows (and no score), not one."""
    flat = _flatten([None, arrays([], np.zeros((0, 4)))])
    assert len(flat) == 0
    assert flat.frame.shape == (0,)
    assert flat.truncated.shape == flat.alpha.shape == flat.ry.shape == flat.score.shape == (0,)
    assert flat.box2d.shape == (0, 4)
    assert flat.dims.shape == flat.location.shape == (0, 3)


def test_flatten_missing_scores_become_one():
    """kills x__flatten__mutmut_49/51: a frame whose score does not hold one value per object (here none, as
    for ground truth) scores 1.0; the next frame keeps its own score."""
    a = arrays(["Car", "Van"], [[0, 0, 10, 50], [20, 0, 30, 50]])
    a.score = np.zeros(0)
    b = arrays(["Car"], [[0, 0, 10, 50]], score=[0.3])
    flat = _flatten([a, None, b])
    np.testing.assert_array_equal(flat.score, [1.0, 1.0, 0.3])
    np.testing.assert_array_equal(flat.frame, [0, 0, 2])


def test_flatten_accepts_a_flat_field_of_one_object():
    """kills x__flatten__mutmut_25/26/27: fields that cannot be stacked along axis 0 ((1, 3) and (3,) dims)
    are raveled in object order; the size check then accepts them (3 + 3 = 2 objects x 3)."""
    a = arrays(["Car"], [[0, 0, 10, 50]], dims=[[1.0, 2.0, 3.0]])
    b = arrays(["Car"], [[0, 0, 10, 50]], dims=[[4.0, 5.0, 6.0]])
    b.dims = np.array([4.0, 5.0, 6.0])
    flat = _flatten([a, b])
    np.testing.assert_array_equal(flat.dims, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])


def test_flatten_size_error_names_the_values_per_object():
    """kills x__flatten__mutmut_39/40: a per-object scalar field says "1 value", a [3] field says "(3,)"."""
    a = arrays(["Car"], [[0, 0, 10, 50]])
    a.truncated = np.zeros(2)
    with pytest.raises(MonocdError, match=re.escape("field 'truncated' does not hold 1 values per object")):
        _flatten([a])
    b = arrays(["Car"], [[0, 0, 10, 50]])
    b.dims = np.zeros(2)
    with pytest.raises(MonocdError, match=re.escape("field 'dims' does not hold (3,) values per object")):
        _flatten([b])


# --- score thresholds -------------------------------------------------------------------------------------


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
    """kills x__thresholds__mutmut_21/29 (n=90: right recall of the next-to-last score), 18/32 (n=110: the
    midpoint shifted by 1/(2n)), 49/52 (n=160: the last score not forced) and 47 (n=52: a tie is kept)."""
    scores = np.linspace(0.9, 0.1, m)
    shuffled = scores[np.r_[1:m, 0]]  # the order of the input does not matter
    out = _thresholds(shuffled, n_gt)
    np.testing.assert_array_equal(out, scores[kept])
    assert _get_thresholds(list(scores), n_gt) == list(scores[kept])  # the literal devkit agrees


def test_devkit_thresholds_without_ground_truth_are_empty():
    """kills x__thresholds__mutmut_6: no valid ground truth gives no thresholds, whatever the scores."""
    out = _thresholds(np.array([0.5, 0.4]), 0)
    assert out.shape == (0,)


def test_recall_thresholds_hand_computed():
    """kills x__recall_thresholds__mutmut_3/20/23/24/26/27: point k takes the ceil(k n / 40)-th best score
    (point 0 the best). n = 4, scores 0.9 > 0.8 > 0.7 > 0.6 (given unsorted): ceil(4k/40) = 1 for k = 0..10
    (k = 0 clamped), 2 for k = 11..20, 3 for k = 21..30, 4 for k = 31..40."""
    out = _recall_thresholds(np.array([0.7, 0.9, 0.6, 0.8]), 4)
    np.testing.assert_array_equal(out, [0.9] * 11 + [0.8] * 10 + [0.7] * 10 + [0.6] * 10)


def test_recall_thresholds_unreachable_points_and_edge_cases():
    """kills x__recall_thresholds__mutmut_28 (index 2 of 2 scores), 7/9 (a single true positive of a single
    object), 5 (no ground truth), 10/11 (no true positive: an empty float array)."""
    # n = 4, two true positives: points k = 0..20 (ceil(4k/40) <= 2) are reachable, k = 21..40 are left out
    np.testing.assert_array_equal(_recall_thresholds(np.array([0.8, 0.9]), 4), [0.9] * 11 + [0.8] * 10)
    # n = 1, one true positive: every point k reaches recall k/40 <= 1 with it
    np.testing.assert_array_equal(_recall_thresholds(np.array([0.4]), 1), [0.4] * 41)
    assert _recall_thresholds(np.array([0.4]), 0).shape == (0,)
    empty = _recall_thresholds(np.zeros(0), 3)
    assert empty.shape == (0,) and empty.dtype == np.float64


# --- matching steps and counts ----------------------------------------------------------------------------


def test_steps_rank_competing_objects_per_frame():
    """kills x__steps__mutmut_26/37/45/54: only objects sharing a candidate are ranked, per frame, so the
    steps are as many as the most competing objects of one frame (2), not their total (4).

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


def _cars(*objs):
    """One frame of Cars, each ``(box2d, z)`` or ``(box2d, z, score)``, all at x = 0 with the default size."""
    return arrays(["Car"] * len(objs), [o[0] for o in objs], loc=[[0.0, 1.6, o[1]] for o in objs],
                  score=[o[2] for o in objs] if len(objs[0]) == 3 else None)


BIG_BOX = [100.0, 100.0, 150.0, 160.0]  # 60 px: easy
SMALL_BOX = [100.0, 100.0, 150.0, 130.0]  # 30 px: an ignored detection for easy (below 40 px)


def test_second_pass_counts_matched_objects_for_recall():
    """kills x__curve_counts__mutmut_96/105/122/123 (the matched count behind ``recall``).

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
    """kills x__tp_scores__mutmut_10/20: as in the devkit (``thresh > valid_detection``, which starts at
    -10000000), a detection scoring exactly -10000000 is no true positive in the first pass, so no threshold
    exists and every point is 0 - frame 0 on the simple path, frame 1 (two candidates) on the step path."""
    gt = {"0": _cars((BIG_BOX, 20)), "1": _cars((BIG_BOX, 30))}
    dt = {"0": _cars((BIG_BOX, 20, -1e7)),
          "1": _cars((BIG_BOX, 30, -1e7), (BIG_BOX, 30, -1e7))}
    res = evaluate(gt, dt, classes=("Car",), metrics=("3d",), settings=("strict",))
    np.testing.assert_array_equal(res.precision["Car"]["strict"]["3d"]["easy"], np.zeros(41))
    assert res.ap["Car"]["strict"]["3d"]["R11"]["easy"] == 0.0


# --- folder mode ------------------------------------------------------------------------------------------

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
    """kills x_evaluate_folders__mutmut_1..5/10/12..15/17/18/20/21/27..29/32..36/38..40/43..46/49..58,
    x_read_folder__mutmut_1..3/5..7/11..13/15 and x__label_ids__mutmut_1..4: every ``*.txt`` of the ground
    truth (15 fields, no score) is a frame; devkit sampling by default.
    Car: 2 easy objects detected exactly (0.9, 0.7): thresholds [0.9, 0.7], precision [1, 1, 0, ...] ->
    R40 = 1/40 = 2.5 %, R11 = point 0 only = 100/11 %. Pedestrian: 1 object -> R40 0, R11 100/11."""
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
    """kills x_evaluate_folders__mutmut_24..26/42/48/59..65 and x_read_folder__mutmut_4/8/9: split order kept
    (repeats dropped), a missing result file (first in the split) means no detections and is reported;
    classes, metrics, settings, overlaps and sampling reach :func:`evaluate` (recall sampling: 1 object found
    = 100)."""
    gt, pred = _folders(tmp_path, {"a.txt": [CAR_A, PED], "b.txt": [CAR_B]}, {"a.txt": [PED + " 0.8"]})
    res = evaluate_folders(gt, pred, ["b", "a", "b"], classes=("Pedestrian",), metrics=("3d",),
                           settings=("loose",), overlaps={"loose": {"Pedestrian": 0.1}}, sampling="recall")
    assert res.num_frames == 2
    assert res.overlaps == {"loose": {"Pedestrian": {"bbox": 0.1, "bev": 0.1, "3d": 0.1}}}
    hundred = {"easy": 100.0, "moderate": 100.0, "hard": 100.0}
    assert res.ap == {"Pedestrian": {"loose": {"3d": {"R40": hundred, "R11": hundred}}}}
    assert res.flags == ["1 of 2 frames have no result file (no detections), e.g. b"]


def test_read_folder_returns_frames_and_missing_ids(tmp_path):
    """kills x_read_folder__mutmut_3/4/8/9/11..13: every present file read in order, missing ids listed."""
    _, pred = _folders(tmp_path, {}, {"a.txt": [PED + " 0.8"], "c.txt": []})
    out, missing = read_folder(pred, ["b", "a", "c"], results=True, missing_ok=True)
    assert list(out) == ["a", "c"]
    assert missing == ["b"]
    assert out["a"].types == ["Pedestrian"]
    np.testing.assert_array_equal(out["a"].score, [0.8])
    assert len(out["c"]) == 0


def test_evaluate_folders_errors(tmp_path):
    """kills x_evaluate_folders__mutmut_6..9/11/16/19/22/23/37/41/47 and x_read_folder__mutmut_10/14/16: the
    exact messages of missing folders, an empty ground truth, an unmatched result file and a missing label
    file; a result line without a score is an error."""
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

