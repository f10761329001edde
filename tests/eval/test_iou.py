"""Overlaps against shapely (random and hypothesis-generated pairs) and the degenerate cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from monocd.eval.iou import (
    bev_and_3d_iou_pairs,
    bev_corners_np,
    bev_intersection_pairs,
    bev_iou,
    bev_iou_pairs,
    box2d_overlap_pairs,
    convex_intersection_area,
    iou2d,
    iou3d,
    iou3d_pairs,
)
from monocd.geometry import bev_corners


def shapely_inter(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ca, cb = bev_corners_np(a), bev_corners_np(b)
    return np.array([Polygon(p).intersection(Polygon(q)).area for p, q in zip(ca, cb)])


def random_boxes(rng, n, spread=3.0, size=(0.05, 5.0)):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(*size, (n, 2)), rng.uniform(-4, 4, n)]


def test_corners_equal_geometry_bev_corners():
    rng = np.random.default_rng(0)
    b = random_boxes(rng, 200)
    ref = bev_corners(*[torch.tensor(b[:, k]) for k in range(5)]).numpy()
    np.testing.assert_allclose(bev_corners_np(b), ref, atol=1e-12)
    assert np.all(np.array([Polygon(p).exterior.is_ccw for p in bev_corners_np(b)]))


def test_intersection_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 4000), random_boxes(rng, 4000)
    ref = shapely_inter(a, b)
    assert (ref > 0).mean() > 0.3  # mostly overlapping pairs
    np.testing.assert_allclose(bev_intersection_pairs(a, b), ref, rtol=1e-9, atol=1e-12)


finite = dict(allow_nan=False, allow_infinity=False)
box_st = st.tuples(st.floats(-20, 20, **finite), st.floats(-20, 20, **finite), st.floats(0.01, 15, **finite),
                   st.floats(0.01, 15, **finite), st.floats(-7, 7, **finite))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(box_st, box_st), min_size=1, max_size=12))
def test_intersection_matches_shapely_hypothesis(pairs):
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    got = bev_intersection_pairs(a, b)
    ref = shapely_inter(a, b)
    scale = np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9 * scale.max())
    iou = bev_iou_pairs(a, b)
    assert np.all((iou >= 0) & (iou <= 1 + 1e-12))


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3),
       st.lists(st.tuples(box_st, st.floats(1e-3, 1e3), st.floats(1e-3, 1e3)), min_size=1, max_size=8))
def test_intersection_matches_shapely_any_scale(sx, sz, pairs):
    """Tiny to huge boxes: box b is box a's neighbour scaled by 10**sx / 10**sz around (x, z)."""
    a = np.array([p[0] for p in pairs])
    sa, sb = np.array([p[1] for p in pairs]), np.array([p[2] for p in pairs])
    a[:, 2] *= sa
    a[:, 3] *= sb
    b = a.copy()
    b[:, 0] += a[:, 2] * 10 ** (sx / 3) * 0.3
    b[:, 1] += a[:, 3] * 10 ** (sz / 3) * 0.3
    b[:, 2] *= 10 ** sx
    b[:, 4] += sz
    got = bev_intersection_pairs(a, b)
    shift = np.c_[a[:, :2], np.zeros((len(a), 3))]  # shapely on boxes moved next to the origin
    ref = shapely_inter(a - shift, b - shift)
    scale = np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-12 * scale.max())
    assert np.all(got <= scale * (1 + 1e-9))


@settings(max_examples=200, deadline=None)
@given(box_st)
def test_identical_boxes_have_iou_one(b):
    b = np.array([b])
    assert bev_iou_pairs(b, b)[0] == pytest.approx(1.0, abs=1e-12)
    b3 = np.c_[b[:, 0], [1.6], b[:, 1], [1.5], b[:, 2:]]
    assert iou3d_pairs(b3, b3)[0] == pytest.approx(1.0, abs=1e-12)


def test_degenerate_cases():
    unit = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])  # [-1, 1] x [-1, 1]
    def inter(b):
        return bev_intersection_pairs(unit, np.array([b]))[0]
    # shared edge, touching corner, disjoint: zero area
    assert inter([2.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    assert inter([2.0, 2.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    assert inter([5.0, 0.0, 2.0, 2.0, 0.0]) == 0.0
    # half overlap along a shared edge line; rotation by 90 deg of a square is the same square
    assert inter([1.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(2.0, rel=1e-12)
    assert inter([0.0, 0.0, 2.0, 2.0, math.pi / 2]) == pytest.approx(4.0, rel=1e-12)
    assert inter([0.0, 0.0, 2.0, 2.0, math.pi]) == pytest.approx(4.0, rel=1e-12)
    # nested, and a 45-degree diamond inside the square (corners on the edges)
    assert inter([0.2, 0.1, 0.5, 0.3, 0.7]) == pytest.approx(0.15, rel=1e-12)
    assert inter([0.0, 0.0, math.sqrt(2), math.sqrt(2), math.pi / 4]) == pytest.approx(2.0, rel=1e-12)
    # tiny and huge boxes, far from the origin
    tiny = np.array([[1e4, -1e4, 1e-6, 2e-6, 0.3]])
    assert bev_iou_pairs(tiny, tiny)[0] == pytest.approx(1.0, abs=1e-9)
    shifted = tiny + [[0.5e-6, 0, 0, 0, 0]]
    ref = shapely_inter(tiny - [[1e4, -1e4, 0, 0, 0]], shifted - [[1e4, -1e4, 0, 0, 0]])[0]
    assert bev_intersection_pairs(tiny, shifted)[0] == pytest.approx(ref, rel=1e-6)
    huge = np.array([[0.0, 0.0, 1e6, 2e6, 0.1]])
    assert bev_intersection_pairs(huge, huge)[0] == pytest.approx(2e12, rel=1e-12)
    # zero-size boxes: zero intersection, IoU 0 (no division by zero)
    flat = np.array([[0.0, 0.0, 0.0, 2.0, 0.0]])
    assert bev_intersection_pairs(unit, flat)[0] == 0.0
    assert bev_iou_pairs(flat, flat)[0] == 0.0


def test_convex_intersection_accepts_either_orientation():
    sq = np.array([[[0, 0], [2, 0], [2, 2], [0, 2]]], float)
    other = np.array([[[1, 1], [3, 1], [3, 3], [1, 3]]], float)
    for a in (sq, sq[:, ::-1]):
        for b in (other, other[:, ::-1]):
            assert convex_intersection_area(a, b)[0] == pytest.approx(1.0)


def test_pairwise_matrices_and_3d():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 5), random_boxes(rng, 7)
    m = bev_iou(a, b)
    assert m.shape == (5, 7)
    np.testing.assert_allclose(m[2, 3], bev_iou_pairs(a[2:3], b[3:4])[0])
    # 3D: boxes (x, y, z, h, w, l, ry); bottom at y, spanning [y - h, y]
    a3 = np.array([[0, 2.0, 0, 2.0, 2.0, 2.0, 0.0]])
    b3 = np.array([[0, 3.0, 0, 2.0, 2.0, 2.0, 0.0]])  # same footprint, half the height overlaps
    assert iou3d(a3, b3)[0, 0] == pytest.approx(4.0 / (8 + 8 - 4))
    c3 = np.array([[0, 4.0, 0, 2.0, 2.0, 2.0, 0.0]])  # touching faces
    assert iou3d(a3, c3)[0, 0] == 0.0
    rng = np.random.default_rng(3)
    def boxes3d():
        return np.c_[rng.uniform(-2, 2, 500), rng.uniform(1, 2, 500), rng.uniform(-2, 2, 500),
                     rng.uniform(0.5, 2, (500, 3)), rng.uniform(-3, 3, 500)]
    p, q = boxes3d(), boxes3d()
    bev_p, bev_q = p[:, [0, 2, 4, 5, 6]], q[:, [0, 2, 4, 5, 6]]
    dy = np.clip(np.minimum(p[:, 1], q[:, 1]) - np.maximum(p[:, 1] - p[:, 3], q[:, 1] - q[:, 3]), 0, None)
    inter = shapely_inter(bev_p, bev_q) * dy
    ref = inter / (np.prod(p[:, 3:6], 1) + np.prod(q[:, 3:6], 1) - inter)
    np.testing.assert_allclose(iou3d_pairs(p, q), ref, rtol=1e-9, atol=1e-12)
    bev, i3 = bev_and_3d_iou_pairs(p, q)
    np.testing.assert_allclose(bev, bev_iou_pairs(bev_p, bev_q), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(i3, iou3d_pairs(p, q), rtol=1e-12, atol=1e-15)


def test_2d_overlaps_against_shapely():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 100, (1000, 2))
    a = np.c_[xy, xy + rng.uniform(0.5, 40, (1000, 2))]
    xy = rng.uniform(0, 100, (1000, 2))
    b = np.c_[xy, xy + rng.uniform(0.5, 40, (1000, 2))]
    inter = np.array([box(*p).intersection(box(*q)).area for p, q in zip(a, b)])
    area_a = np.array([box(*p).area for p in a])
    area_b = np.array([box(*q).area for q in b])
    np.testing.assert_allclose(box2d_overlap_pairs(a, b), inter / (area_a + area_b - inter), atol=1e-12)
    np.testing.assert_allclose(box2d_overlap_pairs(a, b, "a"), inter / area_a, atol=1e-12)
    assert iou2d(a[:3], a[:3]) == pytest.approx(np.eye(3))
    with pytest.raises(ValueError):
        box2d_overlap_pairs(a, b, "b")
