import math

import numpy as np
import pytest

from monocd.data.horizon import fit_ground_plane, ground_truth_plane, plane_from_labels
from monocd.data.kitti import objects_to_arrays, read_label, read_plane, write_plane
from monocd.errors import FileFormatError, MonocdError
from tests.conftest import KITTI_FIXTURE

TRAIN = KITTI_FIXTURE / "training"


def known_plane(pitch_deg=2.0, roll_deg=-1.5, height=1.6):
    """A unit plane (a, b, c, d), b < 0, tilted by pitch (about x) and roll (about z)."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    n = np.array([math.sin(r), -math.cos(r) * math.cos(p), math.cos(r) * math.sin(p)])
    return np.array([*n, height])


def points_on(plane, xz):
    a, b, c, d = plane
    y = -(a * xz[:, 0] + c * xz[:, 1] + d) / b
    return np.c_[xz[:, 0], y, xz[:, 1]]


def scene_xz(n=10, seed=1):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-10, 10, n), rng.uniform(5, 50, n)]


def angle_deg(p, q):
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(p[:3], q[:3]))))))


def test_exact_bottoms_recover_the_plane():
    plane = known_plane()
    est = fit_ground_plane(points_on(plane, scene_xz()))
    assert est.source == "labels" and est.reason == "" and est.inliers == 10
    np.testing.assert_allclose(est.plane, plane, atol=1e-6)


def test_three_exact_bottoms_recover_the_plane():
    plane = known_plane(-1.0, 2.0, 1.7)
    est = fit_ground_plane(points_on(plane, np.array([[-5.0, 10.0], [4.0, 20.0], [0.0, 40.0]])))
    np.testing.assert_allclose(est.plane, plane, atol=1e-6)


def test_robust_to_one_outlier_object():
    plane = known_plane()
    pts = points_on(plane, scene_xz(8))
    pts[3, 1] -= 1.2  # an object annotated 1.2 m above the road (e.g. on a trailer)
    est = fit_ground_plane(pts)
    assert est.source == "labels" and est.inliers == 7
    np.testing.assert_allclose(est.plane, plane, atol=1e-6)


def test_noisy_bottoms_within_tolerance():
    # label noise of 5 cm (y) and 20 cm (x, z) on 12 objects: each normal within 0.8 deg and height within
    # 12 cm, median normal error under 0.25 deg
    # (over 200 such scenes: median 0.13 deg / 2.5 cm, 95th percentile 0.35 deg / 8.7 cm)
    plane = known_plane(2.5, 1.0, 1.65)
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(20):
        pts = points_on(plane, scene_xz(12, seed=int(rng.integers(1 << 30))))
        pts += rng.normal(0, [0.2, 0.05, 0.2], pts.shape)
        est = fit_ground_plane(pts)
        assert est.source == "labels", est.reason
        errs.append(angle_deg(est.plane, plane))
        assert abs(est.plane[3] - plane[3]) < 0.12
    assert max(errs) < 0.8 and float(np.median(errs)) < 0.25


@pytest.mark.parametrize("n", [0, 1, 2])
def test_falls_back_with_a_reason_on_too_few_objects(n):
    pts = points_on(known_plane(), scene_xz(n)) if n else np.zeros((0, 3))
    est = fit_ground_plane(pts, camera_height=1.73)
    assert est.source == "flat" and f"only {n} usable" in est.reason
    np.testing.assert_allclose(est.plane, [0, -1, 0, 1.73])


def test_falls_back_on_collinear_and_implausible_fits():
    plane = known_plane()
    line = np.c_[np.full(6, 2.0), np.linspace(8, 40, 6)]  # all in one lane: roll unobservable
    est = fit_ground_plane(points_on(plane, line))
    assert est.source == "flat" and "line" in est.reason
    steep = known_plane(pitch_deg=25)
    est = fit_ground_plane(points_on(steep, scene_xz()))
    assert est.source == "flat" and "tilt" in est.reason


def test_labels_source_uses_all_but_dontcare_on_fixtures():
    labels = objects_to_arrays(read_label(TRAIN / "label_2" / "000001.txt"))  # Truck, Car, Cyclist, 4 DontCare
    est = plane_from_labels(labels)
    assert est.source == "labels" and est.inliers == 3
    est = plane_from_labels(objects_to_arrays(read_label(TRAIN / "label_2" / "000002.txt")))
    assert est.source == "flat" and "only 2" in est.reason


def test_sources_planes_labels_auto(tmp_path):
    labels = objects_to_arrays(read_label(TRAIN / "label_2" / "000001.txt"))
    plane_file = TRAIN / "planes" / "000001.txt"
    est = ground_truth_plane("planes", plane_path=plane_file, objects=labels)
    assert est.source == "planes"
    np.testing.assert_allclose(est.plane, read_plane(plane_file))
    assert ground_truth_plane("auto", plane_path=plane_file, objects=labels).source == "planes"
    missing = tmp_path / "000001.txt"
    assert ground_truth_plane("auto", plane_path=missing, objects=labels).source == "labels"
    assert ground_truth_plane("labels", plane_path=plane_file, objects=labels).source == "labels"
    with pytest.raises(FileFormatError, match="000001.txt"):
        ground_truth_plane("planes", plane_path=missing, objects=labels)
    bad = tmp_path / "bad.txt"
    bad.write_text("# Matrix\nWIDTH 4\nHEIGHT 1\n0 -1 x 1.6\n")
    with pytest.raises(FileFormatError, match="bad.txt:4"):
        ground_truth_plane("auto", plane_path=bad, objects=labels)
    est = ground_truth_plane("auto", plane_path=missing, objects=None)
    assert est.source == "flat" and "test split" in est.reason
    with pytest.raises(MonocdError, match="horizon source"):
        ground_truth_plane("lidar", plane_path=plane_file, objects=labels)
    # a written plane reads back
    write_plane(tmp_path / "p.txt", known_plane())
    np.testing.assert_allclose(read_plane(tmp_path / "p.txt"), known_plane(), atol=1e-6)


def test_horizon_gap_and_source_comparison_on_fixtures():
    from monocd.data.horizon import compare_sources, horizon_gap_px
    from monocd.data.kitti import read_p2

    P = read_p2(TRAIN / "calib" / "000001.txt")
    flat = np.array([0.0, -1.0, 0.0, 1.65])
    assert horizon_gap_px(flat, flat, P, 1242) == (0.0, 0.0)
    # pitching the plane by 1 deg moves the horizon by fy * tan(1 deg) rows everywhere
    mean, worst = horizon_gap_px(flat, known_plane(1.0, 0.0), P, 1242)
    assert mean == pytest.approx(P[1, 1] * math.tan(math.radians(1.0)), rel=1e-6) == pytest.approx(worst)
    res = compare_sources(KITTI_FIXTURE)
    assert res["all"]["frames"] == 3 and res["fitted"]["frames"] == 1 and res["fallback"]["frames"] == 2
    assert [r["source"] for r in res["frames"]] == ["flat", "labels", "flat"]
