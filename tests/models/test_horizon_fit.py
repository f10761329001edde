"""The horizon fit (monocd.models.horizon_fit) against hand computations: column ranges, column maxima,
total least squares with its slope clamp, RANSAC draws, thresholds and fallbacks, and ``fit_horizon``'s
argument plumbing. The RANSAC draws are replayed by hand with ``tests.models.helpers.first_pair``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monocd.models.horizon_fit import (
    column_maxima,
    fit_horizon,
    fit_line_ransac,
    fit_line_tls,
    released_columns,
    valid_columns,
)
from tests.models.helpers import first_pair, line_through, max_pair_score


def tls64(u, v, w):
    """Weighted total least squares in float64 by the formula: centroid, then
    theta = 0.5 atan2(2 s_uv, s_uu - s_vv), k = tan(theta), b = mu_v - k mu_u."""
    u, v, w = (np.asarray(x, dtype=np.float64) for x in (u, v, w))
    mu_u, mu_v = (w * u).sum() / w.sum(), (w * v).sum() / w.sum()
    du, dv = u - mu_u, v - mu_v
    s_uu, s_vv, s_uv = (w * du * du).sum(), (w * dv * dv).sum(), (w * du * dv).sum()
    k = math.tan(0.5 * math.atan2(2 * s_uv, s_uu - s_vv))
    return k, mu_v - k * mu_u


# ---------------------------------------------------------------- valid_columns / released_columns


def test_valid_columns_ceil_and_floor_bounds():
    """Columns ceil(pad_x/r) .. (pad_x+W-1)//r: pad 9, W 100 -> 3..27 (ceil(9/4)=3, 108//4=27);
    pad 8, W 100 -> 2..26 (107//4=26)."""
    pad = torch.tensor([[9, 0], [8, 5]])
    size = torch.tensor([[100, 64], [100, 64]])
    cols = valid_columns(pad, size, 40, 4)
    expect = torch.zeros(2, 40, dtype=torch.bool)
    expect[0, 3:28] = True
    expect[1, 2:27] = True
    assert torch.equal(cols, expect)


def test_valid_columns_bfloat16_pad_and_size_are_exact():
    """Pad or size in bfloat16 (KITTI-like W) are taken as integers before the sums: pad 6, W 1240 ->
    ceil(6/4)=2 .. (6+1239)//4=311 (in bfloat16 6+1240-1 would round to 1248 and give 312)."""
    pad = torch.tensor([[6, 0]])
    size = torch.tensor([[1240, 375]])
    expect = torch.zeros(1, 320, dtype=torch.bool)
    expect[0, 2:312] = True
    assert torch.equal(valid_columns(pad.to(torch.bfloat16), size, 320, 4), expect)
    assert torch.equal(valid_columns(pad, size.to(torch.bfloat16), 320, 4), expect)


def test_released_columns_bounds():
    """Release columns ceil(pad_x/r) <= u < Wo - ceil(pad_x/r): pad 8 -> 2..37, pad 9 -> 3..36 (Wo 40)."""
    pad = torch.tensor([[8, 0], [9, 3]])
    cols = released_columns(pad, 40, 4)
    expect = torch.zeros(2, 40, dtype=torch.bool)
    expect[0, 2:38] = True
    expect[1, 3:37] = True
    assert torch.equal(cols, expect)


def test_released_columns_bfloat16_pad_is_exact():
    """A bfloat16 pad of 256 px: ceil(256/4)=64 .. u < 160-64=96 (in bfloat16 256+3 would round to 260,
    giving 65)."""
    cols = released_columns(torch.tensor([[256, 0]], dtype=torch.bfloat16), 160, 4)
    expect = torch.zeros(1, 160, dtype=torch.bool)
    expect[0, 64:96] = True
    assert torch.equal(cols, expect)


# ---------------------------------------------------------------- column_maxima


def test_column_maxima_values_and_float_dtypes():
    """u is the column index, v the row of each column's maximum, weight the mask as 0/1 floats; all
    float32."""
    hz = torch.full((1, 1, 6, 4), -3.0)
    rows = [4, 0, 2, 5]
    for c, r in enumerate(rows):
        hz[0, 0, r, c] = 2.0
    mask = torch.tensor([[False, True, True, False]])
    u, v, w = column_maxima(hz, mask)
    assert u.dtype == v.dtype == w.dtype == torch.float32
    assert u.tolist() == [[0.0, 1.0, 2.0, 3.0]]
    assert v.tolist() == [[4.0, 0.0, 2.0, 5.0]]
    assert w.tolist() == [[0.0, 1.0, 1.0, 0.0]]


# ---------------------------------------------------------------- fit_line_tls


def test_tls_fractional_weights_use_the_true_weighted_mean():
    """Weights summing to less than 1 (0.05 on 10 points, sum 0.5) are normalised by their sum: the exact
    line v = 0.5 u + 2 comes back, and a noisy weighted set matches the float64 formula."""
    u = torch.arange(10.0)[None]
    k, b = fit_line_tls(u, 0.5 * u + 2.0, torch.full((1, 10), 0.05))
    torch.testing.assert_close(k, torch.tensor([0.5]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([2.0]), atol=1e-4, rtol=0)
    v = torch.tensor([[1.0, 3.0, 2.0, 5.0, 4.0, 7.0, 5.5, 9.0, 8.0, 10.0]])
    w = torch.tensor([[0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1]])  # sum 0.55
    k_ref, b_ref = tls64(u[0], v[0], w[0])
    k, b = fit_line_tls(u, v, w)
    torch.testing.assert_close(k, torch.tensor([k_ref], dtype=torch.float32), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([b_ref], dtype=torch.float32), atol=1e-4, rtol=0)


def test_tls_steep_slopes_clamp_to_plus_and_minus_1e6():
    """Points u = c v (v = 0..9) with c = +-4e-7 lie on v = u / c, slope +-2.5e6: clamped to exactly
    +-1e6, so b = mu_v - k mu_u = 4.5 -+ 1e6 * (+-4e-7 * 4.5) = 2.7."""
    v = torch.arange(10.0)
    u = torch.stack((4e-7 * v, -4e-7 * v))
    k, b = fit_line_tls(u, v.expand(2, 10), torch.ones(2, 10))
    assert k.tolist() == [1e6, -1e6]
    torch.testing.assert_close(b, torch.tensor([2.7, 2.7]), atol=1e-3, rtol=0)


def test_tls_recovers_lines_and_handles_vertical_and_degenerate_points():
    u = torch.arange(0.0, 50.0).expand(3, 50)
    v = torch.stack((0.1 * u[0] + 7.0, -0.3 * u[0] + 40.0, torch.full((50,), 3.0)))
    k, b = fit_line_tls(u, v, torch.ones(3, 50))
    torch.testing.assert_close(k, torch.tensor([0.1, -0.3, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([7.0, 40.0, 3.0]), atol=1e-4, rtol=0)
    # every point in one column (vertical) and a single point: finite
    k, b = fit_line_tls(torch.full((2, 50), 10.0), torch.stack((torch.arange(50.0), torch.zeros(50))),
                        torch.stack((torch.ones(50), torch.nn.functional.one_hot(torch.tensor(3), 50).float())))
    assert torch.isfinite(k).all() and torch.isfinite(b).all()


# ---------------------------------------------------------------- fit_line_ransac


def test_ransac_ignores_outlier_columns_and_repeats():
    g = torch.Generator().manual_seed(0)
    u = torch.arange(0.0, 80.0).expand(2, 80).clone()
    v = 0.05 * u + 20.0
    v[:, 10:30] = 70.0 + torch.rand(2, 20, generator=g)  # a quarter of the columns see clutter
    w = torch.ones(2, 80)
    k_ls, b_ls = fit_line_tls(u, v, w)
    k_r, b_r = fit_line_ransac(u, v, w, seed=3)
    assert (k_ls - 0.05).abs().max() > 0.1  # least squares is pulled away
    torch.testing.assert_close(k_r, torch.full((2,), 0.05), atol=1e-5, rtol=0)
    torch.testing.assert_close(b_r, torch.full((2,), 20.0), atol=1e-4, rtol=0)
    k_again, _ = fit_line_ransac(u, v, w, seed=3)
    assert torch.equal(k_r, k_again)


def general_points(B=2, N=120, seed=5):
    """Random float points in a 1000 px square, every third column invalid (weight 0)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(B, N, generator=g) * 1000
    v = torch.rand(B, N, generator=g) * 1000
    w = torch.ones(B, N)
    w[:, ::3] = 0.0
    return u, v, w


@pytest.mark.parametrize(("S", "seed"), [(256, 0), (7, 3)])
def test_ransac_ties_pick_the_first_drawn_pair(S, seed):
    """With no three valid points within the threshold of a line (checked by brute force) every hypothesis
    scores 2, so the fit is the line through the first distinct pair of the seeded draws (valid points in
    column order), whatever the global RNG state."""
    u, v, w = general_points()
    thr = 1e-3
    for r in range(2):
        assert max_pair_score(u[r], v[r], w[r], thr) == 2
    with torch.random.fork_rng():
        torch.manual_seed(12345)
        if S == 256 and seed == 0:
            k, b = fit_line_ransac(u, v, w, inlier_threshold=thr)  # the defaults
        else:
            k, b = fit_line_ransac(u, v, w, num_hypotheses=S, inlier_threshold=thr, seed=seed)
    for r in range(2):
        k_ref, b_ref = line_through(u[r], v[r], *first_pair(w[r], 2, r, S, seed))
        assert k[r].item() == pytest.approx(k_ref, rel=1e-3)
        assert b[r].item() == pytest.approx(b_ref, rel=1e-3, abs=1e-2)


def test_ransac_all_valid_rows_can_draw_the_last_point():
    """Three points in general position, all valid: the first draw pair of seed 0 is
    (floor(0.4963 * 3), floor(0.7682 * 3)) = (1, 2), so the fit is the line through points 1 and 2."""
    u = torch.tensor([[0.0, 10.0, 30.0]])
    v = torch.tensor([[5.0, 40.0, 12.0]])
    w = torch.ones(1, 3)
    assert first_pair(w[0], 1, 0, 256, 0) == (1, 2)
    k, b = fit_line_ransac(u, v, w, inlier_threshold=1e-3)
    # line through (10, 40) and (30, 12): k = -28 / 20 = -1.4, b = 40 + 14 = 54
    torch.testing.assert_close(k, torch.tensor([-1.4]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([54.0]), atol=1e-4, rtol=0)


def test_ransac_accepts_hypotheses_from_points_closer_than_one_pixel():
    """A = (0, 0), B = (1, 0), C = (0.5, 0.8) are pairwise at most 1 px apart; with threshold 0.5 each
    pair's line leaves the third point out (0.8 from AB, 0.85 from AC and BC), so all score 2 and the fit
    is the line through the first drawn pair (1, 2): B and C, k = 0.8 / -0.5 = -1.6, b = 1.6."""
    u = torch.tensor([[0.0, 1.0, 0.5]])
    v = torch.tensor([[0.0, 0.0, 0.8]])
    w = torch.ones(1, 3)
    assert max_pair_score(u[0], v[0], w[0], 0.5) == 2
    assert first_pair(w[0], 1, 0, 256, 0) == (1, 2)
    k, b = fit_line_ransac(u, v, w, inlier_threshold=0.5)
    torch.testing.assert_close(k, torch.tensor([-1.6]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([1.6]), atol=1e-4, rtol=0)


def test_ransac_default_threshold_is_one_pixel_inclusive():
    """21 points on v = 0 (u = 0..20), P = (10, 1) at distance exactly 1 and Q = (5, -1.5) at 1.5. With
    the default threshold 1 (inclusive) the best line v = 0 has 22 inliers (21 + P; no line through P or
    Q gets more than 12); TLS on them: mu_u = 220/22 = 10, mu_v = 1/22, s_uv = 0, so k = 0, b = 1/22."""
    u = torch.cat((torch.arange(21.0), torch.tensor([10.0, 5.0])))[None]
    v = torch.cat((torch.zeros(21), torch.tensor([1.0, -1.5])))[None]
    w = torch.ones(1, 23)
    assert max_pair_score(u[0], v[0], w[0], 1.0) == 22
    k, b = fit_line_ransac(u, v, w)
    torch.testing.assert_close(k, torch.zeros(1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b, torch.tensor([1.0 / 22]), atol=1e-5, rtol=0)


def test_ransac_ignores_zero_weight_points():
    """Weight-0 points are not candidates nor inliers: 10 of them on v = -0.5 u + 50 lose to the 6
    weighted points on v = 0.2 u + 10, which come back exactly."""
    u = torch.arange(16.0)[None]
    v = torch.where(u < 6, 0.2 * u + 10.0, -0.5 * u + 50.0)
    w = (u < 6).float()
    k, b = fit_line_ransac(u, v, w)
    torch.testing.assert_close(k, torch.tensor([0.2]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([10.0]), atol=1e-4, rtol=0)


def test_ransac_fallback_is_per_row():
    """Row 0 has a line (v = 0.5 u + 1), row 1 a single valid point (3, 7): no hypothesis of row 1 is a
    line, so row 1 falls back to the plain fit of its weights, the horizontal v = 7, while row 0 keeps
    its RANSAC fit."""
    u = torch.arange(8.0).expand(2, 8).clone()
    v = torch.stack((0.5 * u[0] + 1.0, torch.full((8,), 7.0)))
    w = torch.stack((torch.ones(8), torch.nn.functional.one_hot(torch.tensor(3), 8).float()))
    k, b = fit_line_ransac(u, v, w)
    torch.testing.assert_close(k, torch.tensor([0.5, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(b, torch.tensor([1.0, 7.0]), atol=1e-4, rtol=0)


# ---------------------------------------------------------------- fit_horizon


def test_horizon_fit_uses_only_unpadded_columns():
    pad = torch.tensor([[8, 0]])
    size = torch.tensor([[100, 64]])
    cols = valid_columns(pad, size, 40, 4)
    assert cols[0].nonzero()[[0, -1], 0].tolist() == [2, 26]  # ceil(8/4) .. (8 + 99)//4
    hz = torch.full((1, 1, 16, 40), -5.0)
    hz[0, 0, 5, :] = 5.0  # the line v_out = 5
    hz[0, 0, 15, :2] = 9.0  # padded columns hold garbage
    hz[0, 0, 0, 27:] = 9.0
    k, b_h = fit_horizon(hz, pad=pad, image_size=size, down_ratio=4)
    torch.testing.assert_close(k, torch.zeros(1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b_h, torch.tensor([20.0]), atol=1e-4, rtol=0)  # 4 * 5 - pad_y


def horizon_scene(seed=0):
    """Heatmap [2, 1, 1000, 40] with one peak per column at a random integer row; pads (8, 3) and (4, 0),
    W = 100, so the valid columns are 2..26 and 1..25."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.randint(0, 1000, (2, 40), generator=g)
    hz = torch.full((2, 1, 1000, 40), -5.0)
    hz.scatter_(2, rows[:, None, None, :], 5.0)
    pad = torch.tensor([[8, 3], [4, 0]])
    size = torch.tensor([[100, 64], [100, 64]])
    return hz, rows.float(), pad, size


def to_image(k, b_out, pad, r=4):
    """Output-map line to image pixels: b_h = r b_out + k pad_x - pad_y."""
    return k, r * b_out + k * float(pad[0]) - float(pad[1])


@pytest.mark.parametrize(("S", "seed"), [(None, None), (7, None), (None, 3)])
def test_fit_horizon_ransac_passes_hypotheses_and_seed(S, seed):
    """With threshold 1e-3 and no three column maxima collinear (brute force), RANSAC returns the line
    through the first distinct drawn pair (draws of torch.rand((2, S, 2)) seeded with seed; defaults
    S = 256, seed 0), converted to image pixels."""
    hz, rows, pad, size = horizon_scene()
    u = torch.arange(40.0)
    mask = valid_columns(pad, size, 40, 4).float()
    kw = {}
    if S is not None:
        kw["ransac_hypotheses"] = S
    if seed is not None:
        kw["seed"] = seed
    k, b_h = fit_horizon(hz, pad=pad, image_size=size, method="ransac", ransac_threshold=1e-3, **kw)
    for r in range(2):
        assert max_pair_score(u, rows[r], mask[r], 1e-3) == 2
        pair = first_pair(mask[r], 2, r, S or 256, seed or 0)
        k_ref, b_ref = to_image(*line_through(u, rows[r], *pair), pad[r])
        assert k[r].item() == pytest.approx(k_ref, rel=1e-4, abs=1e-6)
        assert b_h[r].item() == pytest.approx(b_ref, rel=1e-4, abs=1e-2)


def test_fit_horizon_ransac_passes_the_threshold():
    """With a threshold larger than the map every valid column maximum is an inlier, so the RANSAC fit is
    the TLS of all of them (float64 formula), in image pixels."""
    hz, rows, pad, size = horizon_scene()
    u = torch.arange(40.0)
    mask = valid_columns(pad, size, 40, 4).float()
    k, b_h = fit_horizon(hz, pad=pad, image_size=size, method="ransac", ransac_threshold=1e4)
    for r in range(2):
        k_ref, b_ref = to_image(*tls64(u, rows[r], mask[r]), pad[r])
        assert k[r].item() == pytest.approx(k_ref, rel=1e-4, abs=1e-6)
        assert b_h[r].item() == pytest.approx(b_ref, rel=1e-4, abs=1e-2)


def test_fit_horizon_rejects_unknown_method_with_message():
    """An unknown method raises ValueError naming the allowed methods and the bad value."""
    hz, _, pad, size = horizon_scene()
    with pytest.raises(ValueError, match=r"horizon fit method must be one of \('ls', 'ransac'\), got 'lsq'"):
        fit_horizon(hz, pad=pad, image_size=size, method="lsq")


def test_fit_horizon_float64_pad_gives_float32_line():
    """A float64 pad gives the same float32 line: v_out = 5 on columns 2..26 -> k = 0,
    b_h = 4 * 5 + 0 * 8 - 3 = 17."""
    hz = torch.full((1, 1, 16, 40), -5.0)
    hz[0, 0, 5, :] = 5.0
    k, b_h = fit_horizon(hz, pad=torch.tensor([[8.0, 3.0]], dtype=torch.float64),
                         image_size=torch.tensor([[100, 64]]))
    assert k.dtype == b_h.dtype == torch.float32
    torch.testing.assert_close(k, torch.zeros(1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b_h, torch.tensor([17.0]), atol=1e-4, rtol=0)


def test_ransac_zero_threshold_keeps_a_single_exact_inlier():
    """A degenerate hypothesis scores -1 and the fallback needs a best score of 0. With ``inlier_threshold=0``
    only points at an orthogonal distance of exactly 0 in float32 count; for these three points (found by
    search) the 8 hypotheses of seed 2 keep at most one exact inlier each (float32 rounding leaves each pair's
    own points off their line by ~1e-6), and some draws repeat a point (a degenerate hypothesis). The best
    usable hypothesis scores 1 and its one inlier is point 2, so the fit is TLS on that point alone:
    centroid = the point, s_uv = s_uu - s_vv = 0, theta = atan2(0, 0) / 2 = 0, k = 0, b = v_2. Scoring a
    degenerate hypothesis +1 (every point is at distance 0 of its null line) or falling back at a best
    score of 1 would fit all three points instead (k = 2.04 in float64 TLS)."""
    u = torch.tensor([[51.85218048095703, 69.76676177978516, 80.00113677978516]])
    v = torch.tensor([[16.10294532775879, 28.226858139038086, 68.16085815429688]])
    w = torch.ones(1, 3)
    k, b = fit_line_ransac(u, v, w, num_hypotheses=8, inlier_threshold=0.0, seed=2)
    assert float(k) == 0.0 and float(b) == float(v[0, 2])
    k_all, _ = tls64(u[0].tolist(), v[0].tolist(), [1.0, 1.0, 1.0])
    assert abs(k_all - 2.04) < 0.01
