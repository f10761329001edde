import math
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from monocd.engine.checkpoint import atomic_save, load_checkpoint
from monocd.engine.config import load_config
from monocd.engine.trainer import train
from monocd.errors import MonocdError

TINY = "configs/tiny_cpu.yaml"


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from monocd.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("tiny") / "data"
    generate_dataset(root, frames=10, seed=3, size=(256, 96), val_fraction=0.2)
    return root


def tiny_cfg(root, *extra):
    return load_config(TINY, [f"data.root={root}", "data.synthetic=false", *extra])


def test_a_few_steps_decrease_the_loss(tiny_root, tmp_path, monkeypatch):
    # the same 2 frames every step: the loss has to go down
    from monocd.engine import build

    cfg = tiny_cfg(tiny_root, "solver.epochs=6", "solver.lr=1e-3", "data.flip_prob=0", "seed=1")
    ds = build.build_dataset(cfg, split="train", train=True)
    ds.ids = ds.ids[:2]
    monkeypatch.setattr(build, "build_dataset", lambda *a, **k: ds)
    res = train(cfg, tmp_path / "run", progress=False, log=lambda s: None, device="cpu")
    h = res.loss_history
    assert len(h) == 6 and all(math.isfinite(v) for v in h)
    assert sum(h[-2:]) < sum(h[:2])
    assert (tmp_path / "run" / "last.pth").is_file() and (tmp_path / "run" / "config.yaml").is_file()


def test_resume_continues_the_same_trajectory(tiny_root, tmp_path):
    # 8 training frames, batch 2: 4 iterations per epoch; the resumed run stops mid-epoch twice
    cfg = tiny_cfg(tiny_root, "solver.epochs=2", "solver.decay_epochs=[1]", "deterministic=true")
    straight = train(cfg, tmp_path / "a", progress=False, log=lambda s: None, device="cpu", stop_at=6)
    assert straight.iterations == 6
    train(cfg, tmp_path / "b", progress=False, log=lambda s: None, device="cpu", stop_at=1)  # mid-epoch
    train(cfg, tmp_path / "b", progress=False, log=lambda s: None, device="cpu", stop_at=5, resume=True)
    resumed = train(cfg, tmp_path / "b", progress=False, log=lambda s: None, device="cpu", stop_at=6,
                    resume=True)
    assert resumed.iterations == straight.iterations
    a = load_checkpoint(tmp_path / "a" / "last.pth")["model"]
    b = load_checkpoint(tmp_path / "b" / "last.pth")["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_interrupted_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pth"
    atomic_save({"model": {"w": torch.ones(3)}, "iteration": 1}, path)

    def broken_save(obj, f, *a, **k):
        f.write(b"partial bytes")
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        atomic_save({"model": {"w": torch.zeros(3)}, "iteration": 2}, path)
    monkeypatch.undo()
    ckpt = load_checkpoint(path)
    assert ckpt["iteration"] == 1 and torch.equal(ckpt["model"]["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["last.pth"]  # no temporary left behind


def test_non_finite_losses_skip_then_stop(tiny_root, tmp_path, monkeypatch):
    from monocd.engine import build

    real = build.build_loss

    def nan_loss(cfg, **kwargs):
        fn = real(cfg, **kwargs)
        return lambda out, batch: {**fn(out, batch), "bad": torch.tensor(math.nan)}

    monkeypatch.setattr(build, "build_loss", nan_loss)
    logs = []
    cfg = tiny_cfg(tiny_root, "solver.epochs=3", "solver.max_bad_steps=3")
    with pytest.raises(MonocdError, match="3 non-finite losses in a row"):
        train(cfg, tmp_path / "run", progress=False, log=logs.append, device="cpu")
    assert sum("non-finite loss (bad); step skipped" in m for m in logs) == 3


# ---------------------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg, out, results) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from monocd.engine import distributed

    res = train(cfg, out, progress=False, log=lambda s: None, device="cpu", stop_at=2)
    results[rank] = {"loss": res.loss_history, "state": {k: v.clone() for k, v in res.model.state_dict().items()}}
    distributed.cleanup()


def test_ddp_two_gloo_processes_match_one_process(tiny_root, tmp_path):
    cfg = tiny_cfg(tiny_root, "solver.epochs=1", "solver.freeze_bn=true", "deterministic=true",
                   "data.flip_prob=0")
    manager = mp.Manager()
    results = manager.dict()
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, tmp_path / "ddp", results), nprocs=2, join=True)
    single = train(cfg, tmp_path / "single", progress=False, log=lambda s: None, device="cpu", stop_at=2)
    # every rank reports the same (all-reduced) loss, equal to one process on the same global batch
    assert results[0]["loss"] == pytest.approx(results[1]["loss"], rel=1e-6)
    assert results[0]["loss"] == pytest.approx(single.loss_history, rel=1e-4)
    a, a1 = results[0]["state"], results[1]["state"]
    for k in a:  # DDP keeps the ranks' parameters identical
        assert torch.equal(a[k], a1[k]), k
    b = load_checkpoint(tmp_path / "single" / "last.pth")["model"]
    # and the weights equal one process's. Adam divides by sqrt(v): where a gradient is ~1e-12 the two
    # summation orders can move a weight by up to lr in different directions, so bound those by 2 lr per
    # step and ask the bulk to agree closely.
    diffs = torch.cat([(a[k].double() - b[k].double()).abs().flatten() for k in a])
    assert float(diffs.max()) <= 2 * cfg.solver.lr * 2
    assert float((diffs > 1e-6).double().mean()) < 1e-3


def test_periodic_evaluation_writes_best_metrics_and_pictures(tiny_root, tmp_path):
    import json

    logs = []
    cfg = tiny_cfg(tiny_root, "solver.epochs=2", "eval.interval=1", "decode.score_threshold=0.0",
                   "eval.sampling=recall")
    res = train(cfg, tmp_path / "run", progress=False, log=logs.append, device="cpu")
    rows = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    lines = [r for r in rows if r["kind"] == "val"]
    assert len(lines) == 2 and len(res.history) == 2
    # one training line per log interval (log_interval 1: every iteration), with the named losses
    train_rows = [r for r in rows if r["kind"] == "train"]
    assert [r["iteration"] for r in train_rows] == list(range(1, res.iterations + 1))
    assert train_rows[-1]["losses"] == res.last_losses and train_rows[0]["lr"] == cfg.solver.lr
    # log.txt holds every logged message, the evaluator tables included
    text = (tmp_path / "run" / "log.txt").read_text()
    assert all(s in text for s in logs) and "last model on val" in text
    m = lines[-1]
    assert m["epoch"] == 2 and "Car" in m["ap"] and m["depth"]["objects"] > 0
    assert {"direct_mae", "comp_center_mae", "esop_comp_center", "cs", "y_glo_mae"} <= set(m["depth"])
    assert (tmp_path / "run" / "best.pth").is_file()
    assert any("best on val" in s for s in logs) and any("last model on val" in s for s in logs)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(tmp_path / "run" / "tb"))
    ea.Reload()
    assert {"val/detections", "val/horizon_heatmap"} <= set(ea.Tags()["images"])
    assert "loss/horizon_hm_loss" in ea.Tags()["scalars"] and "lr" in ea.Tags()["scalars"]


def test_bf16_autocast_and_channels_last_train(tiny_root, tmp_path):
    # CPU autocast runs the same code path as CUDA's: the focal losses and DCN stay float32 islands
    cfg = tiny_cfg(tiny_root, "solver.epochs=1", "solver.amp=bf16", "solver.channels_last=true",
                   "model.neck=dcn")
    res = train(cfg, tmp_path / "run", progress=False, log=lambda s: None, device="cpu", stop_at=2)
    assert res.iterations == 2 and res.skipped_steps == 0
    assert all(math.isfinite(v) for v in res.loss_history)
