"""Input-handling details of ``compute_losses`` / ``training_y_glo`` / ``giou_loss_ltrb`` that the value tests
of :mod:`tests.models.test_loss_values` leave open (found by mutation testing, docs/testing.md).

Every check compares against the float64 hand computation of ``test_loss_values`` (``reference_losses``,
``ray_plane_y``) or against a formula written out below.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor

import tests.models.test_loss_values as tlv
from monocd.models.losses import LOSS_NAMES, training_y_glo
from monocd.models.terms import giou_loss_ltrb
from tests.models.test_loss_values import (
    DOWN,
    MEAN,
    YMAX,
    YMIN,
    W,
    losses,
    ray_plane_y,
    reference_losses,
    tiny_case,
)

Batch = dict[str, Tensor]
FLAGS = ("mask", "box2d_valid", "trunc", "keypoint_vis", "depth_valid", "ori_bin")
CENTRES = ((2, 2), (5, 1))  # the two objects of tiny_case, (x, y) out px


@pytest.fixture()
def case() -> tuple[Batch, Batch]:
    """A fresh ``tiny_case`` (raw outputs, batch) per test."""
    return tiny_case()


def assert_terms_equal_reference(got: Batch, ref: dict[str, float], names: tuple[str, ...] = LOSS_NAMES) -> None:
    """Each named term is float32 and equals the hand computation."""
    for name in names:
        assert got[name].dtype == torch.float32, name
        assert float(got[name]) == pytest.approx(ref[name], rel=2e-5, abs=1e-6), name


def test_counts_reach_the_reducer_as_float32_and_are_divided_by_the_replicas(case: tuple[Batch, Batch]) -> None:
    """``norm(n) = max(1, reducer(float32 n)) / num_replicas``: a reducer that doubles every count (two
    identical ranks) with ``num_replicas = 2`` gives every term of one process, and sees float32 counts."""
    out, batch = case
    seen: list[torch.dtype] = []

    def two_ranks(count: Tensor) -> Tensor:
        seen.append(count.dtype)
        return count * 2

    ref, _ = reference_losses(out, batch, MEAN)
    got = losses(out, batch, num_positive_reducer=two_ranks, num_replicas=2)
    assert_terms_equal_reference(got, ref)
    assert seen and set(seen) == {torch.float32}


def test_integer_flags_give_the_terms_of_bool_flags(case: tuple[Batch, Batch]) -> None:
    """Slot mask and every per-object flag given as 0/1 int64 are read as bool, class indices in uint8 as
    indices: the terms equal the hand computation on the bool / int64 batch."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)
    as_int = {k: (v.long() if k in FLAGS else v) for k, v in batch.items()}
    as_int["cls"] = batch["cls"].to(torch.uint8)  # an index, not a boolean mask
    assert_terms_equal_reference(losses(out, as_int), ref)


def test_a_float64_pad_gives_float32_terms(case: tuple[Batch, Batch]) -> None:
    """``pad`` is cast to float32 (``p_img = p_out * 4 - pad``): a float64 pad gives float32 terms equal to
    the hand computation."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)
    b64 = {**batch, "pad": batch["pad"].double()}
    assert_terms_equal_reference(losses(out, b64), ref)


def test_box2d_valid_counts_only_on_used_slots(case: tuple[Batch, Batch]) -> None:
    """``bbox_loss = sum_{mask & box2d_valid} (1 - GIoU + hinge) / count``: a stray ``box2d_valid`` on the
    empty slot changes nothing."""
    out, batch = case
    ref, _ = reference_losses(out, batch, MEAN)  # iterates over the mask's objects only
    stray = {**batch, "box2d_valid": torch.ones_like(batch["box2d_valid"])}
    assert float(losses(out, stray)["bbox_loss"]) == pytest.approx(ref["bbox_loss"], rel=2e-5, abs=1e-6)


def test_depth_range_clamps_the_direct_depth(case: tuple[Batch, Batch]) -> None:
    """``depth_loss = mean_i |clamp(e^-o_i, lo, hi) - z*_i| e^-u_i + u_i`` (u clamped to [-10, 10]) with the
    ``depth_range`` passed in: the second object's 8.5 m is clamped to hi = 7.5."""
    out, batch = case
    lo, hi = 0.1, 7.5
    xs, ys = torch.tensor(CENTRES).T
    o = out["depth"][0, 0, ys, xs].double().numpy()
    u = np.clip(out["depth_log_sigma"][0, 0, ys, xs].double().numpy(), -10.0, 10.0)
    z_gt = batch["depth"][0, :2].double().numpy()
    z = np.clip(np.exp(-o), lo, hi)
    assert z[1] == hi  # the clamp is hit
    expected = W["depth_loss"] * np.mean(np.abs(z - z_gt) * np.exp(-u) + u)
    got = losses(out, batch, depth_range=(lo, hi))["depth_loss"]
    assert float(got) == pytest.approx(expected, rel=2e-5)


@pytest.mark.parametrize("raw", [12.0, -11.0])
def test_every_log_sigma_is_clamped_to_both_ends(case: tuple[Batch, Batch], raw: float) -> None:
    """``u = clamp(o_sigma, -10, 10)`` on the direct, keypoint and complementary branches: a raw 12 / -11 on a
    valid group enters ``|z - z*| e^-u + u`` and the soft depth as 10 / -10; every term equals the hand
    computation (the other sigmas of the plain object are set to 0, so no e^10 term hides a +-2)."""
    out, batch = case
    out = {k: v.clone() for k, v in out.items()}
    for key in ("depth_log_sigma", "keypoint_log_sigma", "comp_log_sigma"):
        out[key][0, :, 2, 2] = 0.0
    out["depth_log_sigma"][0, 0, 1, 5] = raw
    out["keypoint_log_sigma"][0, 1, 2, 2] = raw
    out["comp_log_sigma"][0, 0, 2, 2] = raw
    ref, _ = reference_losses(out, batch, MEAN)
    assert_terms_equal_reference(losses(out, batch), ref)


def test_giou_epsilon_is_added_to_the_enclosing_area() -> None:
    """``1 - GIoU = 1 - ((I + 1) / (U + 1) - (E + 1e-7 - U) / (E + 1e-7))`` for FCOS distances: on tiny
    boxes (E ~ 1e-6) the epsilon is visible, and the loss stays >= 0."""
    pred = torch.tensor([[5e-4, 5e-4, 5e-4, 5e-4], [1e-3, 2e-4, 3e-4, 6e-4]], dtype=torch.float64)
    target = torch.tensor([[5e-4, 5e-4, 5e-4, 5e-4], [4e-4, 5e-4, 2e-4, 1e-3]], dtype=torch.float64)
    (pl, pt, pr, pb), (tl, tt, tr, tb) = pred.numpy().T, target.numpy().T
    inter = (np.minimum(pl, tl) + np.minimum(pr, tr)) * (np.minimum(pt, tt) + np.minimum(pb, tb))
    union = (pl + pr) * (pt + pb) + (tl + tr) * (tt + tb) - inter
    enclose = (np.maximum(pl, tl) + np.maximum(pr, tr)) * (np.maximum(pt, tt) + np.maximum(pb, tb)) + 1e-7
    expected = 1 - ((inter + 1) / (union + 1) - (enclose - union) / enclose)
    assert expected[0] == pytest.approx(1 / 11, rel=1e-6)  # E = U = 1e-6: 1e-7 / 1.1e-6
    got = giou_loss_ltrb(pred, target)
    assert got.tolist() == pytest.approx(expected.tolist(), rel=1e-9)
    assert bool((got >= 0).all())


@pytest.mark.parametrize("key", ["pad", "center"])
def test_training_y_glo_casts_pad_and_centre_to_float32(case: tuple[Batch, Batch], key: str) -> None:
    """``y = clamp(y of the ray through (center + kp8) * 4 - pad on the plane, -2.14, 4.09)``, float32 also
    when ``pad`` or ``center`` comes as float64."""
    out, batch = case
    b64 = {**batch, key: batch[key].double()}
    y = training_y_glo(out, b64, y_source="plane")
    assert y.dtype == torch.float32
    P, plane = batch["P2"][0].double().numpy(), batch["ground_plane"][0].double().numpy()
    uv = (batch["center"][0].double() + batch["keypoints"][0, :, 8].double()) * DOWN - batch["pad"][0].double()
    expected = [min(max(ray_plane_y(P, plane, u, v), YMIN), YMAX) for u, v in uv.tolist()]  # 3 slots
    assert y[0].tolist() == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert not math.isclose(expected[0], expected[1])  # two distinct, unclamped heights



@pytest.mark.parametrize(("kwargs", "consts", "moved"), [
    ({"depth_range": (0.1, 7.5)}, {"ZMAX": 7.5},
     ("depth_loss", "keypoint_depth_loss", "compensated_depth_loss")),
    ({"down_ratio": 5}, {"DOWN": 5}, ("keypoint_depth_loss", "compensated_depth_loss", "corner_loss")),
    ({"y_range": (1.0, 1.0)}, {"YMIN": 1.0, "YMAX": 1.0}, ("compensated_depth_loss",)),
    ({"y_range": (1.0, 1.0), "y_source": "local"}, {"YMIN": 1.0, "YMAX": 1.0}, ("compensated_depth_loss",)),
], ids=["depth_range", "down_ratio", "y_range", "y_range_local"])
def test_ranges_and_down_ratio_reach_every_branch(case: tuple[Batch, Batch], monkeypatch: pytest.MonkeyPatch,
                                                   kwargs: dict[str, object], consts: dict[str, float], moved: tuple[str, ...]) -> None:
    """The hand computation with its constants changed (z clamped to [0.1, 7.5]; ``p_img = 5 p_out - pad``;
    ``y_glo`` pinned to 1 m, also for the host's local y) equals ``compute_losses`` given the same setting,
    and the setting moves the terms that use it."""
    out, batch = case
    default = losses(out, batch)
    for name, value in consts.items():
        monkeypatch.setattr(tlv, name, value)
    ref, _ = reference_losses(out, batch, MEAN)
    got = losses(out, batch, **kwargs)
    assert_terms_equal_reference(got, ref)
    for name in moved:
        assert abs(float(got[name]) - float(default[name])) > 1e-3, name


def test_two_truncated_objects_average_their_log_offset(case: tuple[Batch, Batch]) -> None:
    """``trunc_offset_loss = 0.1 sum_trunc log(1 + |o - o*|_1) / n_trunc`` with n_trunc = 2 (and an empty
    ``offset_loss``): every term equals the hand computation."""
    out, batch = case
    both = {**batch, "trunc": torch.tensor([[True, True, False]])}
    ref, _ = reference_losses(out, both, MEAN)
    assert ref["offset_loss"] == 0.0 and ref["trunc_offset_loss"] > 1e-2
    assert_terms_equal_reference(losses(out, both), ref)


def test_a_single_object_is_not_an_empty_batch(case: tuple[Batch, Batch]) -> None:
    """The empty-batch guard zeroes the terms only for 0 objects: with one object every term equals the hand
    computation (means over n = 1)."""
    out, batch = case
    one = {**batch, "mask": torch.tensor([[True, False, False]])}
    ref, _ = reference_losses(out, one, MEAN)
    assert ref["depth_loss"] != 0.0
    assert_terms_equal_reference(losses(out, one), ref)


def test_doubled_center_moves_the_training_bottom_pixel(case: tuple[Batch, Batch]) -> None:
    """``y_glo_doubled_center``: ``y_glo`` at ``(2 center + kp8) * 4 - pad`` (spec bug 1), i.e. the hand
    computation on a batch whose GT ``kp8`` is shifted by ``center``, for every term that uses ``y_glo``."""
    out, batch = case
    kp = batch["keypoints"].clone()
    kp[..., 8, :] += batch["center"].float()
    ref, _ = reference_losses(out, {**batch, "keypoints": kp}, MEAN)
    got, plain = losses(out, batch, y_glo_doubled_center=True), losses(out, batch)
    names = ("compensated_depth_loss", "weighted_avg_depth_loss", "corner_loss")
    assert_terms_equal_reference(got, ref, names)
    assert abs(float(got["compensated_depth_loss"]) - float(plain["compensated_depth_loss"])) > 1e-4


def test_fixed_y_source_uses_the_camera_height(case: tuple[Batch, Batch]) -> None:
    """``y_source='fixed'``: the flat road ``-y + h = 0`` with h = ``camera_height`` = 1.2 m, i.e. the hand
    computation with ``ground_plane = (0, -1, 0, 1.2)``."""
    out, batch = case
    ref, _ = reference_losses(out, {**batch, "ground_plane": torch.tensor([[0.0, -1.0, 0.0, 1.2]])}, MEAN)
    assert_terms_equal_reference(losses(out, batch, y_source="fixed", camera_height=1.2), ref)


def test_horizon_fit_reaches_the_training_plane(case: tuple[Batch, Batch]) -> None:
    """``y_source='horizon'`` with ``horizon_fit='ransac'``: the hand computation on the RANSAC plane of the
    predicted horizon (one wild column, which least squares follows and RANSAC ignores)."""
    from monocd.geometry import Calibration
    from monocd.models.complementary import ground_planes

    out, batch = case
    horizon = torch.full_like(out["horizon"], -8.0)
    horizon[..., 1, :] = 8.0
    horizon[..., 1, 3] = -8.0
    horizon[..., -1, 3] = 8.0
    out = {**out, "horizon": horizon}
    _, plane = ground_planes(out, Calibration(batch["P2"].float()), pad=batch["pad"].float(),
                             image_size=batch["image_size"], down_ratio=DOWN, camera_height=1.65,
                             y_source="horizon", plane=None, horizon_fit="ransac")
    ref, _ = reference_losses(out, {**batch, "ground_plane": plane}, MEAN)
    got = losses(out, batch, y_source="horizon", horizon_fit="ransac")
    assert_terms_equal_reference(got, ref)
    ls = losses(out, batch, y_source="horizon", horizon_fit="ls")
    assert abs(float(got["compensated_depth_loss"]) - float(ls["compensated_depth_loss"])) > 1e-4
