"""The complementary-depth effect end to end: the MonoFlex baseline vs MonoCD on the synthetic benchmark.

From nothing: generates the synthetic KITTI-format benchmark (fixed seed), trains the baseline
(``configs/bench/monoflex.yaml``) and MonoCD (``configs/bench/monocd.yaml``, ``paper`` profile) with the
same schedule, data and seeds, evaluates the last-epoch models, runs the paper's analyses and writes
``docs/complementary.md`` (tables + the command) and a JSON file with every number. Prints one JSON object.

    python benchmarks/complementary.py                      # CPU, the sizes of configs/bench (~100 min here)
    python benchmarks/complementary.py --device cuda --set data.synthetic_size=[1242,375] ...  # a GPU
    python benchmarks/complementary.py --smoke              # tiny sizes, a few steps (CI)
    python benchmarks/complementary.py --diagnose           # only (re)do the targeted checks of a finished run

Besides the paper's tables, each trained model gets the targeted checks of :func:`diagnose`: where its depth
errors come from, and the same val scenes with KITTI-like road tilt.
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
from monocd.engine.config import load_config, replace  # noqa: E402
from monocd.engine.trainer import train  # noqa: E402

#: The targeted check of the reading: the same val scenes with KITTI-like road tilt (the fixtures' real planes
#: have |pitch| <= 1.5 deg, |roll| <= 0.7 deg; the benchmark's default is +-3, +-2 deg).
KITTI_LIKE_TILT = (1.0, 0.5)
#: name -> (config, extra overrides, run folder stem)
MODELS = {"MonoFlex baseline": ("configs/bench/monoflex.yaml", [], "monoflex"),
          "MonoCD (paper)": ("configs/bench/monocd.yaml", [], "monocd")}
#: ``--ablation``: MonoCD whose complementary depths train only their sigmas (no gradient to keypoints / H)
ABLATION = {"MonoCD, z_comp loss to sigmas only": ("configs/bench/monocd.yaml", ["model.comp_gradient=false"],
                                                    "monocd_nograd")}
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
    command = " ".join(["python", *sys.argv])
    if args.ablation:  # added to a finished run's results
        results = json.loads(results_json(args).read_text())
        results["ablation_command"] = command
    else:
        results = {"models": {}, "machine": machine_info(args.device), "command": command}
    for name, (path, extra, stem) in (ABLATION if args.ablation else MODELS).items():
        per_seed = []
        for seed in range(args.seeds):
            cfg = load_config(ROOT / path, [*overrides, *extra, f"seed={1000 + seed}"])
            t = time.time()
            res = train(cfg, work / f"{stem}_seed{seed}", device=args.device, progress=not args.smoke,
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
            per_seed[-1]["diagnostics"] = diagnose(cfg, res.model, device, work)
            print(json.dumps({"model": name, "seed": seed, "train_s": round(train_s), "depth": an.depth}),
                  flush=True)
        results["models"][name] = per_seed
    if args.ablation:
        results["ablation_seconds"] = time.time() - t0
        return results
    results["centre_drops"] = centre_drops(cfg, work)
    results["seconds"] = time.time() - t0
    results["dataset"] = {"frames": cfg.data.synthetic_frames, "size": list(cfg.data.synthetic_size),
                          "val_frames": len(build.build_dataset(cfg, split=cfg.data.val_split, train=False)),
                          "train_frames": len(build.build_dataset(cfg, split=cfg.data.train_split, train=True))}
    return results


def diagnose(cfg, model: torch.nn.Module, device: torch.device, work: Path) -> dict:
    """The targeted checks of the reading: the depth-error attribution on the val split
    (:func:`monocd.engine.analysis.depth_error_sources`), and AP / depth metrics on the same val scenes
    re-rendered with KITTI-like road tilt (:data:`KITTI_LIKE_TILT`, generated once under ``work``)."""
    from monocd.data.kitti import objects_to_arrays
    from monocd.engine import inference
    from monocd.eval.kitti import evaluate

    val = build.build_dataset(cfg, split=cfg.data.val_split, train=False)
    out = {"error_sources": analysis.depth_error_sources(cfg, model, device, val)}
    tilt_cfg = kitti_tilt_config(cfg, work)
    tilt_val = build.build_dataset(tilt_cfg, split=cfg.data.val_split, train=False)
    preds = inference.predict_split(tilt_cfg, model, device, tilt_val)
    gt = inference.read_ground_truth(tilt_val)
    ap = evaluate(gt, {f: objects_to_arrays(o) for f, o in preds.detections.items()}, ["Car"],
                  sampling=cfg.eval.sampling).to_json_dict()
    out["kitti_tilt"] = {"tilt_deg": list(KITTI_LIKE_TILT), "ap": ap, "depth": inference.depth_metrics(preds.records)}
    return out


def kitti_tilt_config(cfg, work: Path):
    """``cfg`` with its synthetic data re-rendered under ``work`` with :data:`KITTI_LIKE_TILT`."""
    return replace(cfg, data={"root": str(work / "data_kitti_tilt"), "synthetic_tilt_deg": KITTI_LIKE_TILT})


def centre_drops(cfg, work: Path) -> dict:
    """How many val cars have their box centre less than 0.3 m below the camera (``y - H/2``, Eq. 14's
    numerator), from the labels of the default val set and of its KITTI-like-tilt rendering."""
    from monocd.engine import inference
    from monocd.geometry import box_center

    out = {}
    for name, c in (("default", cfg), ("kitti_tilt", kitti_tilt_config(cfg, work))):
        gt = inference.read_ground_truth(build.build_dataset(c, split=cfg.data.val_split, train=False))
        drop = np.concatenate([box_center(torch.as_tensor(a.location), torch.as_tensor(a.dims))[:, 1].numpy()
                               [np.array([t == "Car" for t in a.types], bool)] for a in gt.values()])  # [cars]
        out[name] = {"cars": int(len(drop)), "share_below_0.3_m": float((drop < 0.3).mean() * 100),
                     "median_m": float(np.median(drop))}
    return out


def diagnose_checkpoint(cfg, ckpt: Path, work: Path, device: str = "cpu") -> dict:
    """:func:`diagnose` of a saved checkpoint, cached next to it (``diagnostics.json``, redone when older)."""
    from monocd.engine.checkpoint import load_checkpoint, model_state_from

    cache = ckpt.parent / "diagnostics.json"
    if cache.is_file() and cache.stat().st_mtime >= ckpt.stat().st_mtime:
        return json.loads(cache.read_text())
    model = build.build_model(cfg)
    model.load_state_dict(model_state_from(load_checkpoint(ckpt), ckpt))
    out = diagnose(cfg, model.to(device), torch.device(device), work)
    cache.write_text(json.dumps(out, default=float))
    return out


def results_json(args: argparse.Namespace) -> Path:
    return Path(args.json) if args.json else Path(args.out).with_suffix(".json")


def diagnose_saved(args: argparse.Namespace) -> dict:
    """``--diagnose``: add :func:`diagnose` to a finished run's JSON, from its saved last-epoch checkpoints."""
    results = json.loads(results_json(args).read_text())
    work = Path(args.work)
    overrides = [f"data.root={work / 'data'}", *(SMOKE if args.smoke else []), *args.overrides]
    for name, (path, extra, stem) in {**MODELS, **ABLATION}.items():
        for k, run_ in enumerate(results["models"].get(name, [])):
            cfg = load_config(ROOT / path, [*overrides, *extra, f"seed={run_['seed']}"])
            ckpt = work / f"{stem}_seed{k}" / "last.pth"
            run_["diagnostics"] = diagnose_checkpoint(cfg, ckpt, work, args.device)
            print(json.dumps({"diagnosed": str(ckpt)}), flush=True)
    results["centre_drops"] = centre_drops(cfg, work)
    return results


# ---------------------------------------------------------------------------------------------------------
def seeds_text(models: dict) -> str:
    counts = {name: len(runs) for name, runs in models.items()}
    if len(set(counts.values())) == 1:
        return f"{next(iter(counts.values()))} seeds"
    return "the seeds (" + ", ".join(f"{name}: {n}" for name, n in counts.items()) + "; one seed shows ± 0.0)"


def report(results: dict) -> str:
    models = results["models"]
    L = ["# The complementary-depth effect on the synthetic benchmark", "",
         f"Command: `{results['command']}`  ",
         *([f"Ablation added with: `{results['ablation_command']}` "
            f"({results['ablation_seconds'] / 60:.1f} min)  "] if "ablation_command" in results else []),
         f"Machine: {results['machine']}  ",
         f"Wall time: {results['seconds'] / 60:.1f} min. Dataset: {results['dataset']}.", "",
         "All numbers are of the **last-epoch** models (no checkpoint selection), mean ± standard deviation over "
         f"{seeds_text(models)}; AP is KITTI AP|R40 for Car in %, scored by `monocd.eval`.", "",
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
    L += diagnostics_report(models, results.get("centre_drops"))
    L += ["", "## Reading", "", "READING_PLACEHOLDER", ""]
    return "\n".join(L)


def diagnostics_report(models: dict, drops: dict | None = None) -> list[str]:
    """The sections of :func:`diagnose` (empty when the run has none)."""
    if not all(r.get("diagnostics") for runs in models.values() for r in runs):
        return []
    es = {name: [r["diagnostics"]["error_sources"] for r in runs] for name, runs in models.items()}
    first = next(iter(es.values()))[0]
    L = ["", "## Where the keypoint and complementary depth errors come from", "",
         "At the ground-truth centres of the val objects, the centre keypoint depth (Eq. 13) and the centre "
         "complementary depth (Eq. 14) are recomputed with some of their inputs (keypoint rows, 3D height H, "
         "ground height y) replaced by the ground truth (`monocd.engine.analysis.depth_error_sources`). MAE in m; "
         "the baseline has no y of its own, so its Eq. 14 column exists only with the true y. \"all true\" is "
         "a check of the geometry path (must be ~0).", "",
         "| inputs | " + " | ".join(f"{n}: {b}" for n in models for b in ("Eq. 13", "Eq. 14")) + " |",
         "|---" * (2 * len(models) + 1) + "|"]
    for source in first["depth"]:
        cells = [fmt(mean_std([e["depth"][source][b]["mae"] for e in runs]), 2)
                 for runs in es.values() for b in ("key_center", "comp_center")]
        L.append(f"| {source} | " + " | ".join(cells) + " |")
    L += ["", "Centre keypoints (keypoints 8 and 9), pixel errors and the two denominators (px, median over objects); "
          "3D height and ground height errors (m):", "",
          "| quantity | " + " | ".join(models) + " |", "|---" * (len(models) + 1) + "|"]
    rows = [("row error, both ends together (Eq. 14): MAE", lambda e: e["rows_px"]["common"]["mae"]),
            ("row error, segment length (Eq. 13): MAE", lambda e: e["rows_px"]["diff"]["mae"]),
            ("Eq. 13 denominator v_b - v_t (median)", lambda e: e["rows_px"]["den_key_median"]),
            ("Eq. 14 denominator v_mid - c_v (median)", lambda e: e["rows_px"]["den_comp_median"]),
            ("H: MAE", lambda e: e["height"]["mae"]), ("y_glo: MAE", lambda e: e["y"]["mae"])]
    for label, get in rows:
        L.append(f"| {label} | " + " | ".join(fmt(mean_std([get(e) for e in runs]), 2) for runs in es.values()) + " |")
    mono = next((runs for name, runs in es.items() if "MonoCD" in name), None)
    if mono:
        bins = list(mono[0]["by_drop"])
        L += ["", "MonoCD's depth error in % of the true depth, by the true box centre's drop below the camera "
              "`y - H/2` (m), Eq. 14's numerator:", "",
              "| | " + " | ".join(bins) + " |", "|---" * (len(bins) + 1) + "|"]
        for label, key in (("share of objects (%)", "share"), ("Eq. 13 (key_center)", "key_center"),
                           ("Eq. 14 (comp_center)", "comp_center")):
            L.append(f"| {label} | " + " | ".join(fmt(mean_std([e["by_drop"][b][key] for e in mono]), 1) for b in bins)
                     + " |")
    subsets = list(dict.fromkeys(k for runs in es.values() for k in runs[0]["ensemble"]))
    L += ["", "Combined depth MAE (m) with the predicted sigmas, over subsets of the branches:", "",
          "| model | " + " | ".join(subsets) + " |", "|---" * (len(subsets) + 1) + "|"]
    for name, runs in es.items():
        L.append(f"| {name} | " + " | ".join(
            fmt(mean_std([e["ensemble"][k]["mae"] if k in e["ensemble"] else math.nan for e in runs]), 2)
            for k in subsets) + " |")
    branches = list(dict.fromkeys(b for runs in es.values() for b in runs[0]["branches"]))
    L += ["", "Per branch: MAE (m) / mean predicted sigma (m) / mean weight in the combination:", "",
          "| model | " + " | ".join(branches) + " |", "|---" * (len(branches) + 1) + "|"]
    for name, runs in es.items():
        cells = []
        for b in branches:
            if b not in runs[0]["branches"]:
                cells.append("-")
                continue
            v = [mean_std([e["branches"][b][k] for e in runs])[0] for k in ("mae", "sigma_mean", "weight_mean")]
            cells.append(f"{v[0]:.2f} / {v[1]:.1f} / {v[2]:.2f}")
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    tilt = next(iter(models.values()))[0]["diagnostics"]["kitti_tilt"]["tilt_deg"]
    L += ["", f"## The same val scenes with KITTI-like road tilt (pitch ±{tilt[0]:g}°, roll ±{tilt[1]:g}°)", "",
          "The trained models, unchanged, on the val frames re-rendered from the same seeds with only the road "
          "tilt reduced (object layouts change only where a placement's visibility does; the "
          "benchmark's is ±3°, ±2°; the three real KITTI fixture planes have |pitch| ≤ 1.5°, |roll| ≤ 0.7°). "
          "Flatter roads are inside the training distribution. Default val → KITTI-like val:", "",
          *([f"Val cars whose box centre is less than 0.3 m below the camera (labels): "
             f"{drops['default']['share_below_0.3_m']:.1f} % → {drops['kitti_tilt']['share_below_0.3_m']:.1f} % "
             f"(median drop {drops['default']['median_m']:.2f} → {drops['kitti_tilt']['median_m']:.2f} m, "
             f"{drops['default']['cars']} / {drops['kitti_tilt']['cars']} cars).", ""] if drops else []),
          "| model | combined MAE | key_center MAE | comp_center MAE | ESOP comp_center (%) | BEV AP@0.5 mod. "
          "| 3D AP@0.5 mod. |", "|---|---|---|---|---|---|---|"]
    def pair(runs: list, get, digits: int = 2) -> str:
        a = fmt(mean_std([get(r["depth"], r["ap"]) for r in runs]), digits)
        b = fmt(mean_std([get(r["diagnostics"]["kitti_tilt"]["depth"], r["diagnostics"]["kitti_tilt"]["ap"])
                          for r in runs]), digits)
        return f"{a} → {b}"

    for name, runs in models.items():
        L.append(f"| {name} | " + " | ".join([
            pair(runs, lambda d, a: d.get("combined_mae", math.nan)),
            pair(runs, lambda d, a: d.get("key_center_mae", math.nan)),
            pair(runs, lambda d, a: d.get("comp_center_mae", math.nan)),
            pair(runs, lambda d, a: d.get("esop_comp_center", math.nan), 1),
            pair(runs, lambda d, a: a["Car"]["loose"]["bev"]["R40"]["moderate"], 1),
            pair(runs, lambda d, a: a["Car"]["loose"]["3d"]["R40"]["moderate"], 1)]) + " |")
    return L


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
    p.add_argument("--ablation", action="store_true",
                   help="only train and add the comp-gradient ablation (MonoCD, model.comp_gradient=false) to a "
                        "finished run's JSON, for --seeds seeds")
    p.add_argument("--diagnose", action="store_true",
                   help="only add the targeted checks to a finished run's JSON (its --work checkpoints), rewrite")
    args = p.parse_args(argv)
    if args.diagnose:
        results = diagnose_saved(args)
    else:
        results = json.loads(Path(args.from_json).read_text()) if args.from_json else run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot(results, out.with_name("complementary_flip.png"))
    text = report(results)
    reading = out.with_suffix(".reading.md")
    if reading.is_file():  # the human-written interpretation, kept across reruns
        text = text.replace("READING_PLACEHOLDER", reading.read_text().strip())
    out.write_text(text)
    if not args.from_json:  # new numbers (a run, --ablation or --diagnose): the JSON keeps every one
        results_json(args).write_text(json.dumps(results, indent=1, default=float))
    summary = {"seconds": results["seconds"], "report": str(out), "machine": results["machine"],
               "combined_depth_mae": {n: mean_std([r["depth"].get("combined_mae", math.nan) for r in runs])[0]
                                      for n, runs in results["models"].items()}}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
