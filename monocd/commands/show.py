"""``monocd show ROOT --id ID --out PNG``: draw a KITTI-format frame's ground truth.

Front view with the 3D boxes (colour per class, front face crossed), the 10 keypoints and the horizon line of
the frame's ``planes`` file (when there is one), next to a bird's-eye view with distance and lateral scales and
a legend of the classes drawn.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from monocd.errors import FileFormatError, MonocdError


def register(subparsers) -> None:
    p = subparsers.add_parser("show", help="draw a frame's 3D boxes, keypoints and horizon, plus a bird's-eye view",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path, help="KITTI-format root (holding training/ and/or testing/)")
    p.add_argument("--id", required=True, help="frame id, e.g. 000001 (a plain number is zero padded)")
    p.add_argument("--out", required=True, type=Path, help="PNG file to write")
    p.add_argument("--split", default="training", help="folder under ROOT (default: training)")
    p.add_argument("--no-keypoints", action="store_true", help="do not draw the 10 keypoints")
    p.add_argument("--max-depth", type=float, default=80.0, help="far edge of the bird's-eye view, metres")
    p.set_defaults(func=run)


def show_frame(root: Path, frame_id: str, out: Path, *, split: str = "training", keypoints: bool = True,
               max_depth: float = 80.0) -> tuple[int, int]:
    """Draw frame ``frame_id`` of ``root/split`` into ``out``; returns the PNG's (width, height).

    Images under 300 rows are enlarged by an integer factor (:func:`display_scale`) so boxes stay legible.
    """
    import cv2

    from monocd.data.kitti import read_label, read_p2, read_plane
    from monocd.viz.scene import display_scale, frame_view

    base = Path(root) / split
    if not base.is_dir():
        raise MonocdError(f"{base}: no such folder (ROOT must hold '{split}/')")
    fid = frame_id.zfill(6) if frame_id.isdigit() else frame_id
    img_path = base / "image_2" / f"{fid}.png"
    if not img_path.is_file():
        raise FileFormatError(img_path, None, "image not found")
    image = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileFormatError(img_path, None, "not a readable image")
    p2 = read_p2(base / "calib" / f"{fid}.txt")
    label_path = base / "label_2" / f"{fid}.txt"
    labels = read_label(label_path) if label_path.is_file() else []
    if labels:
        from monocd.data.check import check_label_files

        report = check_label_files([label_path], sizes=[(image.shape[1], image.shape[0])])
        if not report.ok:
            raise MonocdError("the frame's labels are not physically possible:\n" + report.format())
    plane_path = base / "planes" / f"{fid}.txt"
    plane = read_plane(plane_path) if plane_path.is_file() else None
    title = f"{split}/{fid}: {sum(o.type != 'DontCare' for o in labels)} objects" + (
        "" if plane is not None else " (no planes file: no horizon)")
    half = max_depth / 2
    view = frame_view(image, labels, p2, plane=plane, keypoints=keypoints, title=title,
                      x_range=(-half, half), z_range=(0.0, max_depth), scale=display_scale(image.shape[0]),
                      horizon_label="horizon (planes file)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), view):
        raise MonocdError(f"{out}: could not write the PNG")
    return view.shape[1], view.shape[0]


def run(args: argparse.Namespace) -> int:
    from monocd.paths import check_output

    check_output(args.out, flag="--out", kind="file")
    w, h = show_frame(args.root, args.id, args.out, split=args.split, keypoints=not args.no_keypoints,
                      max_depth=args.max_depth)
    print(f"wrote {args.out} ({w}x{h})")
    return 0
