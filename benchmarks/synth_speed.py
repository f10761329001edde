"""Synthetic generator speed: frames per second on one core, rendering alone and rendering plus writing.

    .venv/bin/python benchmarks/synth_speed.py [--frames 60] [--sizes 1242x375,640x192] [--repeat 3] [--profile kitti]

"write" is ``generate_dataset`` with one worker: render, PNG (zlib level 1, sub filter), label, calib,
planes and split files, into a temporary folder. One torch and one OpenCV thread. Prints one JSON object
with the median and best of the repeats per size, objects per frame and the machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import torch
from machine import machine_info  # benchmarks/machine.py: the script folder is on sys.path

from monocd.data.synthetic import frame_rng, generate_dataset, render_frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sizes", default="1242x375,640x192")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", default="kitti", choices=("kitti", "stress"), help="scene profile (default kitti)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    result: dict = {"benchmark": "synth_speed", "frames": args.frames, "profile": args.profile, "sizes": {}}
    for text in args.sizes.split(","):
        w, h = (int(v) for v in text.split("x"))
        render_frame(frame_rng(0, 0), (w, h), profile=args.profile)  # warm-up
        render_fps, write_fps = [], []
        n_obj = 0
        for r in range(args.repeat):
            t = time.perf_counter()
            for i in range(args.frames):
                n_obj += len(render_frame(frame_rng(r, i), (w, h), profile=args.profile).objects)
            render_fps.append(args.frames / (time.perf_counter() - t))
            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                generate_dataset(Path(tmp) / "ds", frames=args.frames, seed=r, size=(w, h), profile=args.profile)
                write_fps.append(args.frames / (time.perf_counter() - t))
        result["sizes"][text] = {
            "render_fps_median": round(statistics.median(render_fps), 1), "render_fps_best": round(max(render_fps), 1),
            "write_fps_median": round(statistics.median(write_fps), 1), "write_fps_best": round(max(write_fps), 1),
            "labels_per_frame": round(n_obj / (args.frames * args.repeat), 2),
        }
    result["machine"] = {**machine_info("cpu"), "opencv": cv2.__version__, "threads": 1}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
