"""``monocd train CONFIG [--data-root DIR] [--out DIR] [--resume] [--set key=value ...]``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="YAML config (see configs/)")
    p.add_argument("--data-root", help="dataset root (overrides data.root)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted config override, e.g. --set solver.lr=1e-4 (repeatable)")


def config_from_args(args: argparse.Namespace):
    from monocd.engine.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "data_root", None):
        overrides.append(f"data.root={args.data_root}")
    return load_config(args.config, overrides)


def register(sub) -> None:
    p = sub.add_parser("train", help="train a detector from a YAML config (CPU, 1 GPU, or torchrun DDP)",
                       description="Train a detector. Under torchrun every process runs this same command.")
    add_config_args(p)
    p.add_argument("--out", default=None, help="run folder (default runs/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pth")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--stop-at", type=int, default=None, help="stop after this many iterations in total")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The run folder is locked for this job (by rank 0 alone under torchrun: the other ranks write nothing
    there); a start that fails on its input (config, data, a --resume checkpoint of another network) removes
    what it created there (:class:`~monocd.engine.rundir.RunFolder`)."""
    from contextlib import nullcontext

    from monocd.engine.distributed import launch_from_env
    from monocd.engine.rundir import RunFolder
    from monocd.engine.trainer import train

    out = Path(args.out or Path("runs") / Path(args.config).stem)
    launch = launch_from_env()
    with RunFolder(out, job="train") if launch is None or launch.rank == 0 else nullcontext():
        cfg = config_from_args(args)
        train(cfg, out, resume=args.resume, device=args.device, stop_at=args.stop_at)
    return 0
