"""Every ablation / release switch trains end to end through the engine (build_loss, trainer, evaluation
with the switched decoder) and lowers the loss on a fixed pair of frames."""

from __future__ import annotations

import math

import pytest

from monocd.engine.config import load_config
from monocd.engine.trainer import train


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from monocd.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("tiny_ablation") / "data"
    generate_dataset(root, frames=5, seed=4, size=(256, 96), val_fraction=0.2)
    return root


@pytest.mark.parametrize("switches", [
    ["model.y_source=local"],
    ["model.horizon_only=true"],
    ["model.y_source=fixed", "model.comp_form=eq15"],
    ["released_bugs.y_glo_doubled_center=true", "released_bugs.comp_loss_sum=true", "decode.released_semantics=true",
     "model.horizon_profile=released"],
], ids=["local", "horizon_only", "fixed_eq15", "released"])
def test_switch_trains_and_evaluates(tiny_root, tmp_path, monkeypatch, switches):
    from monocd.engine import build

    cfg = load_config("configs/tiny_cpu.yaml", [f"data.root={tiny_root}", "data.synthetic=false", "solver.epochs=4",
                                                "solver.lr=1e-3", "data.flip_prob=0", "seed=1", "eval.interval=0",
                                                *switches])
    ds = build.build_dataset(cfg, split="train", train=True)
    ds.ids = ds.ids[:2]
    real = build.build_dataset
    monkeypatch.setattr(build, "build_dataset", lambda c, *, split, train, root=None: ds if train else real(
        c, split=split, train=train, root=root))
    res = train(cfg, tmp_path / "run", progress=False, log=lambda s: None, device="cpu")
    h = res.loss_history
    assert all(math.isfinite(v) for v in h) and h[-1] < h[0]
