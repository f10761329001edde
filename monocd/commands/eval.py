"""``monocd eval``: score KITTI result files (folder mode), or a checkpoint on a split (checkpoint mode).

Folder mode::

    monocd eval --gt-dir DIR --pred-dir DIR [--split FILE] [--classes Car Pedestrian Cyclist]
                [--json OUT] [--sampling devkit|recall]

prints the familiar table (class x metric x difficulty, AP|R40 and AP|R11, strict and loose overlaps) and
optionally writes ``{class: {"strict"|"loose": {"bbox"|"aos"|"bev"|"3d": {"R40"|"R11": {difficulty: AP}}}},
"seconds": ...}``. The scoring itself is :func:`monocd.eval.kitti.evaluate_folders`.

Checkpoint mode (``monocd eval CONFIG --ckpt CKPT``) is reserved for the engine: the positional ``CONFIG``
is parsed already, and is refused until the engine provides it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from monocd.errors import MonocdError


def register(sub) -> None:
    from monocd.eval.kitti import CLASSES

    p = sub.add_parser(
        "eval", help="score KITTI result files against label_2 (official-equivalent AP)",
        description="Score a folder of KITTI result files (one <id>.txt per frame, 16 fields with the score) "
                    "against ground-truth label_2 files: 2D, AOS, BEV and 3D AP, R40 and R11.")
    p.add_argument("config", nargs="?", default=None,
                   help="YAML config: checkpoint mode with --ckpt (not available yet)")
    p.add_argument("--ckpt", default=None, help="checkpoint to run (checkpoint mode)")
    p.add_argument("--gt-dir", default=None, help="folder of ground-truth label files (label_2)")
    p.add_argument("--pred-dir", default=None, help="folder of result files; a missing file = no detections")
    p.add_argument("--split", default=None, help="ImageSets file of frame ids (default: every label file)")
    p.add_argument("--classes", nargs="+", default=list(CLASSES), metavar="CLASS",
                   help=f"classes to score (default {' '.join(CLASSES)})")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the APs as JSON to OUT")
    p.add_argument("--sampling", choices=("devkit", "recall"), default="devkit",
                   help="curve sampling: devkit (official; needs >= 41 objects per class) or recall "
                        "(right for tiny sets, not comparable with papers)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.config is not None or args.ckpt is not None:
        raise MonocdError("checkpoint mode not available (monocd eval CONFIG --ckpt CKPT needs the engine); "
                          "score result files with --gt-dir and --pred-dir")
    if not args.gt_dir or not args.pred_dir:
        raise MonocdError("folder mode needs both --gt-dir and --pred-dir")
    from monocd.data.kitti import read_split
    from monocd.eval.kitti import evaluate_folders

    split = read_split(args.split) if args.split else None
    t0 = time.perf_counter()
    result = evaluate_folders(args.gt_dir, args.pred_dir, split, classes=tuple(args.classes),
                              sampling=args.sampling)
    total = time.perf_counter() - t0
    print(result.format_table())
    print(f"scored {result.num_frames} frames in {result.seconds:.2f} s "
          f"({total:.2f} s with reading the files)")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(result.to_json() + "\n")
        print(f"wrote {out}", file=sys.stderr)
    return 0
