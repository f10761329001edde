"""Encode -> decode round trip (issue 5): ground-truth targets fed as "predictions" decode back to the
ground-truth boxes, on hand-made frames (real encoder) and on the real KITTI fixtures."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.geometry import wrap_angle
from monocd.models.decode import decode
from tests.models.helpers import (
    DIM_MEAN,
    KITTI_P2,
    SCENE_BOXES,
    SCENE_BOXES_2,
    encoded_fixture_batch,
    encoded_scene,
    targets_to_outputs,
    tilted_plane,
)

CARS = [(x, z, h, w, l, ry, "Car") for x, z, h, w, l, ry, _ in SCENE_BOXES]
FRAME_A = CARS + [(-6.0, 6.0, 1.5, 1.6, 3.9, 0.2, "Car"),  # projected centre left of the image
                  (1.0, 20.0, 1.8, 0.6, 0.8, 1.0, "Pedestrian"), (-2.0, 18.0, 1.7, 0.6, 1.8, -2.0, "Cyclist")]
FRAME_B = [(x, z, h, w, l, ry, "Car") for x, z, h, w, l, ry, _ in SCENE_BOXES_2] + [(6.0, 6.5, 1.5, 1.6, 3.9, -0.5, "Car")]


def run_decode(batch, out, **kw):
    return decode(out, P2=batch["P2"], pad=batch["pad"], image_size=batch["image_size"], dim_mean=DIM_MEAN,
                  complementary=True, **kw)


def match(batch, dec):
    """(b, m, j) for every ground-truth object: the valid detection j at its centre with its class."""
    found = []
    for b, m in batch["mask"].nonzero().tolist():
        hit = (dec["valid"][b] & (dec["peak"][b] == batch["center"][b, m].float()).all(-1)
               & (dec["cls"][b] == batch["cls"][b, m]))
        assert hit.sum() == 1, (b, m)
        found.append((b, m, int(hit.nonzero()[0, 0])))
    return found


def check_boxes(batch, dec, matches, *, loc_tol=0.02):
    for b, m, j in matches:
        torch.testing.assert_close(dec["dims"][b, j], batch["dims"][b, m], rtol=1e-5, atol=1e-6)
        err = (dec["location"][b, j] - batch["location"][b, m]).norm()
        assert err < loc_tol, (b, m, float(err))
        assert abs(float(wrap_angle(dec["ry"][b, j] - batch["ry"][b, m]))) < 1e-3, (b, m)
        assert abs(float(wrap_angle(dec["alpha"][b, j] - batch["alpha"][b, m]))) < 1e-3, (b, m)
        if batch["box2d_valid"][b, m]:
            torch.testing.assert_close(dec["box2d"][b, j], batch["box2d"][b, m], rtol=0, atol=0.02)


def horizon_error_out_px(batch, dec, down_ratio=4):
    """Max over each image's columns of |v_fit - v_gt| in output pixels."""
    errs = []
    for b in range(batch["P2"].shape[0]):
        W = int(batch["image_size"][b, 0])
        u = torch.arange(W, dtype=torch.float32)
        k, c = dec["horizon_line"][b]
        k0, c0 = batch["horizon_line"][b]
        errs.append(float(((k * u + c) - (k0 * u + c0)).abs().max()) / down_ratio)
    return max(errs)


@pytest.fixture(scope="module")
def synthetic():
    return encoded_scene([FRAME_A, FRAME_B])


def test_synthetic_roundtrip_with_the_true_plane(synthetic):
    # objects stand on the plane, so with it every one of the 7 depths is exact
    batch = synthetic
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN)
    dec = run_decode(batch, out, y_source="plane", plane=batch["ground_plane"])
    matches = match(batch, dec)
    assert len(matches) == int(batch["mask"].sum()) == 10
    assert batch["trunc"].sum() == 2
    check_boxes(batch, dec, matches)
    for b, m, j in matches:
        torch.testing.assert_close(dec["depths"][b, j], batch["depth"][b, m].expand(7), rtol=1e-4, atol=1e-4)
        y_bottom = batch["location"][b, m, 1]
        assert abs(float(dec["y_glo"][b, j] - y_bottom)) < 1e-3
    assert int(dec["valid"].sum()) == 10  # no spurious peaks


@pytest.mark.parametrize("comp_form", ["eq14", "z_glo", "eq15"])
def test_every_complementary_form_is_exact_on_the_plane(synthetic, comp_form):
    batch = synthetic
    dec = run_decode(batch, targets_to_outputs(batch, dim_mean=DIM_MEAN), y_source="plane",
                     plane=batch["ground_plane"], comp_form=comp_form)
    for b, m, j in match(batch, dec):
        torch.testing.assert_close(dec["depths"][b, j, 4:], batch["depth"][b, m].expand(3), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("method", ["ls", "ransac"])
def test_synthetic_roundtrip_with_the_fitted_horizon(synthetic, method):
    batch = synthetic
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN, heat="target")
    dec = run_decode(batch, out, horizon_fit=method)
    assert horizon_error_out_px(batch, dec) < 0.5
    matches = match(batch, dec)
    for b, m, j in matches:
        torch.testing.assert_close(dec["depths"][b, j, :4], batch["depth"][b, m].expand(4), rtol=1e-4, atol=1e-4)
        # a horizon within half an output pixel moves y_glo by millimetres, the compensated depths by < 1 %
        assert abs(float(dec["y_glo"][b, j] - batch["location"][b, m, 1])) < 0.02
        rel = (dec["depths"][b, j, 4:] - batch["depth"][b, m]).abs() / batch["depth"][b, m]
        assert (rel < 0.01).all(), rel
    # with the compensated branches down-weighted the boxes are exact again
    dec = run_decode(batch, targets_to_outputs(batch, dim_mean=DIM_MEAN, comp_log_sigma=10.0), horizon_fit=method)
    check_boxes(batch, dec, match(batch, dec))


def test_another_image_size():
    P2 = KITTI_P2.clone()
    P2[0, 2], P2[1, 2] = 500.0, 160.0
    frame = [(x, z, h, w, l, ry, "Car") for x, z, h, w, l, ry, _ in SCENE_BOXES[:2]] + [(-5.0, 7.0, 1.5, 1.6, 3.9, 1.4, "Car")]
    batch = encoded_scene([frame], P2=P2, plane=tilted_plane(-0.02, 0.03), image_size=(1000, 330), canvas=(1024, 352))
    dec = run_decode(batch, targets_to_outputs(batch, dim_mean=DIM_MEAN, heat="target"),
                     y_source="plane", plane=batch["ground_plane"])
    matches = match(batch, dec)
    assert len(matches) == 3
    check_boxes(batch, dec, matches)
    dec = run_decode(batch, targets_to_outputs(batch, dim_mean=DIM_MEAN, heat="target"))
    assert horizon_error_out_px(batch, dec) < 0.5


def test_real_fixture_roundtrip(kitti_root):
    batch = encoded_fixture_batch(kitti_root)
    assert int(batch["mask"].sum()) >= 4
    # the planes files do not pass through every object's bottom, so the compensated branches are set
    # aside for the boxes (sigma e^10) and checked below, one object at a time, with a plane through it
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN, comp_log_sigma=10.0, heat="target")
    dec = run_decode(batch, out)
    assert horizon_error_out_px(batch, dec) < 0.5
    matches = match(batch, dec)
    check_boxes(batch, dec, matches)
    for b, m, j in matches:
        torch.testing.assert_close(dec["depths"][b, j, :4], batch["depth"][b, m].expand(4), rtol=1e-4, atol=1e-4)

    # one decode row per object, with the image's road normal moved to pass through that object's bottom
    img = torch.tensor([b for b, _, _ in matches])
    slot = torch.tensor([m for _, m, _ in matches])
    bottom = batch["location"][img, slot]  # [N, 3]
    normal = batch["ground_plane"][img, :3]
    plane = torch.cat((normal, -(normal * bottom).sum(-1, keepdim=True)), -1)
    rows = {k: v[img] for k, v in out.items()}
    per_obj = decode(rows, P2=batch["P2"][img], pad=batch["pad"][img], image_size=batch["image_size"][img],
                     dim_mean=DIM_MEAN, complementary=True, y_source="plane", plane=plane)
    for n, (b, m, _) in enumerate(matches):
        hit = per_obj["valid"][n] & (per_obj["peak"][n] == batch["center"][b, m].float()).all(-1)
        jj = int(hit.nonzero()[0, 0])
        torch.testing.assert_close(per_obj["depths"][n, jj], batch["depth"][b, m].expand(7), rtol=1e-4, atol=1e-4)
        assert abs(float(per_obj["y_glo"][n, jj] - bottom[n, 1])) < 1e-3


def test_gt_horizon_heatmap_fit_on_fixtures(kitti_root):
    batch = encoded_fixture_batch(kitti_root)
    out = targets_to_outputs(batch, dim_mean=DIM_MEAN, heat="target")
    for method in ("ls", "ransac"):
        dec = run_decode(batch, out, horizon_fit=method)
        assert horizon_error_out_px(batch, dec) < 0.5, method
        assert torch.isfinite(dec["ground_plane"]).all()
        # the fitted plane's normal is the ground truth's within a fraction of a degree
        cos = (dec["ground_plane"][:, :3] * batch["ground_plane"][:, :3]).sum(-1)
        assert (cos > math.cos(math.radians(0.2))).all(), cos
