"""The shared loss terms (monocd.models.terms) against formulas written out by hand: the GIoU loss of FCOS
distances with its epsilon, and the clamped sigmoid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monocd.models.terms import HEAT_CLAMP, giou_loss_ltrb, sigmoid_clamped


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
