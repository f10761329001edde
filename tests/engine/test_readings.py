"""The report's one-line readings: a sentence exactly where a result goes against the paper."""

from monocd.engine.analysis import ablation_readings, depth_readings, flip_readings


def test_depth_readings_name_the_merge_and_the_esop_order():
    good = {"combined_mae": 1.0, "direct_mae": 1.5, "key_center_mae": 2.0, "comp_center_mae": 2.5,
            "esop_key_center": 20.0, "esop_comp_center": 37.0, "y_glo_mae": 0.1}
    assert depth_readings(good) == []
    bad = {**good, "combined_mae": 1.6, "esop_comp_center": 19.0}
    lines = depth_readings(bad)
    assert len(lines) == 2
    assert "merge (1.60 m) is not better than its best branch (direct, 1.50 m)" in lines[0]
    assert "(19.0 % on average) than the keypoint branches' (20.0 %)" in lines[1]
    # the baseline: no complementary branches, so no ESOP sentence
    assert depth_readings({"combined_mae": 1.0, "direct_mae": 1.5, "esop_key_center": 20.0}) == []


def test_flip_readings():
    rising = {"direct": {0.0: 10.0, 0.5: 12.0, 1.0: 15.0}}
    assert flip_readings(rising, {0: 10.0, 4: 14.0}) == []
    falling = {"direct": {0.0: 10.0, 0.5: 9.0, 1.0: 8.0}, "key_02": {0.0: 10.0, 1.0: 11.0}}
    lines = flip_readings(falling, {0: 10.0, 4: 10.0})
    assert lines == ["against the paper's Fig. 2: flipping all of direct's errors does not raise AP (10.00 -> 8.00)",
                     "against the paper's Fig. 2: flipping half the objects in all 4 branches does not raise AP "
                     "(10.00 -> 10.00)"]
    zero = flip_readings({"direct": {0.0: 0.0, 1.0: 0.0}}, {0: 0.0, 1: 0.0})
    assert len(zero) == 1 and zero[0].startswith("AP is 0 in every setting")


def test_ablation_readings_use_ap_or_z_comp_when_ap_is_zero():
    gl, fi, gt = "y: predicted horizon (gl.)", "y: fixed camera-height plane (fi.)", "y: ground-truth plane (gt.)"
    eq14, zg, e15 = "form: Eq. 14", "form: Eq. z_glo", "form: Eq. 15"
    paper_order = {gl: (10.0, 5.0), fi: (8.0, 9.0), gt: (11.0, 4.0), zg: (9.0, 4.0), e15: (7.0, 6.0), eq14: (10.0, 5.0)}
    assert ablation_readings(paper_order) == []  # AP decides while any AP is > 0 (z_glo's lower MAE ignored)
    zero_ap = {k: (0.0, z) for k, (_, z) in paper_order.items()}
    assert ablation_readings(zero_ap) == ["against the paper's Table 4: Eq. z_glo beats Eq. 14 on z_comp MAE (AP is 0 "
                                          "in every row)"]
    against = {**paper_order, fi: (12.0, 9.0), e15: (10.5, 6.0), gt: (9.0, 4.0)}
    assert ablation_readings(against) == [
        "against the paper's Table 3: the fixed camera-height plane beats the predicted horizon on AP",
        "against the paper's Table 3: the predicted horizon beats the ground-truth plane on AP (in the paper gt. "
        "is the best y source)",
        "against the paper's Table 4: Eq. 15 beats Eq. 14 on AP"]
