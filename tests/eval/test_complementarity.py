"""Complementarity metrics on hand-made arrays."""

from __future__ import annotations

import math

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
