"""The shared loss terms (monocd.models.terms): values against formulas written out by hand (the GIoU loss of
FCOS distances with its epsilon, the clamped sigmoid), and gradients against hand derivatives.

Values of the depth terms are pinned elsewhere (tests/models/test_loss_values.py); a gradient path that the
spec prescribes (an invalid depth group trains only its sigma, spec §5.7 / §5.8; the clamped heatmap
activation passes no gradient beyond its range, spec §3.2) changes no value, so only a gradient test sees
it. Every expected gradient below is the derivative written out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monocd.models.terms import (
    HEAT_CLAMP,
    focal_loss,
    giou_loss_ltrb,
    masked_sum,
    sigmoid_clamped,
    uncertain_depth_loss,
)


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


def test_sigmoid_clamped_holds_both_ends():
    got = sigmoid_clamped(torch.tensor([-100.0, 0.0, 100.0]))
    assert got.tolist() == pytest.approx([HEAT_CLAMP, 0.5, 1 - HEAT_CLAMP], abs=0, rel=1e-7)
    assert HEAT_CLAMP == 1e-4


# three objects x three depth groups: object 0 has group 1 invalid, object 1 group 0, object 2 is an unused slot
Z = [[10.0, 12.0, 7.0], [9.0, 8.5, 20.0], [30.0, 31.0, 32.0]]
LOG_SIGMA = [[0.2, -0.5, 1.0], [0.0, 0.3, -0.2], [0.4, 0.4, 0.4]]
Z_GT = [11.0, 9.5, 25.0]
VALID = [[True, False, True], [False, True, True], [False, False, False]]  # 4 valid groups
INVALID = [[False, True, False], [True, False, False], [False, False, False]]  # 2 invalid; object 2 unused


def _depth_case(sum_invalid: bool):
    z = torch.tensor(Z, dtype=torch.float64, requires_grad=True)
    u = torch.tensor(LOG_SIGMA, dtype=torch.float64, requires_grad=True)
    loss = uncertain_depth_loss(z, u, torch.tensor(Z_GT, dtype=torch.float64), valid=torch.tensor(VALID),
                                invalid=torch.tensor(INVALID), n_valid=torch.tensor(4.0, dtype=torch.float64),
                                n_invalid=torch.tensor(2.0, dtype=torch.float64), sum_invalid=sum_invalid)
    loss.backward()
    return loss, z.grad, u.grad


@pytest.mark.parametrize("sum_invalid", [False, True])
def test_uncertain_depth_loss_gradients_by_hand(sum_invalid):
    """With L = sum_valid (|z - z*| e^-u + u) / n_valid + sum_invalid |z.detach() - z*| e^-u / n_invalid:
    dL/dz = sign(z - z*) e^-u / n_valid on a valid group and exactly 0 on an invalid one (its depth is
    detached: an invalid group may only push its sigma up); dL/du = (1 - |z - z*| e^-u) / n_valid on a
    valid group and -|z - z*| e^-u / n_invalid (no +u, and no / n_invalid under ``sum_invalid``) on an
    invalid one; an unused slot gets 0 for both."""
    loss, gz, gu = _depth_case(sum_invalid)
    n_bad = 1.0 if sum_invalid else 2.0
    value = 0.0
    for i in range(3):
        for g in range(3):
            err, e = abs(Z[i][g] - Z_GT[i]), math.exp(-LOG_SIGMA[i][g])
            sign = math.copysign(1.0, Z[i][g] - Z_GT[i])
            if VALID[i][g]:
                value += (err * e + LOG_SIGMA[i][g]) / 4
                assert float(gz[i, g]) == pytest.approx(sign * e / 4, rel=1e-12), (i, g)
                assert float(gu[i, g]) == pytest.approx((1 - err * e) / 4, rel=1e-12), (i, g)
            elif INVALID[i][g]:
                value += err * e / n_bad
                assert float(gz[i, g]) == 0.0, (i, g)  # the invalid group's depth is detached
                assert float(gu[i, g]) == pytest.approx(-err * e / n_bad, rel=1e-12), (i, g)
            else:
                assert float(gz[i, g]) == 0.0 and float(gu[i, g]) == 0.0, (i, g)
    assert float(loss.detach()) == pytest.approx(value, rel=1e-12)


def test_uncertain_depth_loss_invalid_group_reaches_no_tensor_its_depth_came_from():
    """The invalid group's depth is a function of the network (keypoints, height): none of its inputs
    gets a gradient, while a valid group's inputs do (the same graph, only the masks swapped)."""
    h = torch.tensor([1.5, 1.7], dtype=torch.float64, requires_grad=True)  # [2] heights
    dv = torch.tensor([[20.0, 30.0], [25.0, 18.0]], dtype=torch.float64, requires_grad=True)  # [2, 2] px
    z = 700.0 * h[:, None] / dv  # [2, 2] depths from height and pixel height
    u = torch.zeros(2, 2, dtype=torch.float64, requires_grad=True)
    gt = torch.tensor([40.0, 50.0], dtype=torch.float64)
    one = torch.tensor(1.0, dtype=torch.float64)
    invalid = torch.tensor([[True, False], [False, False]])
    valid = torch.tensor([[False, True], [False, False]])
    uncertain_depth_loss(z, u, gt, valid=valid, invalid=invalid, n_valid=one, n_invalid=one).backward()
    # object 0 group 0 (invalid): d/d dv = 0; group 1 (valid): d/d dv = sign * -700 h / dv^2
    assert float(dv.grad[0, 0]) == 0.0
    z01 = 700.0 * 1.5 / 30.0
    assert float(dv.grad[0, 1]) == pytest.approx(math.copysign(1, z01 - 40.0) * -700.0 * 1.5 / 30.0 ** 2, rel=1e-12)
    # the height gets only the valid group's share: sign * 700 / dv[0, 1]
    assert float(h.grad[0]) == pytest.approx(math.copysign(1, z01 - 40.0) * 700.0 / 30.0, rel=1e-12)
    assert float(h.grad[1]) == 0.0 and float(dv.grad[1].abs().sum()) == 0.0  # object 1 is unused
    assert float(u.grad[0, 0]) == pytest.approx(-abs(700.0 * 1.5 / 20.0 - 40.0), rel=1e-12)


def test_masked_sum_passes_gradient_only_where_the_mask_is_true():
    """d/dv sum(v[mask]) = mask (as 0 / 1), whatever the masked values are."""
    v = torch.tensor([[1.0, -2.0, 3.0], [4.0, 5.0, -6.0]], requires_grad=True)
    m = torch.tensor([[True, False, True], [False, False, True]])
    s = masked_sum(v * v, m)
    assert float(s.detach()) == 1.0 + 9.0 + 36.0
    s.backward()
    assert v.grad.tolist() == [[2.0, 0.0, 6.0], [0.0, 0.0, -12.0]]  # 2 v where masked in


def test_focal_loss_gradient_by_hand_and_none_beyond_the_clamp():
    """With p = sigmoid(x) (dp/dx = p (1 - p)), alpha = 2, beta = 4:
    positive pixel: d/dx [-(1 - p)^2 log p] = 2 p (1 - p)^2 log p - (1 - p)^3;
    other pixel:    d/dx [-(1 - t)^4 p^2 log(1 - p)] = -(1 - t)^4 (2 p^2 (1 - p) log(1 - p) - p^3);
    a logit whose sigmoid is clamped to [1e-4, 1 - 1e-4] (|x| > 9.21) gets 0."""
    x = torch.tensor([[[0.3, -1.2, 2.0], [12.0, -0.4, -12.0]]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[[1.0, 0.5, 0.0], [1.0, 0.9, 0.2]]], dtype=torch.float64)
    total, n_pos = focal_loss(x, t)
    assert int(n_pos) == 2
    total.backward()
    for idx in [(0, 0, 0), (0, 0, 1), (0, 0, 2), (0, 1, 1)]:
        p = 1 / (1 + math.exp(-float(x.detach()[idx])))
        if float(t[idx]) == 1.0:
            expect = 2 * p * (1 - p) ** 2 * math.log(p) - (1 - p) ** 3
        else:
            expect = -(1 - float(t[idx])) ** 4 * (2 * p * p * (1 - p) * math.log(1 - p) - p ** 3)
        assert float(x.grad[idx]) == pytest.approx(expect, rel=1e-5, abs=1e-9), idx  # computed in float32
    assert float(x.grad[0, 1, 0]) == 0.0 and float(x.grad[0, 1, 2]) == 0.0  # clamped: no gradient
