"""The pieces of the training loop (:mod:`monocd.engine.trainer`): :func:`train_step`, :class:`Checkpointer`,
:class:`TrainLog` and :class:`PeriodicEvaluation`, on a one-parameter network (no dataset, no detector)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from monocd.engine.trainer import (
    Checkpointer,
    PeriodicEvaluation,
    Runtime,
    StepResult,
    TrainLog,
    TrainState,
    grad_scaler,
    train_step,
    wrap_model,
)

CPU = torch.device("cpu")


class Scale(torch.nn.Module):
    """``y = sum(w * image)``: the gradient of y with respect to w is the image, by hand."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor([1.0, -2.0, 0.5]))

    def forward(self, image, edge_indices, edge_len):
        return {"y": (self.w * image).sum()}


def _batch(image=(3.0, 4.0, 0.0)) -> dict:
    return {"image": torch.tensor(image), "edge_indices": torch.zeros(1, 2, dtype=torch.long),
            "edge_len": torch.tensor(0), "frame_id": ["x"]}


def _two_terms(outputs: dict, batch: dict) -> dict:
    return {"a": outputs["y"], "b": 2.0 * outputs["y"]}


def _step(net, grad_clip=0.0, loss_fn=_two_terms, lr=0.1):
    opt = torch.optim.SGD(net.parameters(), lr=lr)
    res = train_step(net, _batch(), loss_fn=loss_fn, optimizer=opt, scaler=grad_scaler(CPU, "off"), device=CPU,
                     grad_clip=grad_clip)
    return res, opt


def test_train_step_descends_the_gradient_of_the_summed_losses():
    net = Scale()
    res, _ = _step(net)
    # y = 1*3 - 2*4 + 0 = -5; total = y + 2y = -15; d total / d w = 3 * image = (9, 12, 0)
    assert res.stepped and res.total == pytest.approx(-15.0)
    assert list(res.losses) == ["a", "b"] and float(res.losses["b"].detach()) == pytest.approx(-10.0)
    torch.testing.assert_close(net.w.detach(), torch.tensor([1.0 - 0.9, -2.0 - 1.2, 0.5]))


def test_train_step_clips_the_global_gradient_norm():
    net = Scale()
    _step(net, grad_clip=3.0)
    # |(9, 12, 0)| = 15 -> scaled to norm 3: (1.8, 2.4, 0); SGD lr 0.1
    torch.testing.assert_close(net.w.detach(), torch.tensor([1.0 - 0.18, -2.0 - 0.24, 0.5]), rtol=0, atol=1e-6)


def test_train_step_skips_a_non_finite_loss_without_touching_the_weights():
    net = Scale()
    net.w.grad = torch.ones(3)  # a stale gradient must not be applied either

    def with_nan(outputs, batch):
        return {**_two_terms(outputs, batch), "bad": torch.tensor(math.nan)}

    res, _ = _step(net, loss_fn=with_nan)
    assert not res.stepped and res.non_finite() == ["bad"]
    assert torch.equal(net.w.detach(), torch.tensor([1.0, -2.0, 0.5])) and net.w.grad is None


def test_wrap_model_without_ddp_returns_the_model_twice():
    model, net = wrap_model(Scale(), Runtime(device=CPU, rank=0, world_size=1), channels_last=False, sync_bn=True)
    assert net is model and Runtime(device=CPU, rank=0, world_size=1).main
    assert not Runtime(device=CPU, rank=1, world_size=2).main


def _modules(lr=0.1):
    net = Scale()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: 0.5 ** it)
    return net, opt, sched, grad_scaler(CPU, "off")


def test_checkpointer_writes_the_documented_keys_and_resume_restores_them(tmp_path):
    net, opt, sched, scaler = _modules()
    train_step(net, _batch(), loss_fn=_two_terms, optimizer=opt, scaler=scaler, device=CPU)
    sched.step()
    ck = Checkpointer(tmp_path, model=net, optimizer=opt, scheduler=sched, scaler=scaler, iters_per_epoch=4,
                      config={"seed": 3}, main=True)
    state = TrainState(iteration=6, best_score=1.5, history=[{"epoch": 1}], skipped=2)
    line = '{"kind": "train", "iteration": 6}\n'
    (tmp_path / "metrics.jsonl").write_text(line)
    torch.manual_seed(11)
    ck.save("last.pth", state, ck.gather_rng())
    after_save = torch.rand(4)
    saved = torch.load(tmp_path / "last.pth", weights_only=False)
    assert list(saved) == ["model", "optimizer", "scheduler", "scaler", "iteration", "epoch", "best_score",
                           "history", "skipped_steps", "rng", "config", "log_sizes"]
    assert saved["epoch"] == 1 and saved["skipped_steps"] == 2 and saved["config"] == {"seed": 3}
    assert isinstance(saved["rng"], list) and len(saved["rng"]) == 1  # one entry per rank
    assert saved["log_sizes"] == {"metrics.jsonl": len(line)}  # what --resume cuts the logs back to

    net2, opt2, sched2, scaler2 = _modules(lr=0.7)
    ck2 = Checkpointer(tmp_path, model=net2, optimizer=opt2, scheduler=sched2, scaler=scaler2, iters_per_epoch=4,
                       config={}, main=True)
    torch.manual_seed(0)
    resumed = ck2.resume(device=CPU, rank=0)
    assert resumed == state
    assert torch.equal(net2.w, net.w) and opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"] == 0.05
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    assert torch.equal(torch.rand(4), after_save)  # the RNG continues where the checkpoint left it


def test_checkpointer_off_rank_zero_writes_nothing(tmp_path):
    net, opt, sched, scaler = _modules()
    ck = Checkpointer(tmp_path, model=net, optimizer=opt, scheduler=sched, scaler=scaler, iters_per_epoch=4,
                      config={}, main=False)
    ck.save("last.pth", TrainState(), [])
    assert list(tmp_path.iterdir()) == []


def _result(total: float) -> StepResult:
    return StepResult(losses={"hm_loss": torch.tensor(total - 1.0), "depth_loss": torch.tensor(1.0)}, total=total,
                      stepped=True)


def test_train_log_writes_a_line_every_interval_and_at_the_last_step(tmp_path):
    logs = []
    tl = TrainLog(tmp_path, log=logs.append, main=True, progress=False, total=5, initial=0, iters_per_epoch=4,
                  log_interval=2)
    tl.start()
    for it in range(1, 6):
        tl.step(it, _result(float(it)), lr=0.25)
    tl.skipped(5, StepResult(losses={"a": torch.tensor(1.0), "b": torch.tensor(math.inf)}, total=0.0, stepped=False))
    tl.close()
    rows = [json.loads(s) for s in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [2, 4, 5]  # interval 2, and the last step
    assert [r["epoch"] for r in rows] == [0.5, 1.0, 1.25] and all(r["kind"] == "train" and r["lr"] == 0.25 for r in rows)
    assert rows[-1]["losses"] == {"hm_loss": 4.0, "depth_loss": 1.0, "total": 5.0} == tl.last
    assert logs == ["iteration 5: non-finite loss (b); step skipped"]


def test_train_log_off_rank_zero_writes_and_says_nothing(tmp_path):
    logs = []
    tl = TrainLog(tmp_path, log=logs.append, main=False, progress=True, total=2, initial=0, iters_per_epoch=1,
                  log_interval=1)
    tl.step(1, _result(1.0), lr=0.1)
    tl.skipped(1, _result(1.0))
    tl.summary(1, tmp_path, [], "Car/3d/AP/R40/moderate")
    tl.close()
    assert list(tmp_path.iterdir()) == [] and logs == [] and tl.last == {}


@pytest.mark.parametrize(("interval", "due_epochs"), [(0, []), (1, [1, 2, 3, 4, 5]), (2, [2, 4, 5]), (3, [3, 5])])
def test_periodic_evaluation_is_due_every_interval_and_at_the_last_epoch(interval, due_epochs):
    from monocd.engine.config import Config, replace

    cfg = replace(Config(), eval={"interval": interval})
    ev = PeriodicEvaluation(cfg, model=Scale(), device=CPU, main=True)
    assert [e for e in range(1, 6) if ev.due(e, last=e == 5)] == due_epochs
