"""``monocd demo``: synthetic data -> train on the CPU -> evaluate -> analysis -> report folder."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on a CPU in minutes: synth, train, eval, analyze, report",
                       description="Generates a synthetic KITTI-format dataset, scores the untrained network, "
                                   "trains a small MonoCD on the CPU, evaluates it, runs the complementarity "
                                   "analysis and writes <out>/report.md with tables and pictures.")
    p.add_argument("--out", default="runs/demo", help="report folder (default runs/demo)")
    p.add_argument("--config", default=None, help="config (default configs/demo_cpu.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted config override (repeatable)")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from monocd.engine.demo import run_demo

    report = run_demo(args.out, args.config, tuple(args.overrides), device=args.device)
    print(f"report: {report}")
    return 0
