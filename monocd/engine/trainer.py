"""The training loop: one code path for CPU, one GPU, and many GPUs under ``torchrun``.

What it guarantees:
- **Resume continues the same trajectory**: model, optimizer, scheduler, grad scaler, RNG states, epoch
  and iteration go into every checkpoint; the data order comes from :class:`EpochSampler` (seeded by
  seed and epoch, able to start mid-epoch) and the flips from the dataset's per-(epoch, index) seeds.
- **Atomic checkpoints** (``last.pth`` after every epoch and at ``stop_at``; ``best.pth`` = best on val).
- A **non-finite loss** skips the step (on every rank together) and is logged; after
  ``solver.max_bad_steps`` in a row training stops with a clear message.
- **DDP**: ``DistributedSampler``-style sharding of each global batch, optional SyncBatchNorm, positive
  counts averaged across ranks inside the loss, rank-0 logging and checkpointing.
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from monocd.engine import build, distributed, reporting, rundir
from monocd.engine.checkpoint import (
    atomic_save,
    load_checkpoint,
    load_model_weights,
    rng_state,
    set_rng_state,
    warm_start_weights,
)
from monocd.engine.config import Config, SolverSettings, replace, save_config
from monocd.engine.progress import RunLog, progress_bar, say
from monocd.engine.sampler import EpochSampler
from monocd.errors import MonocdError
from monocd.models.heads import FusedStems


@dataclass
class TrainResult:
    out_dir: Path
    iterations: int
    epochs: int
    last_losses: dict[str, float] = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)  # one entry per evaluation
    skipped_steps: int = 0
    loss_history: list[float] = field(default_factory=list)  # total loss per step (mean over ranks)
    model: torch.nn.Module | None = None  # the trained network (unwrapped from DDP)


def seed_everything(seed: int, deterministic: bool = False) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    elif torch.cuda.is_available():
        torch.backends.cudnn.benchmark = True


def make_optimizer(model: torch.nn.Module, *, lr: float, weight_decay: float, bias_lr_factor: float,
                   betas: tuple[float, float], kind: str = "adamw", bias_weight_decay: bool = True
                   ) -> torch.optim.Optimizer:
    """The optimizer with the released parameter groups: biases at ``lr * bias_lr_factor``.

    ``kind``: ``adamw`` (decoupled weight decay; MonoCD) or ``adam`` (L2 weight decay added to the gradient;
    MonoDLE). ``bias_weight_decay=False`` leaves the biases undecayed (MonoDLE's groups).
    """
    biases, others = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (biases if name.endswith("bias") else others).append(p)
    groups = [{"params": others, "lr": lr, "weight_decay": weight_decay},
              {"params": biases, "lr": lr * bias_lr_factor, "weight_decay": weight_decay if bias_weight_decay else 0.0}]
    if kind == "adamw":
        return torch.optim.AdamW(groups, lr=lr, betas=betas, weight_decay=weight_decay)
    if kind == "adam":
        return torch.optim.Adam(groups, lr=lr, betas=betas, weight_decay=weight_decay)
    raise MonocdError(f"solver.optimizer must be 'adamw' or 'adam', got {kind!r}")


def step_lr_lambda(iters_per_epoch: int, decay_epochs: tuple[int, ...], factor: float, *,
                   warmup_epochs: int = 0, warmup_start: float = 1.0) -> Callable[[int], float]:
    """LR multiplier per iteration: ``factor ** (number of decay epochs passed)`` (stepped every iteration).

    With ``warmup_epochs > 0`` the epochs ``e < warmup_epochs`` use the cosine warm-up
    ``s + (1 - s) (1 - cos(pi e / warmup_epochs)) / 2`` with ``s = warmup_start`` (warm-up start LR / LR),
    constant within an epoch as MonoDLE's per-epoch warm-up scheduler.
    """

    def fn(it: int) -> float:
        epoch = it // max(iters_per_epoch, 1)
        if epoch < warmup_epochs:
            return warmup_start + (1 - warmup_start) * (1 - math.cos(math.pi * epoch / warmup_epochs)) / 2
        return factor ** sum(epoch >= e for e in decay_epochs)

    return fn


def make_scheduler(optimizer: torch.optim.Optimizer, s: SolverSettings, *, iters_per_epoch: int,
                   total_iters: int) -> torch.optim.lr_scheduler.LRScheduler:
    """The per-iteration LR schedule of ``solver.lr_schedule`` (``step`` or ``onecycle``, see SolverSettings).

    ``onecycle`` is :class:`torch.optim.lr_scheduler.OneCycleLR` with each parameter group's peak at
    ``onecycle_peak`` times its own starting LR (so the bias groups keep their factor), cosine annealing and
    ``beta1`` cycled within ``onecycle_momentum`` (MonoCon's cyclic LR and momentum schedule).
    """
    if s.lr_schedule == "step":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, step_lr_lambda(
            iters_per_epoch, s.decay_epochs, s.decay_factor, warmup_epochs=s.warmup_epochs,
            warmup_start=s.warmup_init_lr / s.lr))
    lo, hi = s.onecycle_momentum
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=[g["lr"] * s.onecycle_peak for g in optimizer.param_groups], total_steps=max(total_iters, 1),
        pct_start=s.onecycle_pct_up, anneal_strategy="cos", cycle_momentum=True, base_momentum=lo, max_momentum=hi,
        div_factor=s.onecycle_peak, final_div_factor=1.0 / s.onecycle_final)


def set_train_mode(model: torch.nn.Module, freeze_bn: bool) -> None:
    """``model.train()``, keeping BatchNorm layers in eval mode (running statistics) when ``freeze_bn``."""
    model.train()
    if freeze_bn:
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()


def _autocast(device: torch.device, amp: str):
    if amp == "off":
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16)


def _to_device(batch: dict, device: torch.device, channels_last: bool) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            v = v.to(device, non_blocking=True)
            if k == "image" and channels_last:
                v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


def warm_start(model: torch.nn.Module, path: Path, device: torch.device, only: tuple[str, ...] = ()) -> list[str]:
    """``solver.init_weights``: load a checkpoint of a possibly smaller network (see
    :func:`~monocd.engine.checkpoint.warm_start_weights`); the checkpoint's fused-stem branch order comes from
    the network its stored config builds."""
    from monocd.engine.config import config_from_dict

    ckpt = load_checkpoint(path, map_location=device)
    source_stems = {}
    if isinstance(ckpt.get("config"), dict):
        src = config_from_dict(ckpt["config"], str(path))
        src = replace(src, model={"pretrained": False, "pretrained_path": None})
        source_stems = {name: m.names for name, m in build.build_model(src).named_modules()
                        if isinstance(m, FusedStems)}
    return warm_start_weights(model, ckpt, path, source_stems=source_stems, only=tuple(only))


def train(cfg: Config, out_dir: str | Path, *, resume: bool = False, device: str = "auto",
          stop_at: int | None = None, log: Callable[[str], None] = say, progress: bool = True) -> TrainResult:
    """Train ``cfg`` into ``out_dir`` (``config.yaml``, ``last.pth``, ``best.pth``, ``metrics.jsonl``, ``log.txt``,
    ``tb/``).

    ``metrics.jsonl`` gets one JSON line per log interval (``"kind": "train"``: iteration, epoch, lr, the named
    losses, seconds since the start) and one per evaluation (``"kind": "val"``: the AP table and the depth
    metrics); ``log.txt`` gets every message the run logs (``log`` is called too). Before the first step the
    training (and, with periodic evaluation, the validation) split is checked (:mod:`monocd.data.check`)
    unless ``data.check`` is false. ``stop_at``: stop after that many iterations in total (writes
    ``last.pth``); used by tests and time-boxed runs. ``resume``: continue from ``out_dir/last.pth``.
    """
    out_dir = Path(out_dir)
    dev = distributed.init_distributed(device)
    rank, world = distributed.rank(), distributed.world_size()
    main = distributed.is_main()
    if cfg.solver.batch_size % world:
        raise MonocdError(f"solver.batch_size={cfg.solver.batch_size} is not divisible by {world} processes")
    per_rank_batch = cfg.solver.batch_size // world
    seed_everything(cfg.seed + rank, cfg.deterministic)

    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out_dir / "config.yaml")
        log = RunLog(out_dir / "log.txt", echo=log)
    if cfg.data.check:
        from monocd.data.check import require_clean_split

        root = build.ensure_data(cfg)
        require_clean_split(root, cfg.data.train_split, what="training")
        if cfg.eval.interval:
            require_clean_split(root, cfg.data.val_split, what="validation")

    train_set = build.build_dataset(cfg, split=cfg.data.train_split, train=True)
    sampler = EpochSampler(len(train_set), batch_size=per_rank_batch, seed=cfg.seed, rank=rank, world_size=world)
    iters_per_epoch = sampler.batches_per_epoch()
    if iters_per_epoch == 0:
        split_file = train_set.root / "ImageSets" / f"{cfg.data.train_split}.txt"
        raise MonocdError(f"the training split {split_file} has {len(train_set)} frames, fewer than one batch "
                          f"(solver.batch_size={cfg.solver.batch_size} over {world} process(es)); lower "
                          "solver.batch_size or list more frames")
    total_iters = iters_per_epoch * cfg.solver.epochs

    model = build.build_model(cfg).to(dev)
    if cfg.solver.channels_last:
        model = model.to(memory_format=torch.channels_last)
    if world > 1 and cfg.solver.sync_bn:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None) \
        if world > 1 else model

    s = cfg.solver
    optimizer = make_optimizer(model, lr=s.lr, weight_decay=s.weight_decay, bias_lr_factor=s.bias_lr_factor,
                               betas=s.betas, kind=s.optimizer, bias_weight_decay=s.bias_weight_decay)
    scheduler = make_scheduler(optimizer, s, iters_per_epoch=iters_per_epoch, total_iters=total_iters)
    scaler = torch.amp.GradScaler(dev.type, enabled=s.amp == "fp16")
    loss_fn = build.build_loss(cfg, reducer=distributed.all_reduce_sum if world > 1 else None, num_replicas=world)

    iteration, best_score, history, skipped = 0, -math.inf, [], 0
    if s.init_weights and not resume:
        fresh = warm_start(model, Path(s.init_weights), dev, s.init_only)
        if main:
            scope = f" (only {', '.join(s.init_only)})" if s.init_only else ""
            log(f"started from the weights of {s.init_weights}{scope}; {len(fresh)} tensors of this network are not in "
                f"it and keep their initialisation: {', '.join(fresh) if fresh else 'none'}")
    if resume:
        ckpt = load_checkpoint(out_dir / "last.pth", map_location=dev)
        load_model_weights(model, ckpt, out_dir / "last.pth", cfg=cfg)
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        iteration, best_score = ckpt["iteration"], ckpt.get("best_score", -math.inf)
        history, skipped = ckpt.get("history", []), ckpt.get("skipped_steps", 0)
        set_rng_state(ckpt["rng"][rank] if isinstance(ckpt["rng"], list) else ckpt["rng"])
        if main:
            rundir.rewind_logs(out_dir, ckpt, log=log)  # what a killed job logged after last.pth goes
            log(f"resumed from {out_dir / 'last.pth'} at iteration {iteration}")

    writer = build.make_writer(out_dir / "tb") if main else None

    def save(name: str, rngs: list) -> None:
        """Rank 0 writes; ``rngs`` = every rank's RNG state (gathered by all ranks beforehand)."""
        if main:
            atomic_save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                         "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict(),
                         "iteration": iteration, "epoch": iteration // iters_per_epoch,
                         "best_score": best_score, "history": history, "skipped_steps": skipped,
                         "rng": rngs, "config": build.config_dict(cfg),
                         rundir.LOG_SIZES_KEY: rundir.log_sizes(out_dir)}, out_dir / name)

    if main:  # run folder (monocd/engine/rundir.py): disk for the checkpoints; past here a failure keeps the folder
        rundir.require_free_space(out_dir, rundir.checkpoint_space(out_dir, rundir.checkpoint_bytes(model)),
                                  flag="--out", what="last.pth, best.pth and an atomic save's temporary copy")
        rundir.mark_started(out_dir)

    bar = None
    if main and progress:
        bar = progress_bar(total=total_iters if stop_at is None else min(stop_at, total_iters), initial=iteration,
                           desc="train")
        if isinstance(log, RunLog):
            log.bar = bar
    try:
        bad_in_row = 0
        last: dict[str, float] = {}
        loss_history: list[float] = []
        end = total_iters if stop_at is None else min(stop_at, total_iters)
        t_start = time.time()
        set_train_mode(net, s.freeze_bn)
        while iteration < end:
            epoch, start_batch = divmod(iteration, iters_per_epoch)
            sampler.set_epoch(epoch, start_batch)
            if hasattr(train_set, "set_epoch"):
                train_set.set_epoch(epoch)
            loader = DataLoader(train_set, batch_size=per_rank_batch, sampler=sampler, drop_last=True,
                                num_workers=cfg.data.num_workers, collate_fn=build.collate,
                                pin_memory=dev.type == "cuda", persistent_workers=False)
            for batch in loader:
                batch = _to_device(batch, dev, s.channels_last)
                with _autocast(dev, s.amp):
                    outputs = net(batch["image"], batch["edge_indices"], batch["edge_len"])
                losses = loss_fn(outputs, batch)
                total = sum(losses.values())
                # [loss, finite] averaged over ranks: one sync per step, and every rank skips together
                stat = torch.stack((total.detach().float(), torch.isfinite(total.detach()).float()))
                stat = distributed.all_reduce_mean(torch.nan_to_num(stat, nan=0.0, posinf=0.0, neginf=0.0)
                                                   if world > 1 else stat)
                mean_loss, finite = stat.tolist()
                loss_history.append(mean_loss)
                optimizer.zero_grad(set_to_none=True)
                if finite < 1.0:
                    skipped += 1
                    bad_in_row += 1
                    if main:
                        log(f"iteration {iteration}: non-finite loss "
                            f"({', '.join(k for k, v in losses.items() if not torch.isfinite(v))}); step skipped")
                    if bad_in_row >= s.max_bad_steps:
                        raise MonocdError(f"{bad_in_row} non-finite losses in a row at iteration {iteration}; "
                                          "stopping (lower solver.lr, or try solver.amp=off)")
                else:
                    bad_in_row = 0
                    scaler.scale(total).backward()
                    if s.grad_clip > 0:
                        scaler.unscale_(optimizer)
                        torch.nn.utils.clip_grad_norm_(model.parameters(), s.grad_clip)
                    scaler.step(optimizer)
                    scaler.update()
                scheduler.step()
                iteration += 1
                if main and (iteration % cfg.log_interval == 0 or iteration == end):
                    last = {k: float(v.detach()) for k, v in losses.items()}
                    last["total"] = mean_loss
                    with (out_dir / "metrics.jsonl").open("a") as f:
                        f.write(json.dumps({"kind": "train", "iteration": iteration, "epoch": iteration / iters_per_epoch,
                                            "lr": optimizer.param_groups[0]["lr"], "losses": last,
                                            "seconds": round(time.time() - t_start, 2)}) + "\n")
                    if writer is not None:
                        for k, v in last.items():
                            writer.add_scalar(f"loss/{k}", v, iteration)
                        writer.add_scalar("lr", optimizer.param_groups[0]["lr"], iteration)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{mean_loss:.3f}", refresh=False)
                if iteration >= end or iteration % iters_per_epoch == 0:
                    break
            epoch_done = iteration % iters_per_epoch == 0
            if epoch_done or iteration >= end:
                rngs = distributed.all_gather_objects(rng_state())  # collective: every rank
            if epoch_done:
                ep = iteration // iters_per_epoch
                is_last = iteration >= total_iters
                if cfg.eval.interval and (ep % cfg.eval.interval == 0 or is_last):
                    metrics = reporting.evaluate_model(cfg, model, dev, split=cfg.data.val_split)
                    if main:
                        metrics["epoch"], metrics["iteration"] = ep, iteration
                        history.append(metrics)
                        score = build.select_score(metrics, cfg.eval.select_metric)
                        with (out_dir / "metrics.jsonl").open("a") as f:
                            f.write(json.dumps({"kind": "val", **metrics}) + "\n")
                        if writer is not None:
                            build.log_metrics(writer, metrics, iteration)
                            reporting.log_images(writer, cfg, model, dev, iteration)
                        log(reporting.format_metrics(metrics, title=f"epoch {ep}: last model on val"))
                        if score > best_score:
                            best_score = score
                            save("best.pth", rngs)
                    set_train_mode(net, s.freeze_bn)
                save("last.pth", rngs)
            elif iteration >= end:
                save("last.pth", rngs)
    finally:  # the bar's line is ended before any error message (or the summary) is printed
        if bar is not None:
            bar.close()
        if isinstance(log, RunLog):
            log.bar = None
        if writer is not None:
            writer.close()
    distributed.barrier()
    if main:
        log(f"trained {iteration} iterations in {time.time() - t_start:.0f} s; checkpoints in {out_dir}")
        if history:
            best = max(history, key=lambda m: build.select_score(m, cfg.eval.select_metric))
            log(f"{cfg.eval.select_metric}: last epoch ({history[-1]['epoch']}) "
                f"{build.select_score(history[-1], cfg.eval.select_metric):.2f}; best on val (epoch {best['epoch']}, "
                f"best.pth, selected on the validation split) {build.select_score(best, cfg.eval.select_metric):.2f}")
    return TrainResult(out_dir=out_dir, iterations=iteration, epochs=iteration // iters_per_epoch,
                       last_losses=last, history=history, skipped_steps=skipped, loss_history=loss_history,
                       model=model)
