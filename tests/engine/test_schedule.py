"""The LR schedules of ``solver.lr_schedule``: step decay and the one-cycle schedule with cyclic beta1."""

from __future__ import annotations

import math

import pytest
import torch

from monocd.engine.config import SolverSettings, load_config
from monocd.engine.trainer import make_optimizer, make_scheduler


def _run(s: SolverSettings, total: int, iters_per_epoch: int = 10):
    model = torch.nn.Linear(2, 2)
    opt = make_optimizer(model, lr=s.lr, weight_decay=s.weight_decay, bias_lr_factor=s.bias_lr_factor, betas=s.betas)
    sched = make_scheduler(opt, s, iters_per_epoch=iters_per_epoch, total_iters=total)
    lrs, betas = [], []
    for _ in range(total):
        lrs.append([g["lr"] for g in opt.param_groups])
        betas.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    return lrs, betas


def test_onecycle_follows_the_cosine_cycle_of_lr_and_beta1():
    s = SolverSettings(lr=2.25e-4, betas=(0.95, 0.99), lr_schedule="onecycle")
    total = 101
    lrs, betas = _run(s, total)
    up = s.onecycle_pct_up * total - 1  # OneCycleLR's phase end (steps counted from 0)
    peak = 10 * s.lr

    def expect(step: int) -> tuple[float, float]:
        if step <= up:
            f = step / up
            a, b, ma, mb = s.lr, peak, 0.95, 0.85
        else:
            f = (step - up) / (total - 1 - up)
            a, b, ma, mb = peak, s.lr * 1e-4, 0.85, 0.95
        c = (1 + math.cos(math.pi * f)) / 2
        return b + (a - b) * c, mb + (ma - mb) * c

    for step in (0, 10, 39, 40, 70, 100):
        lr, beta = expect(step)
        assert lrs[step][0] == pytest.approx(lr, rel=1e-6), step
        assert lrs[step][1] == pytest.approx(2 * lr, rel=1e-6), step  # the bias group keeps its factor
        assert betas[step] == pytest.approx(beta, rel=1e-6), step
    assert max(r[0] for r in lrs) == pytest.approx(peak, rel=1e-3)
    assert lrs[-1][0] == pytest.approx(s.lr * 1e-4, rel=1e-6)


def test_step_schedule_is_unchanged():
    s = SolverSettings(lr=1e-3, decay_epochs=(2, 3), decay_factor=0.1)
    lrs, betas = _run(s, 40)
    assert [lrs[i][0] for i in (0, 19, 20, 30)] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-5])
    assert set(betas) == {0.9}


def test_lr_schedule_is_a_config_field():
    cfg = load_config(None, ["solver.lr_schedule=onecycle", "solver.onecycle_momentum=[0.8, 0.9]"])
    assert cfg.solver.lr_schedule == "onecycle" and cfg.solver.onecycle_momentum == (0.8, 0.9)
