import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from monocd.geometry import (
    Calibration,
    box_keypoints,
    complementary_depth,
    complementary_depths,
    depth_ensemble,
    depth_from_height,
    flat_plane,
    ground_point,
    horizon_to_plane,
    keypoint_depth,
    keypoint_depths,
    plane_to_horizon,
    y_glo,
)
from tests.conftest import FIXTURE_IDS, fixture_camera_and_plane

# The horizons the fixture README states for the three planes files.
README_HORIZONS = {"000000": (-0.0073, 165.9), "000001": (-0.0116, 179.5), "000002": (0.0032, 187.5)}


fixture = fixture_camera_and_plane


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_fixture_planes_give_readme_horizons(frame):
    calib, plane = fixture(frame)
    k, b = plane_to_horizon(plane, calib)
    k_readme, b_readme = README_HORIZONS[frame]
    assert float(k) == pytest.approx(k_readme, abs=5e-5)
    assert float(b) == pytest.approx(b_readme, abs=0.1)
    # the horizon is the vanishing line: points running off to infinity along the plane project onto it
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    p1 = ground_point(plane, calib, t(600.0), t(300.0))
    for u2 in (100.0, 600.0, 1100.0):
        p2 = ground_point(plane, calib, t(u2), t(float(b) + 30))
        uv, _ = calib.project(p1 + 1e7 * (p2 - p1))
        assert float(uv[1]) == pytest.approx(float(k * uv[0] + b), abs=0.01)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_plane_horizon_plane_recovers_normal(frame):
    calib, plane = fixture(frame)
    k, b = plane_to_horizon(plane, calib)
    back = horizon_to_plane(k, b, calib, camera_height=float(plane[3]))
    torch.testing.assert_close(back, plane, rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(pitch=st.floats(-0.1, 0.1), roll=st.floats(-0.1, 0.1), h=st.floats(1.0, 2.5),
       fx=st.floats(400, 1500), cx=st.floats(200, 900), cy=st.floats(100, 400))
def test_plane_horizon_round_trip_property(pitch, roll, h, fx, cx, cy):
    calib = Calibration(torch.tensor([[fx, 0, cx, 40.0], [0, fx * 1.01, cy, 0.2], [0, 0, 1, 0.003]],
                                     dtype=torch.float64))
    n = torch.tensor([math.sin(roll), -math.cos(roll) * math.cos(pitch), math.sin(pitch)], dtype=torch.float64)
    plane = torch.cat((n / n.norm(), torch.tensor([h], dtype=torch.float64)))
    k, b = plane_to_horizon(plane, calib)
    torch.testing.assert_close(horizon_to_plane(k, b, calib, h), plane, rtol=0, atol=1e-10)
    k2, b2 = plane_to_horizon(horizon_to_plane(k, b, calib, h), calib)
    assert float(k2) == pytest.approx(float(k), abs=1e-12) and float(b2) == pytest.approx(float(b), abs=1e-8)


def boxes_on_plane(plane, calib, n=20, seed=0):
    """Boxes standing on ``plane``: bottom centre = where the ray through a random road pixel meets it."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, generator=g, dtype=torch.float64) * 1000 + 100
    v = torch.rand(n, generator=g, dtype=torch.float64) * 150 + 200  # below the horizon
    bottom = ground_point(plane, calib, u, v)  # [n, 3]
    dims = torch.stack([torch.rand(n, generator=g, dtype=torch.float64) * 0.5 + 1.3,
                        torch.full((n,), 1.6, dtype=torch.float64),
                        torch.rand(n, generator=g, dtype=torch.float64) + 3.5], dim=-1)
    ry = torch.rand(n, generator=g, dtype=torch.float64) * 6 - 3
    return bottom, dims, ry


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_y_glo_at_projected_bottom_centre(frame):
    calib, plane = fixture(frame)
    bottom, dims, ry = boxes_on_plane(plane, calib)
    uv, _ = calib.project(bottom)
    y = y_glo(plane, calib, uv[:, 0], uv[:, 1])
    torch.testing.assert_close(y, bottom[:, 1], rtol=0, atol=1e-9)
    # on the plane: a x + b y + c z + d = 0
    assert ((bottom * plane[:3]).sum(-1) + plane[3]).abs().max() < 1e-9


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_keypoint_and_complementary_depths_exact(frame):
    calib, plane = fixture(frame)
    bottom, dims, ry = boxes_on_plane(plane, calib)
    kps = box_keypoints(bottom, dims, ry)  # [n, 10, 3]
    uv, _ = calib.project(kps)
    H = dims[:, 0]
    z_true = bottom[:, 2]
    zk = keypoint_depths(uv[..., 1], H, calib)  # [n, 3]
    yg = y_glo(plane, calib, uv[:, 8, 0], uv[:, 8, 1])
    zc = complementary_depths(uv[..., 1], H, yg, calib)
    for z in (zk, zc):
        # corner groups: each vertical edge has its own depth; the group averages them
        z_edges = kps[..., 2]
        expect = torch.stack([z_true, (z_edges[:, 0] + z_edges[:, 2]) / 2, (z_edges[:, 1] + z_edges[:, 3]) / 2], -1)
        torch.testing.assert_close(z, expect, rtol=0, atol=1e-4)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_height_error_has_opposite_signs(frame):
    """Paper Fig. 1b / Eqs. 13-14: H enters z_key with + and z_comp with -."""
    calib, plane = fixture(frame)
    bottom, dims, ry = boxes_on_plane(plane, calib)
    uv, _ = calib.project(box_keypoints(bottom, dims, ry))
    yg = y_glo(plane, calib, uv[:, 8, 0], uv[:, 8, 1])
    z_true = bottom[:, 2]
    for dh in (0.1, -0.1):
        H = dims[:, 0] + dh
        e_key = keypoint_depths(uv[..., 1], H, calib)[:, 0] - z_true
        e_comp = complementary_depths(uv[..., 1], H, yg, calib)[:, 0] - z_true
        assert (e_key * e_comp < 0).all()
        assert (torch.sign(e_key) == math.copysign(1, dh)).all()


def test_depth_from_height_inverts_projection():
    calib, _ = fixture("000001")
    p = torch.tensor([[3.0, 1.2, 25.0], [-6.0, 0.4, 9.0]], dtype=torch.float64)
    uv, _ = calib.project(p)
    torch.testing.assert_close(depth_from_height(p[:, 1], uv[:, 1], calib), p[:, 2], rtol=0, atol=1e-9)


def test_depth_ensemble():
    depths = torch.tensor([[10.0, 12.0, 20.0]])
    sigmas = torch.tensor([[1.0, 1.0, 2.0]])
    z, s = depth_ensemble(depths, sigmas)
    w = torch.tensor([1, 1, 0.5]) / 2.5
    assert float(z) == pytest.approx(float((w * depths).sum()))
    assert float(s) == pytest.approx(3 / 2.5)  # harmonic mean of the sigmas
    z, s = depth_ensemble(depths, sigmas, mask=torch.tensor([[True, False, True]]))
    assert float(z) == pytest.approx((10 + 0.5 * 20) / 1.5)
    z_all, _ = depth_ensemble(depths, sigmas, mask=torch.zeros(1, 3, dtype=torch.bool))
    assert float(z_all) == pytest.approx(float(depth_ensemble(depths, sigmas)[0]))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(1, 80), st.floats(0.01, 10)), min_size=1, max_size=7))
def test_depth_ensemble_is_a_convex_combination(pairs):
    d = torch.tensor([p[0] for p in pairs], dtype=torch.float64)
    s = torch.tensor([p[1] for p in pairs], dtype=torch.float64)
    z, sig = depth_ensemble(d, s)
    assert d.min() - 1e-9 <= z <= d.max() + 1e-9
    assert s.min() - 1e-9 <= sig <= s.max() + 1e-9


def test_flat_plane_horizon_is_the_principal_row():
    calib, _ = fixture("000000")
    k, b = plane_to_horizon(flat_plane(), calib)
    assert float(k) == 0 and float(b) == pytest.approx(float(calib.cy))
    np.testing.assert_allclose(flat_plane(1.7).numpy(), [0, -1, 0, 1.7])


# -- hand computations of Eqs. 12-14 ------------------------------------------------------------------------
def test_y_glo_equals_eq12_closed_form():
    """Paper Eq. 12 (no translation column): ``y_glo = -h / (A n + C m + B)`` with
    ``n = fy (u_b - cu) / (fx (v_b - cv))``, ``m = fy / (v_b - cv)``, ``A = F k fx / fy``, ``B = -F``,
    ``C = F (k cu + b_h - cv) / fy`` and ``F = (1 + (k fx / fy)^2 + ((k cu + b_h - cv) / fy)^2)^(-1/2)``."""
    fx, fy, cu, cv, h = 720.0, 707.0, 610.0, 175.0, 1.65
    calib = Calibration.from_intrinsics(fx, fy, cu, cv)
    for k, b_h in ((0.0, cv), (-0.012, 168.0), (0.02, 190.0)):
        plane = horizon_to_plane(torch.tensor(k, dtype=torch.float64), torch.tensor(b_h, dtype=torch.float64),
                                 calib, h)
        for u_b, v_b in ((300.0, 260.0), (900.0, 320.0), (610.0, 200.0)):
            F = (1 + (k * fx / fy) ** 2 + ((k * cu + b_h - cv) / fy) ** 2) ** -0.5
            A, B, C = F * k * fx / fy, -F, F * (k * cu + b_h - cv) / fy
            n = fy * (u_b - cu) / (fx * (v_b - cv))
            m = fy / (v_b - cv)
            expect = -h / (A * n + C * m + B)
            got = y_glo(plane, calib, torch.tensor(u_b, dtype=torch.float64), torch.tensor(v_b, dtype=torch.float64))
            assert float(got) == pytest.approx(expect, rel=1e-12), (k, b_h, u_b, v_b)
    # the flat road at the principal row's horizon: y_glo is the camera height everywhere
    assert float(y_glo(flat_plane(h), calib, torch.tensor(100.0, dtype=torch.float64),
                       torch.tensor(300.0, dtype=torch.float64))) == pytest.approx(h, rel=1e-12)


@pytest.mark.parametrize("frame", FIXTURE_IDS)
def test_y_glo_with_the_full_p2_solves_ray_and_plane(frame):
    # with the translation column: P2[:, :3] X + P2[:, 3] = w (u, v, 1) and n . X + d = 0, a 4x4 system
    calib, plane = fixture(frame)
    P, pl = calib.P.numpy(), plane.numpy()
    for u, v in ((100.0, 250.0), (640.0, 370.0), (1100.0, 200.0)):
        A = np.zeros((4, 4))
        A[:3, :3], A[:3, 3], A[3, :3] = P[:, :3], -np.array([u, v, 1.0]), pl[:3]
        X = np.linalg.solve(A, np.concatenate([-P[:, 3], [-pl[3]]]))
        t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
        np.testing.assert_allclose(ground_point(plane, calib, t(u), t(v)).numpy(), X[:3], rtol=1e-12, atol=1e-9)
        assert float(y_glo(plane, calib, t(u), t(v))) == pytest.approx(X[1], rel=1e-12)


# A KITTI-like camera with its translation column: Eq. 13 / 14 are written with (ty, tz) below.
P2_T = torch.tensor([[707.0, 0.0, 604.0, 45.8], [0.0, 707.0, 180.5, -0.35], [0.0, 0.0, 1.0, 0.005]],
                    dtype=torch.float64)
FY, CY, TY, TZ = 707.0, 180.5, -0.35, 0.005


def eq13(v_b, v_t, H):
    return FY * H / (v_b - v_t) - TZ


def eq14(v_b, v_t, H, y_g):
    v_m = (v_b + v_t) / 2
    return (FY * (y_g - H / 2) + TY - v_m * TZ) / (v_m - CY)


def _t(x):
    return torch.tensor(x, dtype=torch.float64)


@pytest.mark.parametrize(("v_b", "v_t", "H", "y_g"), [
    (260.0, 200.0, 1.5, 1.65),   # N = y_glo - H/2 = 0.9 > 0: centre below the camera, rows below cy
    (150.0, 60.0, 3.6, 1.2),     # N = -0.6 < 0: a tall box whose centre is above the camera, rows above cy
])
@pytest.mark.parametrize(("d_b", "d_t"), [(0.0, 0.0), (2.0, 0.0), (-2.0, 0.0), (0.0, 2.0), (0.0, -2.0), (1.5, 1.5)])
def test_keypoint_and_complementary_depth_values_under_row_noise(v_b, v_t, H, y_g, d_b, d_t):
    calib = Calibration(P2_T)
    zk = keypoint_depth(_t(v_b + d_b), _t(v_t + d_t), _t(H), calib)
    zc = complementary_depth(_t(v_b + d_b), _t(v_t + d_t), _t(H), _t(y_g), calib)
    assert float(zk) == pytest.approx(eq13(v_b + d_b, v_t + d_t, H), rel=1e-12)
    assert float(zc) == pytest.approx(eq14(v_b + d_b, v_t + d_t, H, y_g), rel=1e-12)
    assert float(zc) > 0 and float(zk) > 0


def test_sign_of_the_errors_under_row_and_height_noise():
    """Hand-derived signs (Eq. 13 / 14): z_key = fy H / (v_b - v_t) depends on the segment length only,
    z_comp = fy N / (v_m - cy) on its midpoint row, with N = y_glo - H/2.

    - a shift of both rows (the same d): z_key is unchanged; z_comp falls for N > 0 and rises for N < 0;
    - the top row down (v_t + d): z_key rises; z_comp falls for N > 0 (opposite signs, complementary) and
      rises for N < 0 (the same sign: no complementarity above the camera);
    - H + dH: z_key rises; z_comp falls for N > 0 and rises for N < 0.
    """
    calib = Calibration(P2_T)
    cases = {"N>0": (260.0, 200.0, 1.5, 1.65), "N<0": (150.0, 60.0, 3.6, 1.2)}
    sign_n = {"N>0": 1.0, "N<0": -1.0}
    for name, (v_b, v_t, H, y_g) in cases.items():
        assert math.copysign(1, y_g - H / 2) == sign_n[name]
        zk0 = float(keypoint_depth(_t(v_b), _t(v_t), _t(H), calib))
        zc0 = float(complementary_depth(_t(v_b), _t(v_t), _t(H), _t(y_g), calib))
        d = 3.0
        zk = float(keypoint_depth(_t(v_b + d), _t(v_t + d), _t(H), calib))
        zc = float(complementary_depth(_t(v_b + d), _t(v_t + d), _t(H), _t(y_g), calib))
        assert zk == pytest.approx(zk0, rel=1e-12)
        assert math.copysign(1, zc - zc0) == -sign_n[name]
        zk = float(keypoint_depth(_t(v_b), _t(v_t + d), _t(H), calib))
        zc = float(complementary_depth(_t(v_b), _t(v_t + d), _t(H), _t(y_g), calib))
        assert zk > zk0
        assert math.copysign(1, zc - zc0) == -sign_n[name]
        zk = float(keypoint_depth(_t(v_b), _t(v_t), _t(H + 0.2), calib))
        zc = float(complementary_depth(_t(v_b), _t(v_t), _t(H + 0.2), _t(y_g), calib))
        assert zk > zk0
        assert math.copysign(1, zc - zc0) == -sign_n[name]
        # the sizes too, from the derivatives of Eq. 14 (to first order in the small changes)
        v_m = (v_b + v_t) / 2
        dz_dH = -FY / 2 / (v_m - CY)
        assert zc - zc0 == pytest.approx(0.2 * dz_dH, rel=1e-12)  # Eq. 14 is linear in H


def test_grouped_depths_average_their_edges_by_hand():
    # keypoint rows of one box; groups: centre 8-9, corners (0-4, 2-6), (1-5, 3-7)
    calib = Calibration(P2_T)
    v = torch.tensor([300.0, 290.0, 305.0, 296.0, 240.0, 236.0, 246.0, 238.0, 298.0, 240.0], dtype=torch.float64)
    H, y_g = 1.5, 1.7
    zk = keypoint_depths(v, _t(H), calib)
    zc = complementary_depths(v, _t(H), _t(y_g), calib)
    exp_k = [eq13(298.0, 240.0, H), (eq13(300.0, 240.0, H) + eq13(305.0, 246.0, H)) / 2,
             (eq13(290.0, 236.0, H) + eq13(296.0, 238.0, H)) / 2]
    exp_c = [eq14(298.0, 240.0, H, y_g), (eq14(300.0, 240.0, H, y_g) + eq14(305.0, 246.0, H, y_g)) / 2,
             (eq14(290.0, 236.0, H, y_g) + eq14(296.0, 238.0, H, y_g)) / 2]
    np.testing.assert_allclose(zk.numpy(), exp_k, rtol=1e-12)
    np.testing.assert_allclose(zc.numpy(), exp_c, rtol=1e-12)


def test_masked_depth_ensemble_per_row_and_dtype():
    depths = torch.tensor([[10.0, 12.0, 20.0], [5.0, 7.0, 9.0], [30.0, 40.0, 50.0]], dtype=torch.float64)
    sigmas = torch.tensor([[1.0, 2.0, 4.0], [1.0, 1.0, 2.0], [2.0, 2.0, 1.0]], dtype=torch.float64)
    mask = torch.tensor([[True, False, True], [False, False, False], [False, True, False]])
    z, s = depth_ensemble(depths, sigmas, mask)
    # row 0: branches 0, 2 (weights 1 : 1/4); row 1: no branch -> all three (1 : 1 : 1/2); row 2: branch 1 only
    expect_z = [(10 + 20 / 4) / 1.25, (5 + 7 + 9 / 2) / 2.5, 40.0]
    expect_s = [(1 + 1) / 1.25, (1 + 1 + 1) / 2.5, 2.0]
    np.testing.assert_allclose(z.numpy(), expect_z, rtol=1e-12)
    np.testing.assert_allclose(s.numpy(), expect_s, rtol=1e-12)
    # leading batch dimensions: [2, 3, n] rows, the empty-row fallback taken per row
    z3, _ = depth_ensemble(depths.expand(2, 3, 3), sigmas.expand(2, 3, 3), mask.expand(2, 3, 3))
    np.testing.assert_allclose(z3.numpy(), np.stack([expect_z, expect_z]), rtol=1e-12)
    assert flat_plane(1.7, dtype=torch.float64).dtype == torch.float64
    assert flat_plane(1.7, dtype=torch.float32).tolist() == pytest.approx([0.0, -1.0, 0.0, 1.7])
