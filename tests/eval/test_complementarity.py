"""Complementarity metrics (monocd.eval.complementarity) on hand-made arrays; then each metric's inputs, edge
cases, result types and error messages in a section of its own."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import torch

from monocd.eval.complementarity import (
    branch_maes,
    complementarity,
    complementarity_score,
    depth_mae,
    esop,
    esop_table,
    flip_depths,
    mae_by_distance,
    robustness_table,
    y_glo_mae,
)


def test_mae_per_branch():
    gt = np.array([10.0, 20.0, 30.0])
    z = np.array([[11.0, 9.0], [18.0, 20.0], [30.0, 33.0]])
    assert depth_mae(z[:, 0], gt) == pytest.approx(1.0)
    np.testing.assert_allclose(depth_mae(z, gt), [1.0, 4.0 / 3.0])
    assert branch_maes({"dir": z[:, 0], "key": z[:, 1]}, gt) == pytest.approx({"dir": 1.0, "key": 4.0 / 3.0})
    assert depth_mae(torch.tensor(z[:, 0]), torch.tensor(gt)) == pytest.approx(1.0)


def test_esop_of_a_branch_and_its_reflection_is_100():
    rng = np.random.default_rng(0)
    gt = rng.uniform(5, 60, 500)
    z = gt + rng.normal(0, 1, 500)
    flipped, mask = flip_depths(z, gt, 1.0)
    assert mask.all()
    assert esop(z, flipped, gt) == 100.0
    assert esop(z, z, gt) == 0.0
    np.testing.assert_allclose(np.abs(flipped - gt), np.abs(z - gt))


def test_esop_counts_strict_opposites_only():
    gt = np.array([10.0, 10.0, 10.0, 10.0])
    a = np.array([11.0, 9.0, 10.0, 12.0])
    b = np.array([9.0, 9.5, 8.0, 13.0])  # opposite, same, a exact, same
    assert esop(a, b, gt) == pytest.approx(25.0)
    table = esop_table({"dir": a, "comp": b, "key": 2 * gt - a}, "dir", gt)
    assert table == pytest.approx({"comp": 25.0, "key": 75.0})
    assert math.isnan(esop([], [], []))


def test_complementarity_score_reproduces_table_3():
    assert round(complementarity_score(38.19, 3.09), 2) == 12.36
    assert complementarity_score(10.0, 0.0) == math.inf
    gt = np.array([10.0, 20.0, 30.0, 40.0])
    comp = np.array([12.0, 18.0, 33.0, 40.0])
    ref = np.array([9.0, 21.0, 31.0, 41.0])
    out = complementarity(comp, ref, gt)
    assert out["esop"] == pytest.approx(50.0)
    assert out["mae"] == pytest.approx(7.0 / 4)
    assert out["cs"] == pytest.approx(50.0 / 1.75)


def test_flip_fraction_seed_and_branches():
    rng = np.random.default_rng(1)
    gt = rng.uniform(5, 60, 101)
    z = gt[:, None] + rng.normal(0, 1, (101, 3))
    same, mask0 = flip_depths(z, gt, 0.0)
    np.testing.assert_array_equal(same, z)
    assert not mask0.any()
    half, mask = flip_depths(z, gt, 0.5, seed=3, branches=[0])
    assert mask.sum() == 51  # round(50.5) half up
    np.testing.assert_array_equal(half[:, 1:], z[:, 1:])
    np.testing.assert_allclose(half[mask, 0], 2 * gt[mask] - z[mask, 0])
    np.testing.assert_array_equal(half[~mask, 0], z[~mask, 0])
    again, mask2 = flip_depths(z, gt, 0.5, seed=3, branches=[0])
    np.testing.assert_array_equal(again, half)
    _, mask3 = flip_depths(z, gt, 0.5, seed=4, branches=[0])
    assert not np.array_equal(mask, mask3)
    assert esop(half[:, 0], z[:, 0], gt) == pytest.approx(100 * mask.mean())
    np.testing.assert_allclose(depth_mae(half, gt), depth_mae(z, gt))  # flipping keeps accuracy
    with pytest.raises(ValueError):
        flip_depths(z, gt, 1.5)


def test_y_glo_mae_and_distance_bins():
    assert y_glo_mae([1.6, 1.7, 1.5], [1.65, 1.65, 1.65]) == pytest.approx((0.05 + 0.05 + 0.15) / 3)
    gt = np.array([5.0, 19.9, 20.0, 39.0, 40.0, 70.0])
    pred = gt + np.array([1.0, -1.0, 2.0, 2.0, -4.0, 6.0])
    out = mae_by_distance(pred, gt)
    assert list(out) == ["0-20", "20-40", "40+", "overall"]
    assert out["0-20"] == {"mae": pytest.approx(1.0), "count": 2}
    assert out["20-40"] == {"mae": pytest.approx(2.0), "count": 2}
    assert out["40+"] == {"mae": pytest.approx(5.0), "count": 2}
    assert out["overall"]["mae"] == pytest.approx(16.0 / 6)


def test_robustness_table_bins_by_y_error_with_shares():
    z_gt = np.full(8, 20.0)
    z = z_gt + np.array([0.5, 0.5, 1.0, 1.0, 2.0, 3.0, 4.0, 8.0])
    y_gt = np.full(8, 1.65)
    y = y_gt + np.array([0.05, -0.09, 0.15, -0.12, 0.25, 0.35, -0.45, 1.0])
    out = robustness_table(z, z_gt, y, y_gt)
    assert list(out) == ["0-0.1", "0.1-0.2", "0.2-0.3", "0.3-0.4", "0.4+", "overall"]
    assert [out[k]["count"] for k in list(out)[:5]] == [2, 2, 1, 1, 2]
    assert sum(out[k]["share"] for k in list(out)[:5]) == pytest.approx(100.0)
    assert out["0-0.1"]["share"] == pytest.approx(25.0)
    assert out["0.4+"]["depth_mae"] == pytest.approx(6.0)
    assert out["overall"]["depth_mae"] == pytest.approx(20.0 / 8)
    empty = robustness_table([], [], [], [])
    assert math.isnan(empty["overall"]["depth_mae"])


# ------------------------------------------------------------------------------------------------------------
# depth_mae, y_glo_mae: inputs, one object, empty sets and result types
# ------------------------------------------------------------------------------------------------------------


def test_maes_detach_a_tensor_that_requires_grad():
    """A torch tensor with requires_grad is detached before conversion: MAE = (1 + 2 + 0) / 3 = 1."""
    z = torch.tensor([11.0, 18.0, 30.0], requires_grad=True)
    gt = torch.tensor([10.0, 20.0, 30.0])
    # |11-10| = 1, |18-20| = 2, |30-30| = 0 -> 3 / 3 = 1.0
    assert depth_mae(z, gt) == pytest.approx(1.0)
    assert y_glo_mae(z, gt) == pytest.approx(1.0)


def test_single_object_is_averaged_not_nan():
    """One object is a non-empty set: its MAE is its own error and ESOP is 0 or 100."""
    # |12 - 10| = 2
    assert depth_mae([12.0], [10.0]) == pytest.approx(2.0)
    # errors +1 and -1: opposite -> 100 %
    assert esop([11.0], [9.0], [10.0]) == pytest.approx(100.0)
    # two branches, one object: [|11-10|, |7-10|] = [1, 3]
    np.testing.assert_allclose(depth_mae(np.array([[11.0, 7.0]]), np.array([10.0])), [1.0, 3.0])


def test_empty_multi_branch_mae_is_a_nan_per_branch():
    """``[0, K]`` predictions give a float64 array of K nans (one per branch), not a scalar nan."""
    out = depth_mae(np.zeros((0, 3)), np.zeros(0))
    assert isinstance(out, np.ndarray)
    assert out.shape == (3,)
    assert out.dtype == np.float64
    assert np.isnan(out).all()


def test_scalar_results_are_python_floats():
    """Scalar means (empty or not) come back as plain Python floats, not numpy scalars or 0-d arrays."""
    empty = depth_mae([], [])
    assert type(empty) is float
    assert math.isnan(empty)
    # |11-10| = 1, |9-10| = 1 -> 2 / 2 = 1.0
    one = depth_mae([11.0, 9.0], [10.0, 10.0])
    assert type(one) is float
    assert one == 1.0
    # |1.5 - 1.25| = 0.25 (exact in binary)
    y = y_glo_mae([1.5], [1.25])
    assert type(y) is float
    assert y == 0.25


# ------------------------------------------------------------------------------------------------------------
# flip_depths
# ------------------------------------------------------------------------------------------------------------


def test_flip_of_integer_depths_is_float_and_not_truncated():
    """Integer depths are converted to float64 first, so the reflection 2 z* - z keeps its fraction."""
    z = [10, 20]  # Python ints
    gt = [10.25, 19.5]
    flipped, mask = flip_depths(z, gt, 1.0)
    # 2 * 10.25 - 10 = 10.5, 2 * 19.5 - 20 = 19.0
    assert mask.tolist() == [True, True]
    assert flipped.dtype == np.float64
    np.testing.assert_array_equal(flipped, [10.5, 19.0])


def test_flip_default_seed_is_zero():
    """Without ``seed`` the objects are drawn by ``default_rng(0)``: its permutation of 4 starts with 2."""
    z = np.array([11.0, 12.0, 13.0, 14.0])
    gt = np.full(4, 10.0)
    # k = round(0.25 * 4) = 1; default_rng(0).permutation(4) = [2, 0, 1, 3] -> object 2 is flipped
    flipped, mask = flip_depths(z, gt, 0.25)
    assert mask.tolist() == [False, False, True, False]
    # 2 * 10 - 13 = 7
    np.testing.assert_array_equal(flipped, [11.0, 12.0, 7.0, 14.0])


def test_flip_fraction_out_of_range_message():
    """A fraction outside [0, 1] raises ValueError quoting the range and the given value."""
    with pytest.raises(ValueError, match=re.escape("fraction must be in [0, 1], got 1.5")):
        flip_depths([10.0], [10.0], 1.5)
    with pytest.raises(ValueError, match=re.escape("fraction must be in [0, 1], got -0.1")):
        flip_depths([10.0], [10.0], -0.1)


# ------------------------------------------------------------------------------------------------------------
# esop_table
# ------------------------------------------------------------------------------------------------------------


def test_esop_table_unknown_reference_raises_key_error_naming_branches():
    """A missing reference raises KeyError naming it and listing the branches, comma separated."""
    gt = [10.0]
    with pytest.raises(KeyError, match=re.escape("reference branch 'ref' not among dir, comp")):
        esop_table({"dir": [11.0], "comp": [9.0]}, "ref", gt)


# ------------------------------------------------------------------------------------------------------------
# mae_by_distance
# ------------------------------------------------------------------------------------------------------------


def test_mae_by_distance_overall_entry_has_count():
    """The ``overall`` entry holds the MAE over all objects and their count."""
    gt = np.array([5.0, 25.0, 50.0])
    pred = np.array([6.0, 23.0, 53.0])
    # errors 1, 2, 3 -> bins 0-20: 1, 20-40: 2, 40+: 3; overall 6 / 3 = 2
    out = mae_by_distance(pred, gt)
    assert out["0-20"] == {"mae": pytest.approx(1.0), "count": 1}
    assert out["overall"] == {"mae": pytest.approx(2.0), "count": 3}


# ------------------------------------------------------------------------------------------------------------
# robustness_table
# ------------------------------------------------------------------------------------------------------------


def test_robustness_errors_on_a_bin_edge_fall_in_the_upper_bin():
    """Bins are ``[lo, hi)``: a y error exactly 0, 0.1, 0.2 or 0.4 lands in the bin it opens, once."""
    y_gt = np.zeros(4)
    y = np.array([0.0, 0.1, 0.2, 0.4])  # |y - 0| is exactly the edge literal
    z_gt = np.full(4, 20.0)
    z = z_gt + np.array([1.0, 2.0, 3.0, 4.0])
    out = robustness_table(z, z_gt, y, y_gt)
    # one object each in 0-0.1, 0.1-0.2, 0.2-0.3, 0.4+; share = 100 * 1 / 4 = 25
    assert out["0-0.1"] == {"share": pytest.approx(25.0), "count": 1, "depth_mae": pytest.approx(1.0)}
    assert out["0.1-0.2"] == {"share": pytest.approx(25.0), "count": 1, "depth_mae": pytest.approx(2.0)}
    assert out["0.2-0.3"] == {"share": pytest.approx(25.0), "count": 1, "depth_mae": pytest.approx(3.0)}
    assert out["0.3-0.4"]["count"] == 0
    assert out["0.3-0.4"]["share"] == pytest.approx(0.0)
    assert math.isnan(out["0.3-0.4"]["depth_mae"])
    assert out["0.4+"] == {"share": pytest.approx(25.0), "count": 1, "depth_mae": pytest.approx(4.0)}
    # overall: share 100, count 4, MAE (1 + 2 + 3 + 4) / 4 = 2.5
    assert out["overall"] == {"share": 100.0, "count": 4, "depth_mae": pytest.approx(2.5)}


def test_robustness_empty_gives_nan_shares_without_warnings():
    """No samples: every share and MAE is nan, counts are 0, and no numpy warning is raised."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = robustness_table([], [], [], [])
    for key in ["0-0.1", "0.1-0.2", "0.2-0.3", "0.3-0.4", "0.4+", "overall"]:
        assert out[key]["count"] == 0
        assert math.isnan(out[key]["share"])
        assert math.isnan(out[key]["depth_mae"])
