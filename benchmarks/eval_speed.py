"""Speed of the KITTI evaluator on a KITTI-val-sized synthetic set (3769 frames, 3 classes, 4 metrics).

The ground truth follows KITTI val statistics roughly (per frame about 3.8 Car, 0.35 Van, 0.6 Pedestrian,
0.25 Cyclist, 0.1 Person_sitting, a few Truck / Misc / Tram and about 3 DontCare regions; objects placed on
the road 4-70 m ahead, non-overlapping, projected through a KITTI P2 for the 2D boxes, truncation from
the part of the projected box outside the image, occlusion 0/1/2). Detections perturb the ground truth
(depth-proportional location noise, size, yaw with occasional flips, 2D box jitter, 10-30 % missed, about
4 false positives per frame, scores correlated with the error). Seeded, so every run scores the same set.

    .venv/bin/python benchmarks/eval_speed.py [--frames 3769] [--repeat 3] [--process-repeat 3] [--seed 0]
                                              [--files DIR] [--baseline-root OTHER_CHECKOUT]

Prints one JSON object: the in-process scoring time of each repeat (``evaluate`` on the in-memory set,
generation not counted), the median, a few AP values as a sanity check, and the machine. The set is also
written as KITTI label / result files (under ``--files DIR``, else a temporary folder removed at the end)
and timed twice more: ``evaluate_folders`` in this process (reading the 2 x 3769 files included), and the
whole command ``monocd eval --gt-dir DIR/label_2 --pred-dir DIR/pred`` as a fresh process (interpreter
start, imports, the label check, reading, scoring, printing), wall and CPU time of each repeat. The ratio
``process_over_scoring`` (median process wall time / median in-process scoring time) is what issue #23
asks to bring to 2 or below; ``startup_s`` is the part that is only the interpreter and the imports.
``--baseline-root`` times the same command from another checkout (``PYTHONPATH`` set to it) on the same files.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from machine import machine_info  # benchmarks/machine.py: the script folder is on sys.path

from monocd.data.kitti import LabelArrays
from monocd.eval.kitti import evaluate, evaluate_folders

P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
               [0.0, 0.0, 1.0, 0.002745884]])
IMAGE_W, IMAGE_H = 1242.0, 375.0
# type: (mean objects per frame, mean h, w, l)
CLASS_STATS = {
    "Car": (3.8, 1.53, 1.63, 3.88), "Van": (0.35, 2.21, 1.90, 5.08), "Truck": (0.12, 3.25, 2.59, 10.1),
    "Pedestrian": (0.6, 1.76, 0.66, 0.84), "Person_sitting": (0.1, 1.27, 0.54, 0.80),
    "Cyclist": (0.25, 1.74, 0.60, 1.76), "Tram": (0.05, 3.53, 2.54, 16.1), "Misc": (0.12, 1.91, 1.51, 3.58),
}
DETECTED = {"Car": "Car", "Van": "Car", "Pedestrian": "Pedestrian", "Person_sitting": "Pedestrian",
            "Cyclist": "Cyclist"}


def _boxes2d(loc: np.ndarray, dims: np.ndarray, ry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unclipped projected 2D boxes [N, 4] and truncation [N] of 3D boxes (bottom centre, h w l, ry)."""
    h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) / 2
    sz = np.array([1, -1, -1, 1, 1, -1, -1, 1]) / 2
    sy = np.array([0, 0, 0, 0, -1, -1, -1, -1])
    dx, dy, dz = l * sx, h * sy, w * sz  # [N, 8]
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    pts = np.stack((c * dx + s * dz + loc[:, 0:1], dy + loc[:, 1:2], -s * dx + c * dz + loc[:, 2:3],
                    np.ones_like(dx)), axis=-1)  # [N, 8, 4]
    uvw = pts @ P2.T
    uv = uvw[..., :2] / np.maximum(uvw[..., 2:3], 0.1)
    box = np.concatenate((uv.min(1), uv.max(1)), axis=1)
    clipped = np.clip(box, [0, 0, 0, 0], [IMAGE_W - 1, IMAGE_H - 1, IMAGE_W - 1, IMAGE_H - 1])
    area = np.prod(box[:, 2:] - box[:, :2], axis=1)
    area_c = np.prod(np.maximum(clipped[:, 2:] - clipped[:, :2], 0), axis=1)
    return box, 1 - area_c / np.maximum(area, 1e-9)


def _arrays(types, trunc, occ, alpha, box, dims, loc, ry, score) -> LabelArrays:
    return LabelArrays(types=list(types), truncated=np.asarray(trunc, float),
                       occluded=np.asarray(occ, np.int64), alpha=np.asarray(alpha, float),
                       box2d=np.asarray(box, float).reshape(-1, 4),
                       dims=np.asarray(dims, float).reshape(-1, 3),
                       location=np.asarray(loc, float).reshape(-1, 3), ry=np.asarray(ry, float),
                       score=np.asarray(score, float))


def make_frame(rng: np.random.Generator) -> tuple[LabelArrays, LabelArrays]:
    """One ground-truth frame and its perturbed detections."""
    types, dims, locs = [], [], []
    for name, (mean, h, w, l) in CLASS_STATS.items():
        for _ in range(rng.poisson(mean)):
            for _try in range(10):  # rejection: objects do not overlap on the ground
                z = rng.uniform(4, 70)
                x = z * np.tan(rng.uniform(-0.7, 0.7))
                if all(np.hypot(x - p[0], z - p[2]) > 2.5 for p in locs):
                    break
            size = np.array([h, w, l]) * rng.normal(1, 0.07, 3)
            types.append(name)
            dims.append(size)
            locs.append(np.array([x, 1.65 + 0.03 * z * rng.normal(0, 0.1) + rng.normal(0, 0.05), z]))
    n = len(types)
    dims_a, loc_a = np.array(dims).reshape(n, 3), np.array(locs).reshape(n, 3)
    ry = rng.uniform(-np.pi, np.pi, n)
    box, trunc = _boxes2d(loc_a, dims_a, ry)
    inside = (trunc < 0.9) & (box[:, 2] > 0) & (box[:, 0] < IMAGE_W)
    types = [t for t, k in zip(types, inside) if k]
    dims_a, loc_a, ry, box, trunc = dims_a[inside], loc_a[inside], ry[inside], box[inside], trunc[inside]
    n = len(types)
    box = np.clip(box, 0, [IMAGE_W - 1, IMAGE_H - 1, IMAGE_W - 1, IMAGE_H - 1])
    occ = rng.choice(3, n, p=[0.55, 0.3, 0.15])
    alpha = ry - np.arctan2(loc_a[:, 0], loc_a[:, 2])
    alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
    # DontCare regions: 2D boxes, no 3D extent
    n_dc = rng.poisson(2.9)
    x1 = rng.uniform(0, IMAGE_W - 60, n_dc)
    y1 = rng.uniform(150, 200, n_dc)
    dc_box = np.stack((x1, y1, x1 + rng.uniform(8, 60, n_dc), y1 + rng.uniform(6, 25, n_dc)), axis=1)
    gt = _arrays(types + ["DontCare"] * n_dc, np.r_[np.round(trunc, 2), -np.ones(n_dc)],
                 np.r_[occ, -np.ones(n_dc)], np.r_[alpha, -10 * np.ones(n_dc)], np.r_[box, dc_box],
                 np.r_[dims_a, -np.ones((n_dc, 3))], np.r_[loc_a, -1000 * np.ones((n_dc, 3))],
                 np.r_[ry, -10 * np.ones(n_dc)], np.ones(n + n_dc))

    # detections: perturbed ground truth
    det_t, det_dims, det_loc, det_ry, det_box, det_score = [], [], [], [], [], []
    for i, t in enumerate(types):
        if t not in DETECTED or rng.uniform() < 0.1 + 0.1 * occ[i] + 0.1 * (loc_a[i, 2] > 45):
            continue
        z = loc_a[i, 2]
        err = rng.normal(0, 0.02 * z + 0.05)
        loc = loc_a[i] + np.array([rng.normal(0, 0.1), rng.normal(0, 0.05), err])
        yaw = ry[i] + rng.normal(0, 0.15) + (np.pi if rng.uniform() < 0.05 else 0.0)
        det_t.append(DETECTED[t])
        det_dims.append(dims_a[i] * rng.normal(1, 0.05, 3))
        det_loc.append(loc)
        det_ry.append(yaw)
        det_box.append(box[i] + rng.normal(0, 3, 4))
        det_score.append(np.clip(0.9 - 0.02 * abs(err) * 5 - 0.1 * occ[i] + rng.normal(0, 0.08), 0.05, 1))
    for _ in range(rng.poisson(4)):  # false positives
        t = rng.choice(["Car", "Car", "Car", "Pedestrian", "Cyclist"])
        _, h, w, l = CLASS_STATS[t]
        z = rng.uniform(5, 60)
        loc = np.array([z * np.tan(rng.uniform(-0.6, 0.6)), 1.65, z])
        b, _ = _boxes2d(loc[None], np.array([[h, w, l]]), np.array([rng.uniform(-3, 3)]))
        det_t.append(t)
        det_dims.append(np.array([h, w, l]))
        det_loc.append(loc)
        det_ry.append(rng.uniform(-np.pi, np.pi))
        det_box.append(np.clip(b[0], 0, [IMAGE_W - 1, IMAGE_H - 1, IMAGE_W - 1, IMAGE_H - 1]))
        det_score.append(rng.uniform(0.05, 0.6))
    m = len(det_t)
    dl = np.array(det_loc).reshape(m, 3)
    dry = np.array(det_ry)
    dalpha = dry - np.arctan2(dl[:, 0], dl[:, 2]) if m else np.zeros(0)
    det = _arrays(det_t, np.zeros(m), np.zeros(m), dalpha, np.array(det_box).reshape(m, 4),
                  np.array(det_dims).reshape(m, 3), dl, dry, np.array(det_score))
    return gt, det


def make_set(n_frames: int, seed: int) -> tuple[dict[str, LabelArrays], dict[str, LabelArrays]]:
    rng = np.random.default_rng(seed)
    gt, dt = {}, {}
    for i in range(n_frames):
        gt[f"{i:06d}"], dt[f"{i:06d}"] = make_frame(rng)
    return gt, dt


def write_folder(folder, frames: dict[str, LabelArrays], with_score: bool) -> None:
    """Write frames as KITTI label (or, with the score, result) files."""
    os.makedirs(folder, exist_ok=True)
    for fid, a in frames.items():
        lines = []
        for i, t in enumerate(a.types):
            v = [a.truncated[i], a.alpha[i], *a.box2d[i], *a.dims[i], *a.location[i], a.ry[i]]
            line = f"{t} {v[0]:.2f} {int(a.occluded[i])} " + " ".join(f"{x:.2f}" for x in v[1:])
            lines.append(line + (f" {a.score[i]:.4f}" if with_score else ""))
        with open(os.path.join(folder, f"{fid}.txt"), "w") as f:
            f.write("".join(ln + "\n" for ln in lines))


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def time_process(argv: list[str], repeat: int, pycache: str, root: str = REPO) -> dict:
    """Wall and CPU time (user + system of the child) of ``argv`` run ``repeat`` times as a fresh process,
    in ``root`` with ``PYTHONPATH=root`` (``python -m monocd.cli`` then runs that checkout's code), after one
    untimed run.

    Bytecode is cached as in any normal use, under ``pycache`` (``PYTHONPYCACHEPREFIX``, so that no checkout
    gets ``__pycache__`` folders): an environment with ``PYTHONDONTWRITEBYTECODE`` would otherwise make every
    run compile monocd's modules again.
    """
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONPATH=root, PYTHONPYCACHEPREFIX=pycache)
    subprocess.run(argv, capture_output=True, check=False, env=env, cwd=root)
    walls, cpus, outputs = [], [], []
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = subprocess.run(argv, capture_output=True, text=True, check=False, env=env, cwd=root)
        walls.append(time.perf_counter() - t)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
        if out.returncode != 0:
            raise SystemExit(f"{' '.join(argv)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
        outputs.append(out.stdout)
    return {"seconds": [round(w, 3) for w in walls], "median_s": round(statistics.median(walls), 3),
            "cpu_s": [round(c, 3) for c in cpus], "median_cpu_s": round(statistics.median(cpus), 3),
            "stdout": outputs[-1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3769)
    parser.add_argument("--repeat", type=int, default=3, help="in-process scoring repeats")
    parser.add_argument("--process-repeat", type=int, default=3, help="whole-process runs of monocd eval")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--files", default=None, help="write the KITTI files here (default: a temporary folder)")
    parser.add_argument("--baseline-root", default=None, metavar="DIR",
                        help="also time the same command from another checkout of monocd (e.g. the main branch "
                             "before a change), right after this one's runs")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    gt, dt = make_set(args.frames, args.seed)
    gen_s = time.perf_counter() - t0
    times, cpu, result = [], [], None
    for _ in range(args.repeat):
        t, c = time.perf_counter(), time.process_time()
        result = evaluate(gt, dt)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    folder = args.files or tempfile.mkdtemp(prefix="monocd_eval_speed_")
    try:
        gt_dir, pred_dir = os.path.join(folder, "label_2"), os.path.join(folder, "pred")
        write_folder(gt_dir, gt, with_score=False)
        write_folder(pred_dir, dt, with_score=True)
        t = time.perf_counter()
        res_f = evaluate_folders(gt_dir, pred_dir)
        car = res_f.ap["Car"]["strict"]["3d"]["R40"]
        files = {"total_s": round(time.perf_counter() - t, 3), "scoring_s": round(res_f.seconds, 3),
                 "car_3d_R40_strict": {k: round(v, 3) for k, v in car.items()}}
        command = [sys.executable, "-m", "monocd.cli", "eval", "--gt-dir", gt_dir, "--pred-dir", pred_dir]
        pycache = os.path.join(folder, "pycache")
        proc = time_process(command, args.process_repeat, pycache)
        baseline = None
        if args.baseline_root:
            baseline = time_process(command, args.process_repeat, pycache, root=os.path.abspath(args.baseline_root))
            baseline["reported"] = [ln for ln in baseline.pop("stdout").splitlines() if ln.startswith("scored ")]
            baseline["root"] = args.baseline_root
        reported = [ln for ln in proc.pop("stdout").splitlines() if ln.startswith("scored ")]
        startup = time_process([sys.executable, "-c", "import monocd.cli; monocd.cli.build_parser()"],
                               args.process_repeat, pycache)
        proc.update(command="monocd eval --gt-dir DIR/label_2 --pred-dir DIR/pred", reported=reported[-1:],
                    bytecode="cached (PYTHONPYCACHEPREFIX), one untimed run first",
                    startup_s=startup["median_s"], startup_cpu_s=startup["median_cpu_s"])
    finally:
        if args.files is None:
            shutil.rmtree(folder, ignore_errors=True)
    n_gt = sum(len(a) for a in gt.values())
    n_dt = sum(len(a) for a in dt.values())
    median_s = statistics.median(times)
    print(json.dumps({
        "benchmark": "eval_speed", "frames": args.frames, "gt_objects": n_gt, "detections": n_dt,
        "label_lines": n_gt + n_dt, "classes": 3, "metrics": 4, "settings": 2, "recall_points": ["R40", "R11"],
        "seconds": [round(t, 3) for t in times], "median_s": round(median_s, 3),
        "cpu_s": [round(c, 3) for c in cpu], "median_cpu_s": round(statistics.median(cpu), 3),
        "generate_s": round(gen_s, 2), "from_files": files, "process": proc, "baseline_process": baseline,
        "process_over_scoring": round(proc["median_s"] / median_s, 2),
        "process_over_scoring_cpu": round(proc["median_cpu_s"] / statistics.median(cpu), 2),
        "goal_process_over_scoring": 2.0,
        "car_3d_R40_strict": {k: round(v, 3) for k, v in result.ap["Car"]["strict"]["3d"]["R40"].items()},
        "car_bbox_R40_strict": {k: round(v, 3) for k, v in result.ap["Car"]["strict"]["bbox"]["R40"].items()},
        "pedestrian_3d_R40_strict": {k: round(v, 3) for k, v in
                                     result.ap["Pedestrian"]["strict"]["3d"]["R40"].items()},
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # other jobs on the cores
        "machine": machine_info("cpu"),
    }))


if __name__ == "__main__":
    main()
