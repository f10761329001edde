"""Data-pipeline speed: KittiDataset samples per second per worker (one process, one core), full targets.

Every sample is what training gets: PNG read (cv2), flip with p = 0.5, labels plane fit or planes file,
targets for every head on the 1280 x 384 canvas (down ratio 4: 96 x 320 maps), padding and ImageNet
normalisation. The data is written first: synthetic KITTI-format frames at 1242 x 375 when
``monocd.data.synthetic`` is available, else the three real fixture frames repeated.

    .venv/bin/python benchmarks/data_speed.py [--frames 24] [--repeat 3] [--classes Car,Pedestrian,Cyclist]
        [--data synthetic|fixtures] [--loader-workers 0]

Prints one JSON object: samples/s of the single-process loop (median and best of the repeats; this is
"per worker"), a per-stage breakdown (ms per sample) from the same loop, optionally the rate through a
``DataLoader`` with ``--loader-workers`` processes and ``collate`` (batch 8), and the machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import torch
from machine import machine_info  # benchmarks/machine.py: the script folder is on sys.path

from monocd.data import dataset as ds_mod
from monocd.data import targets as tg_mod
from monocd.data.dataset import KittiDataset, collate
from monocd.data.kitti import write_split
from monocd.data.targets import TargetConfig

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "kitti"


def make_data(kind: str, frames: int, tmp: Path) -> tuple[Path, str]:
    if kind == "synthetic":
        try:
            from monocd.data.synthetic import generate_dataset
        except ImportError:
            kind = "fixtures"
        else:
            generate_dataset(tmp / "synth", frames=frames, seed=0, size=(1242, 375))
            return tmp / "synth", "synthetic 1242x375"
    root = tmp / "fixtures"
    shutil.copytree(FIXTURES / "training", root / "training")
    (root / "ImageSets").mkdir()
    ids = ["000000", "000001", "000002"]
    write_split(root / "ImageSets" / "trainval.txt", [ids[i % 3] for i in range(frames)])
    return root, "real KITTI fixtures (3 frames repeated)"


class Timed:
    """Wraps a function and accumulates its wall time (for the per-stage breakdown)."""

    def __init__(self, fn):
        self.fn, self.total = fn, 0.0

    def __call__(self, *a, **k):
        t = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.total += time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--classes", default="Car")
    ap.add_argument("--data", choices=("synthetic", "fixtures"), default="synthetic")
    ap.add_argument("--horizon-source", default="auto")
    ap.add_argument("--loader-workers", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    classes = tuple(c for c in args.classes.split(",") if c)
    with tempfile.TemporaryDirectory() as tmpdir:
        root, data_desc = make_data(args.data, args.frames, Path(tmpdir))
        ds = KittiDataset(root, "trainval", targets=TargetConfig(classes=classes), train=True, flip_prob=0.5, seed=0,
                          horizon_source=args.horizon_source)
        n = len(ds)
        for i in range(min(n, 3)):  # warm caches (imports, kernels)
            ds[i]
        stages = {"read_image": (ds_mod, "read_image"), "encode_targets": (ds, "encode"),
                  "normalize_and_pad": (ds_mod, "normalize_and_pad"), "horizon_heatmap": (tg_mod, "horizon_heatmap")}
        timers = {k: Timed(getattr(mod, name)) for k, (mod, name) in stages.items()}
        for k, (mod, name) in stages.items():
            setattr(mod, name, timers[k])
        rates, objects = [], 0
        try:
            for _ in range(args.repeat):
                t = time.perf_counter()
                for i in range(n):
                    objects += int(ds[i]["mask"].sum())
                rates.append(n / (time.perf_counter() - t))
        finally:
            for k, (mod, name) in stages.items():
                setattr(mod, name, timers[k].fn)
        total = n * args.repeat
        result = {
            "benchmark": "data_speed",
            "data": data_desc, "frames": n, "repeat": args.repeat, "classes": list(classes),
            "canvas": [1280, 384], "down_ratio": 4, "flip_prob": 0.5, "horizon_source": args.horizon_source,
            "objects_per_sample": round(objects / total, 2),
            "samples_per_s_per_worker": round(statistics.median(rates), 1),
            "samples_per_s_best": round(max(rates), 1),  # the least disturbed repeat on a shared machine
            "samples_per_s_repeats": [round(r, 1) for r in rates],
            "ms_per_sample": {k: round(v.total / total * 1000, 2) for k, v in timers.items()},
            "target_samples_per_s_per_core": 25,
        }
        result["ms_per_sample"]["total"] = round(1000 / result["samples_per_s_per_worker"], 2)
        if args.loader_workers > 0:
            loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=args.loader_workers,
                                                 collate_fn=collate, persistent_workers=True)
            next(iter(loader))
            t = time.perf_counter()
            count = sum(len(b["frame_id"]) for b in loader)
            result["loader"] = {"workers": args.loader_workers, "batch_size": 8,
                                "samples_per_s": round(count / (time.perf_counter() - t), 1)}
        result["machine"] = {**machine_info("cpu"), "opencv": cv2.__version__}
        print(json.dumps(result))


if __name__ == "__main__":
    main()
