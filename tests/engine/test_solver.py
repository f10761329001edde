"""The solver options MonoDLE's recipe needs: Adam with L2 weight decay, undecayed biases, cosine warm-up."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.engine.config import load_config
from monocd.engine.trainer import make_optimizer, step_lr_lambda
from monocd.errors import MonocdError


def _one_step(kind: str, bias_weight_decay: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    torch.manual_seed(0)
    lin = torch.nn.Linear(3, 2)
    w0, b0 = lin.weight.detach().clone(), lin.bias.detach().clone()
    opt = make_optimizer(lin, lr=0.1, weight_decay=0.5, bias_lr_factor=1.0, betas=(0.9, 0.999), kind=kind,
                         bias_weight_decay=bias_weight_decay)
    (0.0 * lin(torch.ones(1, 3)).sum()).backward()  # zero gradients: only the weight decay moves anything
    opt.step()
    return w0, b0, lin.weight.detach(), lin.bias.detach()


def test_adam_puts_the_weight_decay_into_the_gradient():
    # Adam, first step, gradient g = wd * p: p - lr * g / (|g| + eps) = p - lr * sign(p)
    w0, b0, w1, b1 = _one_step("adam", bias_weight_decay=False)
    assert torch.allclose(w1, w0 - 0.1 * torch.sign(w0), atol=1e-6)
    assert torch.equal(b1, b0)  # biases are not decayed


def test_adamw_decays_decoupled_and_biases_by_default():
    # AdamW: p (1 - lr wd), then a zero Adam step
    w0, b0, w1, b1 = _one_step("adamw", bias_weight_decay=True)
    assert torch.allclose(w1, w0 * (1 - 0.1 * 0.5), atol=1e-7)
    assert torch.allclose(b1, b0 * (1 - 0.1 * 0.5), atol=1e-7)


def test_unknown_optimizer_is_refused():
    with pytest.raises(MonocdError, match="solver.optimizer"):
        make_optimizer(torch.nn.Linear(1, 1), lr=1.0, weight_decay=0.0, bias_lr_factor=1.0, betas=(0.9, 0.99),
                       kind="sgd")


def test_cosine_warmup_then_steps():
    ipe, s = 10, 1e-5 / 1.25e-3
    fn = step_lr_lambda(ipe, (90, 120), 0.1, warmup_epochs=5, warmup_start=s)
    for e in range(5):
        expect = s + (1 - s) * (1 - math.cos(math.pi * e / 5)) / 2
        assert fn(e * ipe) == pytest.approx(expect) and fn(e * ipe + ipe - 1) == pytest.approx(expect)
    assert fn(0) == pytest.approx(s)
    assert fn(5 * ipe) == 1.0 and fn(89 * ipe + 9) == 1.0
    assert fn(90 * ipe) == pytest.approx(0.1) and fn(120 * ipe) == pytest.approx(0.01)
    # no warm-up: the old schedule, unchanged
    plain = step_lr_lambda(ipe, (2,), 0.1)
    assert [plain(i * ipe) for i in range(4)] == [1.0, 1.0, pytest.approx(0.1), pytest.approx(0.1)]


def test_monodle_recipe_in_the_config():
    cfg = load_config("configs/monodle_kitti.yaml")
    s = cfg.solver
    assert (s.optimizer, s.lr, s.weight_decay, s.batch_size, s.epochs) == ("adam", 1.25e-3, 1e-5, 16, 140)
    assert (s.warmup_epochs, s.warmup_init_lr, s.bias_weight_decay, s.bias_lr_factor) == (5, 1e-5, False, 1.0)
    assert s.decay_factor == 0.1
