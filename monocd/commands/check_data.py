"""``monocd check-data ROOT [--split S] [--decode-images]``: every problem of a split's files at once.

Reads every label, calib and planes file of the split and each image's header (its size; pixels are decoded
only with ``--decode-images``) and prints one line per problem (file:line: field: what was expected):
missing files, malformed lines, non-positive dimensions, boxes at or behind the camera, truncation outside
[0, 1], occlusion outside {0, 1, 2, 3}, 2D boxes outside the image or with x2 <= x1, road planes whose
normal is not roughly vertical. Exits 1 when there is any problem. ``train``, ``eval`` and ``analyze`` run the
same check on their split first (``--set data.check=false`` skips it).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("check-data", help="check a split's labels, calib, planes and images; list every problem",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path, help="KITTI-format root (holding ImageSets/ and training/ or testing/)")
    p.add_argument("--split", default="trainval",
                   help="split name under ROOT/ImageSets (default trainval) or a path to a split file")
    p.add_argument("--decode-images", action="store_true", help="decode every image fully (slower)")
    p.add_argument("--require-planes", action="store_true", help="a missing planes file is a problem")
    p.add_argument("--any-type", action="store_true", help="accept object types other than KITTI's")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from monocd.data.check import check_split
    from monocd.data.kitti import KITTI_TYPES
    from monocd.errors import MonocdError

    if not args.root.is_dir():
        raise MonocdError(f"{args.root}: no such folder (the dataset root)")
    report = check_split(args.root, args.split, decode_images=args.decode_images,
                         require_planes=args.require_planes, known_types=None if args.any_type else KITTI_TYPES)
    print(report.format(), flush=True)
    return 0 if report.ok else 1
