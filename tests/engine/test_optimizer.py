"""The optimizer's parameter groups and the LR step schedule (spec §7) against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from monocd.engine.config import Config
from monocd.engine.trainer import make_optimizer, step_lr_lambda


class Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(2, 3, 1)  # conv.weight, conv.bias
        self.bn = torch.nn.BatchNorm2d(3)  # bn.weight, bn.bias
        self.frozen = torch.nn.Linear(2, 2)
        self.frozen.requires_grad_(False)


def test_parameter_groups_and_one_decoupled_decay_step():
    model = Tiny()
    lr, wd = 3e-4, 1e-5
    opt = make_optimizer(model, lr=lr, weight_decay=wd, bias_lr_factor=2.0, betas=(0.9, 0.99))
    assert isinstance(opt, torch.optim.AdamW)
    weights, biases = opt.param_groups
    assert {id(p) for p in weights["params"]} == {id(model.conv.weight), id(model.bn.weight)}
    assert {id(p) for p in biases["params"]} == {id(model.conv.bias), id(model.bn.bias)}
    assert weights["lr"] == pytest.approx(3e-4) and biases["lr"] == pytest.approx(6e-4)
    # every group decays, biases and BatchNorm included (the release's single weight decay)
    assert weights["weight_decay"] == biases["weight_decay"] == pytest.approx(1e-5)
    assert weights["betas"] == (0.9, 0.99)
    # with zero gradients AdamW's Adam part is 0 and the decoupled decay gives p (1 - lr_group wd)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    for p in model.parameters():
        p.grad = torch.zeros_like(p) if p.requires_grad else None
    with torch.no_grad():
        model.conv.weight.fill_(2.0)
        model.conv.bias.fill_(3.0)
    opt.step()
    assert torch.allclose(model.conv.weight, torch.full_like(model.conv.weight, 2.0 * (1 - 3e-4 * 1e-5)),
                          rtol=0, atol=1e-12)
    assert torch.allclose(model.conv.bias, torch.full_like(model.conv.bias, 3.0 * (1 - 6e-4 * 1e-5)),
                          rtol=0, atol=1e-12)
    assert torch.equal(model.frozen.weight, before["frozen.weight"])


def test_step_schedule_values():
    # released: 464 iterations per epoch, x0.1 at epochs 80 and 90 -> iterations 37,120 and 41,760
    fn = step_lr_lambda(464, (80, 90), 0.1)
    for it, expect in ((0, 1.0), (463, 1.0), (464, 1.0), (37_119, 1.0), (37_120, 0.1), (41_759, 0.1),
                       (41_760, 0.01), (46_399, 0.01)):
        assert fn(it) == pytest.approx(expect, rel=1e-12), it
    # stepped through LambdaLR, both groups follow (the biases stay at twice the base LR)
    model = Tiny()
    opt = make_optimizer(model, lr=3e-4, weight_decay=1e-5, bias_lr_factor=2.0, betas=(0.9, 0.99))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, step_lr_lambda(3, (2, 3), 0.5))
    seen = []
    for _ in range(11):
        seen.append([g["lr"] for g in opt.param_groups])
        opt.step()
        sched.step()
    expect = [[3e-4, 6e-4]] * 6 + [[1.5e-4, 3e-4]] * 3 + [[7.5e-5, 1.5e-4]] * 2  # epochs 0-1, 2, 3
    for got, want in zip(seen, expect):
        assert got == pytest.approx(want, rel=1e-12)


def test_config_defaults_are_the_released_solver():
    s = Config().solver
    assert (s.lr, s.weight_decay, s.bias_lr_factor, tuple(s.betas)) == (3e-4, 1e-5, 2.0, (0.9, 0.99))
    assert tuple(s.decay_epochs) == (80, 90) and s.decay_factor == 0.1
