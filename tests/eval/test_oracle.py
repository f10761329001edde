"""The oracle study's geometry: exact with true inputs, and the hand-derived effect of each injected error."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.data.synthetic import PROFILES
from monocd.eval.oracle import InputErrors, run_oracle, sample_cars, summarize
from monocd.geometry import Calibration

SIZE = (416, 128)
N = 4000


@pytest.fixture(scope="module")
def on_plane():
    return {p: sample_cars(N, profile=p, size=SIZE, seed=1, jitter=False) for p in PROFILES}


def _mid_minus_cy(cars) -> torch.Tensor:
    """True midpoint row of the centre segment minus c_v: the sign of Eq. 14's denominator."""
    return (cars.uv[:, 0, 1] + cars.uv[:, 1, 1]) / 2 - Calibration(cars.p2).cy


@pytest.mark.parametrize("profile", list(PROFILES))
def test_true_inputs_give_exact_depths(on_plane, profile):
    cars = on_plane[profile]
    assert len(cars.depth) > 1000
    r = run_oracle(cars, InputErrors())
    assert r.err_key.abs().max() < 1e-9 and r.err_comp.abs().max() < 1e-9
    s = summarize(r)["all"]
    assert s["esop_pct"] == 0.0 and s["mae_key_m"] < 1e-9


def test_height_error_alone_follows_the_hand_formulas(on_plane):
    """dz_key = (z + tz) e_H / H and dz_comp = -fy e_H / (2 (v_m - c_v)), exactly (both depths are linear in H);
    so the errors have opposite signs iff v_m > c_v, and Eq. 2 with oracle sigmas cancels them."""
    cars, sd = on_plane["kitti"], 0.14
    r = run_oracle(cars, InputErrors(height_m=sd), seed=3)
    calib = Calibration(cars.p2)
    e_h = r.err_key * cars.dims[:, 0] / (cars.depth + calib.tz)  # the injected error, from Eq. 13's formula
    assert abs(float(e_h.mean())) < 4 * sd / math.sqrt(len(e_h)) and float(e_h.std()) == pytest.approx(sd, rel=0.06)
    den = _mid_minus_cy(cars)
    torch.testing.assert_close(r.err_comp, -calib.fy * e_h / (2 * den), rtol=1e-7, atol=1e-9)
    # the oracle sigmas: |d z / d H| times the sd
    torch.testing.assert_close(r.sigma_key, (cars.depth + calib.tz) / cars.dims[:, 0] * sd)
    torch.testing.assert_close(r.sigma_comp, calib.fy / (2 * den.abs()) * sd)
    below = den > 0
    assert ((r.err_key * r.err_comp < 0) == below).all()
    assert r.err_merge[below].abs().max() < 1e-9  # weights b / (a + b), a / (a + b) for errors a e, -b e
    s = summarize(r)
    assert s["all"]["esop_pct"] == pytest.approx(100.0 * float(below.double().mean()))
    for label, b in s["by_drop"].items():  # N > 0.3 m: every car below the principal row
        if label in ("0.3-0.6", "0.6-0.9", "0.9-1.2", "1.2+"):
            assert b["esop_pct"] == 100.0 and b["gain_merge_pct"] == pytest.approx(100.0)
    assert s["by_drop"]["<0"]["cars"] == 0 or s["by_drop"]["<0"]["esop_pct"] == 0.0


def test_y_error_moves_only_the_complementary_depth(on_plane):
    """dz_comp = fy e_y / (v_m - c_v) exactly (Eq. 14 is linear in y); Eq. 13 does not see y."""
    cars, sd = on_plane["stress"], 0.1
    r = run_oracle(cars, InputErrors(y_glo_m=sd), seed=4)
    assert r.err_key.abs().max() < 1e-9
    e_y = r.err_comp * _mid_minus_cy(cars) / Calibration(cars.p2).fy
    assert abs(float(e_y.mean())) < 4 * sd / math.sqrt(len(e_y)) and float(e_y.std()) == pytest.approx(sd, rel=0.06)
    assert summarize(r)["all"]["esop_pct"] == 0.0  # no keypoint error: no opposite sign


def test_row_errors_split_as_designed(on_plane):
    cars = on_plane["kitti"]
    common = run_oracle(cars, InputErrors(row_common_px=1.0), seed=5)
    assert common.err_key.abs().max() < 1e-9 and common.err_comp.abs().mean() > 0.1  # same segment length
    diff = run_oracle(cars, InputErrors(row_diff_px=1.0), seed=5)
    calib = Calibration(cars.p2)
    dv = cars.uv[:, 0, 1] - cars.uv[:, 1, 1]
    # Eq. 13 with the segment lengthened by e: z' + tz = fy H / (dv + e), so e = fy H / (z' + tz) - dv
    e = calib.fy * cars.dims[:, 0] / (cars.depth + diff.err_key + calib.tz) - dv
    assert float(e.std()) == pytest.approx(1.0, rel=0.06)


def test_label_offsets_reach_only_the_complementary_depth():
    cars = sample_cars(N, profile="kitti", size=SIZE, seed=1)
    lim = PROFILES["kitti"].max_ground_jitter_m
    assert cars.jitter_sd == PROFILES["kitti"].ground_jitter_m
    r = run_oracle(cars, InputErrors())
    assert r.err_key.abs().max() < 1e-9
    # the y the plane gives at the bottom pixel differs from the label's by the offset, plus the change of the
    # tilted plane's height between the label's ground position and where the ray meets the plane (that point
    # lies z * offset / height nearer or farther: up to ~6 m at 65 m, ~0.2 m of height at 2 deg)
    e_y = r.err_comp * _mid_minus_cy(cars) / Calibration(cars.p2).fy
    assert float(e_y.abs().max()) < 1.5 * lim and float(e_y.std()) == pytest.approx(cars.jitter_sd, rel=0.15)
