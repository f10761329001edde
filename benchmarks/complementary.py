"""The complementary-depth effect end to end: the MonoFlex baseline vs MonoCD on the synthetic benchmark.

From nothing: generates the synthetic KITTI-format benchmark (fixed seed), trains the baseline
(``configs/bench/monoflex.yaml``) and MonoCD (``configs/bench/monocd.yaml``, ``paper`` profile) with the
same schedule, data and seeds, evaluates the last-epoch models, runs the paper's analyses and writes
``docs/complementary.md`` (tables + the command) and a JSON file with every number. Prints one JSON object.

    python benchmarks/complementary.py                      # CPU, the sizes of configs/bench (~90 min here)
    python benchmarks/complementary.py --device cuda --set data.synthetic_size=[1242,375] ...  # a GPU
    python benchmarks/complementary.py --smoke              # tiny sizes, a few steps (CI)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import machine_info  # noqa: E402  (benchmarks/machine.py)

from monocd.engine import analysis, build  # noqa: E402
from monocd.engine.config import load_config  # noqa: E402
from monocd.engine.trainer import train  # noqa: E402

MODELS = {"MonoFlex baseline": "configs/bench/monoflex.yaml", "MonoCD (paper)": "configs/bench/monocd.yaml"}
SMOKE = ["data.synthetic_frames=12", "data.synthetic_size=[256,96]", "data.canvas=[256,96]", "solver.epochs=1",
         "solver.batch_size=2", "model.head_conv=16", "decode.score_threshold=0.05", "eval.sampling=recall",
         "data.num_workers=0"]
AP_KEYS = [(m, s) for s in ("loose", "strict") for m in ("bbox", "bev", "3d")]
DIFFS = ("easy", "moderate", "hard")


def mean_std(values: list[float]) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if not len(a):
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def fmt(ms: tuple[float, float], digits: int = 2) -> str:
    m, s = ms
    return "-" if math.isnan(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def run(args: argparse.Namespace) -> dict:
    work = Path(args.work)
    overrides = [f"data.root={work / 'data'}", *(SMOKE if args.smoke else []), *args.overrides]
    device = torch.device(args.device)
    t0 = time.time()
    results: dict = {"models": {}, "machine": machine_info(args.device), "command": " ".join(["python", *sys.argv])}
    for name, path in MODELS.items():
        per_seed = []
        for seed in range(args.seeds):
            cfg = load_config(ROOT / path, [*overrides, f"seed={1000 + seed}"])
            t = time.time()
            res = train(cfg, work / f"{Path(path).stem}_seed{seed}", device=args.device, progress=not args.smoke,
                        log=print if not args.smoke else (lambda s: None), stop_at=args.stop_at)
            train_s = time.time() - t
            t = time.time()
            an = analysis.analyze(cfg, res.model, device, metric="Car/loose/bev/R40/moderate",
                                  ablations=cfg.model.complementary)
            per_seed.append({"seed": 1000 + seed, "train_seconds": train_s, "analysis_seconds": time.time() - t,
                             "iterations": res.iterations, "ap": an.ap, "depth": an.depth,
                             "by_distance": an.by_distance, "robustness": an.robustness,
                             "flip_fraction": an.flip_fraction, "flip_count": an.flip_count,
                             "ablations": an.ablations})
            print(json.dumps({"model": name, "seed": seed, "train_s": round(train_s), "depth": an.depth}),
                  flush=True)
        results["models"][name] = per_seed
    results["seconds"] = time.time() - t0
    results["dataset"] = {"frames": cfg.data.synthetic_frames, "size": list(cfg.data.synthetic_size),
                          "val_frames": len(build.build_dataset(cfg, split=cfg.data.val_split, train=False)),
                          "train_frames": len(build.build_dataset(cfg, split=cfg.data.train_split, train=True))}
    return results


# ---------------------------------------------------------------------------------------------------------
def report(results: dict) -> str:
    models = results["models"]
    L = ["# The complementary-depth effect on the synthetic benchmark", "",
         f"Command: `{results['command']}`  ", f"Machine: {results['machine']}  ",
         f"Wall time: {results['seconds'] / 60:.1f} min. Dataset: {results['dataset']}.", "",
         "All numbers are of the **last-epoch** models (no checkpoint selection), mean ± standard deviation over "
         f"{len(next(iter(models.values())))} seeds; AP is KITTI AP|R40 for Car in %, scored by `monocd.eval`.", "",
         "## AP|R40, Car (easy / moderate / hard)", "",
         "| model | " + " | ".join(f"{m} @{s}" for m, s in AP_KEYS) + " |", "|---" * (len(AP_KEYS) + 1) + "|"]
    for name, runs in models.items():
        cells = []
        for m, s in AP_KEYS:
            cells.append(" / ".join(fmt(mean_std([r["ap"]["Car"][s][m]["R40"][d] for r in runs]), 1) for d in DIFFS))
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    L += ["", "## Depth at the ground-truth centres", "",
          "MAE in metres; ESOP in % of objects whose error has the opposite sign to the direct depth's; CS = ESOP / "
          "MAE of the centre complementary (baseline: keypoint) branch; y_glo MAE in metres.", ""]
    keys = ["combined_mae", "direct_mae", "key_center_mae", "key_02_mae", "key_13_mae", "comp_center_mae",
            "comp_02_mae", "comp_13_mae", "esop_key_center", "esop_key_02", "esop_key_13", "esop_comp_center",
            "esop_comp_02", "esop_comp_13", "cs", "y_glo_mae"]
    L += ["| quantity | " + " | ".join(models) + " |", "|---" * (len(models) + 1) + "|"]
    for k in keys:
        L.append(f"| {k} | " + " | ".join(fmt(mean_std([r["depth"].get(k, math.nan) for r in runs]), 3)
                                         for runs in models.values()) + " |")
    L += ["", "## Combined-depth MAE by distance (m)", "", "| model | 0-20 | 20-40 | 40+ | all |", "|---|---|---|---|---|"]
    for name, runs in models.items():
        row = [fmt(mean_std([r["by_distance"]["combined"][b]["mae"] for r in runs])) for b in ("0-20", "20-40", "40+",
                                                                                                  "overall")]
        L.append(f"| {name} | " + " | ".join(row) + " |")
    mono = next((runs for name, runs in models.items() if "MonoCD" in name), None)
    base = next((runs for name, runs in models.items() if "baseline" in name), None)
    if mono and mono[0]["robustness"]:
        bins = [b for b in mono[0]["robustness"] if b != "overall"]
        L += ["", "## Robustness: MonoCD combined-depth MAE by y_glo error (m)", "",
              "| | " + " | ".join(bins) + " | overall |", "|---" * (len(bins) + 2) + "|",
              "| share (%) | " + " | ".join(fmt(mean_std([r["robustness"][b]["share"] for r in mono]), 1) for b in bins)
              + " | 100 |",
              "| MonoCD MAE | " + " | ".join(fmt(mean_std([r["robustness"][b]["depth_mae"] for r in mono])) for b in bins)
              + f" | {fmt(mean_std([r['robustness']['overall']['depth_mae'] for r in mono]))} |"]
    if mono and mono[0]["ablations"]:
        L += ["", "## Decode-time ablations on the trained MonoCD (paper Tables 3 and 4)", "",
              "| setting | BEV AP@0.5 mod. | 3D AP@0.7 mod. | y MAE (m) | z_comp MAE (m) | ESOP (%) | CS |",
              "|---|---|---|---|---|---|---|"]
        for setting in mono[0]["ablations"]:
            rs = [r["ablations"][setting] for r in mono]
            L.append(f"| {setting} | {fmt(mean_std([x['ap']['Car']['loose']['bev']['R40']['moderate'] for x in rs]), 1)} | "
                     f"{fmt(mean_std([x['ap']['Car']['strict']['3d']['R40']['moderate'] for x in rs]), 1)} | "
                     f"{fmt(mean_std([x['depth'].get('y_glo_mae', math.nan) for x in rs]), 3)} | "
                     f"{fmt(mean_std([x['depth'].get('comp_center_mae', math.nan) for x in rs]), 3)} | "
                     f"{fmt(mean_std([x['depth'].get('esop_comp_center', math.nan) for x in rs]), 1)} | "
                     f"{fmt(mean_std([x['depth'].get('cs', math.nan) for x in rs]), 2)} |")
    if base:
        fr = list(base[0]["flip_fraction"]["direct"])
        L += ["", "## Flip experiment on the baseline's predictions (BEV AP@0.5 moderate)", "",
              "| flipped | " + " | ".join(f"{float(f) * 100:.0f}%" for f in fr) + " |", "|---" * (len(fr) + 1) + "|"]
        for branch in base[0]["flip_fraction"]:
            L.append(f"| {branch} | " + " | ".join(fmt(mean_std([r["flip_fraction"][branch][f] for r in base]), 1)
                                                 for f in fr) + " |")
        ks = list(base[0]["flip_count"])
        L += ["", "| flipped branches (50% of objects) | " + " | ".join(str(k) for k in ks) + " |",
              "|---" * (len(ks) + 1) + "|",
              "| BEV AP@0.5 mod. | " + " | ".join(fmt(mean_std([r["flip_count"][k] for r in base]), 1) for k in ks) + " |",
              "", "![flip experiment](complementary_flip.png)"]
    L += ["", "## Reading", "", "READING_PLACEHOLDER", ""]
    return "\n".join(L)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next((runs for name, runs in results["models"].items() if "baseline" in name), None)
    if not base:
        return
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for branch in base[0]["flip_fraction"]:
        fr = list(base[0]["flip_fraction"][branch])
        m = [mean_std([r["flip_fraction"][branch][f] for r in base])[0] for f in fr]
        ax[0].plot([float(f) * 100 for f in fr], m, marker="o", label=branch)
    ax[0].set_xlabel("flipped objects (%)")
    ax[0].set_ylabel("BEV AP@0.5 moderate")
    ax[0].legend(fontsize=8)
    ax[0].grid(alpha=0.3)
    ks = list(base[0]["flip_count"])
    ax[1].bar(ks, [mean_std([r["flip_count"][k] for r in base])[0] for k in ks], color="tab:orange")
    ax[1].set_xlabel("flipped branches (50% of objects)")
    ax[1].grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--work", default="runs/bench", help="folder for data and runs")
    p.add_argument("--out", default="docs/complementary.md", help="the Markdown report")
    p.add_argument("--json", default=None, help="every number as JSON (default: next to --out)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and a few steps (CI)")
    p.add_argument("--stop-at", type=int, default=None, help="stop each training after N iterations")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--from-json", default=None, help="only rewrite the report from a saved results JSON")
    args = p.parse_args(argv)
    results = json.loads(Path(args.from_json).read_text()) if args.from_json else run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot(results, out.with_name("complementary_flip.png"))
    text = report(results)
    reading = out.with_suffix(".reading.md")
    if reading.is_file():  # the human-written interpretation, kept across reruns
        text = text.replace("READING_PLACEHOLDER", reading.read_text().strip())
    out.write_text(text)
    js = Path(args.json) if args.json else out.with_suffix(".json")
    if not args.from_json:
        js.write_text(json.dumps(results, indent=1, default=float))
    summary = {"seconds": results["seconds"], "report": str(out), "machine": results["machine"],
               "combined_depth_mae": {n: mean_std([r["depth"].get("combined_mae", math.nan) for r in runs])[0]
                                      for n, runs in results["models"].items()}}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
