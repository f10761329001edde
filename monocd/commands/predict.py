"""``monocd predict --ckpt CKPT --images PATH|GLOB (--calib FILE | --intrinsics fx,fy,cx,cy) --out DIR``."""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

from monocd.errors import MonocdError


def register(sub) -> None:
    p = sub.add_parser("predict", help="detect 3D boxes on your own images with your camera",
                       description="Run a trained checkpoint on images of any size. An image that fits the "
                                   "network canvas is padded; a larger one is resized with its intrinsics "
                                   "(each result says which). Writes <name>.txt (KITTI result lines, in the "
                                   "original image's pixels and camera frame) and <name>.json per image.")
    p.add_argument("--ckpt", required=True, help="checkpoint written by monocd train (holds its config)")
    p.add_argument("--images", required=True, nargs="+", help="image files, folders or glob patterns")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--calib", help="KITTI calib file (its P2 is used for every image)")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the given images")
    p.add_argument("--camera-height", type=float, default=None,
                   help="camera height above the road in metres (default: the checkpoint's, 1.65 for KITTI)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--viz", action="store_true", help="also write <name>.png: front view + BEV + per-branch BEVs")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)


def _image_paths(specs: list[str]) -> list[Path]:
    out: list[Path] = []
    for s in specs:
        p = Path(s)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        elif any(c in s for c in "*?["):
            matches = sorted(Path(m) for m in glob.glob(s))
            if not matches:
                raise MonocdError(f"--images {s}: the pattern matches no file")
            out += matches
        else:
            if not p.is_file():
                raise MonocdError(f"{p}: image file not found")
            out.append(p)
    if not out:
        raise MonocdError("--images: no image files found")
    return out


def run(args: argparse.Namespace) -> int:
    import cv2

    from monocd.data.dataset import read_image
    from monocd.data.kitti import read_p2, write_label
    from monocd.engine.predictor import Predictor, intrinsics_p2
    from monocd.paths import check_output

    check_output(args.out, flag="--out")
    P2 = read_p2(args.calib) if args.calib else intrinsics_p2(args.intrinsics)
    images = _image_paths(args.images)
    predictor = Predictor.from_checkpoint(args.ckpt, device=args.device, camera_height=args.camera_height)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in images:
        image = read_image(path)
        pred = predictor(image, P2)
        write_label(out / f"{path.stem}.txt", pred.objects, with_score=True)
        record = {
            "image": str(path), "image_size": [image.shape[1], image.shape[0]], "fit": pred.fit,
            "horizon": {"k": pred.horizon_line[0], "b": pred.horizon_line[1]},
            "ground_plane": list(pred.ground_plane),
            "objects": [{"class": o.type, "score": o.score, "box2d": list(o.box2d), "dims_hwl": list(o.dims),
                         "location": list(o.location), "ry": o.ry, "alpha": o.alpha,
                         "branch_depths": [float(v) for v in pred.branch_depths[i]]}
                        for i, o in enumerate(pred.objects)],
        }
        (out / f"{path.stem}.json").write_text(json.dumps(record, indent=1))
        if args.viz:
            from monocd.engine.inference import BRANCHES_BASELINE, BRANCHES_MONOCD
            from monocd.engine.pictures import branch_panels, prediction_view
            from monocd.viz import side_by_side

            bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            plane = pred.ground_plane if all(v == v for v in pred.ground_plane) else None
            view = prediction_view(bgr, P2, pred.objects, plane=plane, title=f"{path.name} ({pred.fit})")
            names = BRANCHES_MONOCD if predictor.cfg.model.complementary else BRANCHES_BASELINE
            panels = branch_panels(pred.objects, pred.branch_depths, names, P2, image.shape[1])
            cv2.imwrite(str(out / f"{path.stem}.png"), side_by_side(view, panels))
        print(f"{path}: {len(pred.objects)} objects ({pred.fit}) -> {out / (path.stem + '.txt')}")
    return 0
