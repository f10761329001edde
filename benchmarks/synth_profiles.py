"""What the synthetic scene profiles produce: the labelled cars' depth histogram and drop below the camera, the
road planes' pitch / roll, and how often the sky shows just above the horizon. Also the three real KITTI
fixture planes' pitch / roll for comparison.

    .venv/bin/python benchmarks/synth_profiles.py [--frames 300] [--size 416x128] [--seed 2024]

Car-only scenes of at most 10 cars (the benchmark's and the demo's setting); the cars counted are those the
benchmark's training filter keeps (2D box at least 25 px tall scaled to the image height, depth <= 65 m).
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine import machine_info  # noqa: E402  (benchmarks/machine.py)

from monocd.data.kitti import read_plane  # noqa: E402
from monocd.data.synthetic import KITTI_IMAGE_SIZE, PROFILES, frame_rng, render_frame  # noqa: E402
from monocd.geometry import plane_pitch_roll  # noqa: E402

DEPTH_EDGES = (0, 10, 20, 30, 40, 50, 65)
FIXTURE_PLANES = ROOT / "tests" / "fixtures" / "kitti" / "training" / "planes"


def _deg(planes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pitch, roll = plane_pitch_roll(torch.as_tensor(planes))
    return np.degrees(pitch.numpy()), np.degrees(roll.numpy())


def profile_stats(profile: str, frames: int, size: tuple[int, int], seed: int) -> dict:
    W, H = size
    min_h = 25.0 * H / KITTI_IMAGE_SIZE[1]
    z, drop, planes, sky = [], [], [], []
    for i in range(frames):
        f = render_frame(frame_rng(seed, i), size, classes=("Car",), max_objects=10, profile=profile)
        planes.append(f.plane)
        k, b = f.horizon
        u = np.arange(W)
        v = np.floor(k * u + b).astype(int) - 2
        ok = (v >= 0) & (v < H)
        if ok.any():
            sky.append(float(f.sky[v[ok], u[ok]].mean()))
        for o in f.objects:
            if o.type == "Car" and o.box2d[3] - o.box2d[1] >= min_h and o.location[2] <= 65.0:
                z.append(o.location[2])
                drop.append(o.location[1] - o.dims[0] / 2)
    z, drop = np.array(z), np.array(drop)
    pitch, roll = _deg(np.stack(planes))
    hist = np.histogram(z, DEPTH_EDGES)[0] / max(len(z), 1) * 100
    return {
        "cars": len(z),
        "depth_pct_by_bin": {f"{a}-{b}": round(float(p), 1) for a, b, p in zip(DEPTH_EDGES[:-1], DEPTH_EDGES[1:], hist)},
        "depth_median_m": round(float(np.median(z)), 1),
        "drop_below_0_pct": round(100 * float((drop < 0).mean()), 1),
        "drop_below_0.3_pct": round(100 * float((drop < 0.3).mean()), 1),
        "pitch_deg": {"sd": round(float(pitch.std()), 3), "max_abs": round(float(np.abs(pitch).max()), 3)},
        "roll_deg": {"sd": round(float(roll.std()), 3), "max_abs": round(float(np.abs(roll).max()), 3)},
        "sky_above_horizon_pct": round(100 * float(np.mean(sky)), 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="416x128")
    ap.add_argument("--seed", type=int, default=2024)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    fixtures = np.stack([read_plane(p) for p in sorted(FIXTURE_PLANES.glob("*.txt"))])
    pitch, roll = _deg(fixtures)
    rms = {"pitch": float(np.sqrt((pitch ** 2).mean())), "roll": float(np.sqrt((roll ** 2).mean()))}
    # 95 % interval of a normal sd (mean known, 0) from n values: rms * sqrt(n / chi2_{n; 0.975 / 0.025}); n = 3
    chi2_3 = (9.348, 0.2158)
    n = len(fixtures)
    out = {"benchmark": "synth_profiles", "frames": args.frames, "size": list(size), "seed": args.seed,
           "fixture_planes": {"pitch_deg": [round(float(v), 3) for v in pitch], "roll_deg": [round(float(v), 3) for v in roll],
                              "rms_deg": {k: round(v, 3) for k, v in rms.items()},
                              "sd_95_interval_deg": {k: [round(v * math.sqrt(n / c), 2) for c in chi2_3]
                                                     for k, v in rms.items()} if n == 3 else None},
           "profiles": {p: profile_stats(p, args.frames, size, args.seed) for p in PROFILES},
           "machine": machine_info("cpu")}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
