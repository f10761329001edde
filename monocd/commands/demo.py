"""``monocd demo [--long]``: synthetic data -> train on the CPU -> evaluate -> analyze -> report folder."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on a CPU in minutes: synth, train, eval, analyze, report",
                       description="Times a fixed reference workload (the machine probe), generates a synthetic "
                                   "KITTI-format dataset, scores the untrained network, trains a small MonoCD on "
                                   "the CPU, evaluates it, runs the complementarity analysis and writes "
                                   "<out>/report.md with tables and pictures (and log.txt). --long: the longer, "
                                   "better run (configs/demo_cpu_long.yaml).")
    p.add_argument("--out", default=None, help="report folder (default runs/demo, with --long runs/demo_long)")
    p.add_argument("--long", action="store_true", help="the longer recipe: more frames and iterations")
    p.add_argument("--config", default=None, help="config (default configs/demo_cpu.yaml or demo_cpu_long.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted config override (repeatable)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-probe", action="store_true",
                   help="skip the machine probe (a few seconds; the times are then not comparable)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from monocd.engine.demo import run_demo
    from monocd.engine.progress import say
    from monocd.engine.rundir import RunFolder

    out = args.out or ("runs/demo_long" if args.long else "runs/demo")
    # locked; the demo never declares a start, so any input error removes what this call created
    with RunFolder(out, job="demo"):
        report = run_demo(out, args.config, tuple(args.overrides), device=args.device, long=args.long,
                          probe=not args.no_probe)
    say(f"report: {report}")
    return 0
