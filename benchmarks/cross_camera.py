"""Cross-camera experiment (issue #22 item 4): trained on the KITTI-like camera, evaluated on it and on a
nuScenes-like camera, MonoCD against the MonoFlex baseline, in the supplement's depth-by-range table.

    python benchmarks/cross_camera.py                 # CPU, sized to --budget-min (default 85, at most 90)
    python benchmarks/cross_camera.py --smoke         # tiny sizes, seconds (CI)
    python benchmarks/cross_camera.py --from-json docs/results/cross_camera.json   # only rewrite the report

The steps (``benchmarks/protocol.py``):

1. **Data.** The synthetic KITTI-like benchmark (``protocol.prepare_data``: train, ``valcheck``, ``valtest``)
   and a nuScenes-like test set (``generate_dataset(camera="nuscenes")``, 16:9 images, its own focal length and
   principal point), all of its frames the test split, fed through ``fit="resize"`` (shrunk to the canvas, P2
   scaled with the image) as ``monocd analyze --cross`` does.
2. **Probe** of both networks' seconds per iteration and of scoring, at the start; the run sizes itself to
   ``--budget-min``.
3. **Warm start** of the MonoFlex baseline (``protocol.warm_start``), shared by both arms.
4. **Arms**: the baseline and MonoCD fine-tuned from it for the same iterations with the same paired seeds.
5. **Scores**: every model on both test sets, the matched cars' depth MAE by true-depth range (0-20, 20-40,
   40-inf, All; ``analysis.depth_by_range``); on the nuScenes-like set with the direct depth as it is and
   scaled by the focal-length ratio (``direct_scale`` auto, as the supplement's 1 / 1.361).
6. **Paired differences** MonoCD - baseline per bin on the cars every model matched (same cars in every seed
   and arm): the frame bootstrap and, with two or more seeds, the seed-level t interval, with the smallest
   detectable differences (``protocol.mean_inference``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import protocol as P  # noqa: E402  (benchmarks/protocol.py)
from complementary import BASELINE, MONOCD, SMOKE  # noqa: E402
from machine import machine_info  # noqa: E402

from monocd.commands.analyze import SUPPLEMENT_CROSS  # noqa: E402
from monocd.engine import analysis, build, inference  # noqa: E402
from monocd.engine.config import replace  # noqa: E402
from monocd.eval.depth_range import MATCH_IOU, SUPPLEMENT_BINS, bin_labels, range_table  # noqa: E402

ARMS = {"baseline": BASELINE, "monocd": MONOCD}  # the differences are monocd - baseline
BUDGET_CEILING_MIN = P.BUDGET_CEILING_MIN
SEED_BASE = 3000
WARM_SEED = 1000
NUS_SIZE, NUS_FRAMES, NUS_SEED = (640, 360), 400, 4242  # 16:9, like nuScenes' 1600 x 900
SMOKE_NUS_SIZE, SMOKE_NUS_FRAMES = (320, 180), 6
NUS_SPLIT = "trainval"  # every frame of the nuScenes-like set is a test frame (nothing trains on it)
#: our dataset -> the supplement's (its Table in Sec. A)
DATASETS = {"KITTI-like": "KITTI val", "nuScenes-like": "nuScenes frontal val"}
#: the supplement's method nearest to our baseline (MonoFlex is not in its table; MonoCon is listed just above
#: MonoCD, both on the MonoFlex-style head)
THEIR_BASELINE = "MonoCon"
BINS = [*bin_labels(SUPPLEMENT_BINS), "All"]
#: the smoke run: complementary.py's tiny sizes, the tests' tiny backbone, every box kept (a few barely trained
#: iterations leave scores under any threshold)
SMOKE_SETS = [*SMOKE, "model.backbone=test_resnet", "model.neck=plain", "decode.score_threshold=0.0",
              "decode.max_detections=8"]


def say(msg: str) -> None:
    print(f"[xcam] {msg}", flush=True)


def n_boot(smoke: bool) -> int:
    return 100 if smoke else 2000


# --- data ----------------------------------------------------------------------------------------------------
def prepare_nuscenes(root: Path, *, smoke: bool) -> Path:
    """The nuScenes-like test set at ``root`` (generated once): 16:9 images, all frames in :data:`NUS_SPLIT`."""
    if not (root / "ImageSets").is_dir():
        from monocd.data.synthetic import generate_dataset

        size, frames = (SMOKE_NUS_SIZE, SMOKE_NUS_FRAMES) if smoke else (NUS_SIZE, NUS_FRAMES)
        generate_dataset(root, frames=frames, seed=NUS_SEED, size=size, val_fraction=0.5, camera="nuscenes")
    return root


def test_sets(cfg, kitti_root: Path, nus_root: Path) -> dict[str, dict]:
    """Our dataset name -> what it is scored on: the config (root), the split and the image fit."""
    return {"KITTI-like": {"cfg": cfg, "root": kitti_root, "split": "valtest", "fit": "pad"},
            "nuScenes-like": {"cfg": replace(cfg, data={"root": str(nus_root), "synthetic": False, "check": False}),
                              "root": nus_root, "split": NUS_SPLIT, "fit": "resize"}}


# --- scoring -------------------------------------------------------------------------------------------------
def score_model(cfg, model: torch.nn.Module, sets: dict[str, dict], reference_focal: float, device: str,
                *, boot: int, match_iou: float = MATCH_IOU) -> dict:
    """One model on every test set: per variant (direct depth as it is, and on other cameras scaled by the
    focal-length ratio) the range table and the matched cars ``(frame, z_true, |err| of the merged depth)``."""
    out = {}
    for name, s in sets.items():
        dataset = build.build_dataset(s["cfg"], split=s["split"], train=False, root=s["root"], fit=s["fit"])
        preds = inference.predict_split(s["cfg"], model, torch.device(device), dataset, detection_records=True)
        gt = inference.read_ground_truth(dataset)
        focal = analysis.median_focal([r.P2 for r in preds.frames.values()]) if preds.frames else math.nan
        variants = {"direct as trained": 1.0}
        if name != "KITTI-like":
            variants["direct x f_fed / f_train (auto)"] = analysis.resolve_direct_scale("auto", preds, reference_focal)
        res = {"frames": len(dataset.ids), "focal_px": focal, "fit": inference.fit_summary(preds.fits), "variants": {}}
        for v, scale in variants.items():
            m = analysis.matched_cars(preds, gt, tuple(cfg.data.classes), direct_scale=scale, min_iou=match_iou)
            table = range_table(m, SUPPLEMENT_BINS, n_boot=boot)
            table["direct_scale"] = scale
            res["variants"][v] = {"table": table, "frame": list(m.frame), "z_true": m.z_true,
                                  "err": np.abs(m.z[:, 0] - m.z_true), "cars": int(m.cars_true.size)}
        out[name] = res
    return out


def car_keys(frame: list[str], z_true: np.ndarray) -> list[tuple[str, float]]:
    """A matched car's identity: its frame and its true depth (mm; two cars of a frame at the same depth to the
    millimetre would be one)."""
    return [(f, round(float(z), 3)) for f, z in zip(frame, z_true)]


def paired(results: dict[str, list[dict]], dataset: str, variant: str, *, boot: int) -> dict:
    """MonoCD - baseline merged-depth |error| per bin on the cars matched by every model of both arms."""
    runs = [r[dataset]["variants"][variant] for arm in ARMS for r in results[arm]]
    maps = [dict(zip(car_keys(r["frame"], r["z_true"]), r["err"])) for r in runs]
    common = sorted(set.intersection(*(set(m) for m in maps)))
    out: dict = {"cars_common": len(common), "bins": {}}
    if not common:
        return out
    z = np.array([k[1] for k in common])
    frames = np.array([k[0] for k in common], dtype=object)
    S = len(results["baseline"])
    per_run = np.array([[m[k] for k in common] for m in maps])  # [2 S, N]: the baseline's seeds, then MonoCD's
    err = {"baseline": per_run[:S], "monocd": per_run[S:]}  # [S, N] each
    d = err["monocd"] - err["baseline"]  # [S, N]
    ends = [*SUPPLEMENT_BINS[1:], math.inf]
    for j, b in enumerate(BINS):
        sel = np.ones(len(z), bool) if b == "All" else (z >= SUPPLEMENT_BINS[j]) & (z < ends[j])
        nf = len(set(frames[sel].tolist()))
        if nf < 2:  # no frame-level interval from fewer than two frames
            out["bins"][b] = {"cars": int(sel.sum()), "frames": nf, "inference": None}
            continue
        m = P.mean_inference(d[:, sel], frames[sel], n_boot=boot, seed=j)
        out["bins"][b] = {"cars": int(sel.sum()), "frames": nf, "inference": m,
                          "mae_baseline": float(err["baseline"][:, sel].mean()),
                          "mae_monocd": float(err["monocd"][:, sel].mean())}
    return out


def arm_table(runs: list[dict], dataset: str, variant: str) -> dict:
    """Per bin the merged depth MAE of one arm's own matched cars: mean over seeds and per seed."""
    tabs = [r[dataset]["variants"][variant]["table"] for r in runs]
    col = next(iter(tabs[0]["columns"]))
    return {b: {"mean": float(np.mean([t["columns"][col][b]["mae"] for t in tabs])),
                "per_seed": [t["columns"][col][b] for t in tabs],
                "matched": [t["matched"][b] for t in tabs], "cars": tabs[0]["cars"][b]} for b in BINS}


def analyse(results: dict[str, list[dict]], *, boot: int) -> dict:
    out: dict = {}
    for ds in DATASETS:
        out[ds] = {}
        for v in results["baseline"][0][ds]["variants"]:
            out[ds][v] = {"arms": {arm: arm_table(results[arm], ds, v) for arm in ARMS},
                          "paired": paired(results, ds, v, boot=boot)}
    return out


# --- reading -------------------------------------------------------------------------------------------------
def theirs(dataset: str) -> dict:
    """The supplement's MonoCD and :data:`THEIR_BASELINE` per bin and their difference (theirs, not ours)."""
    rows = SUPPLEMENT_CROSS[DATASETS[dataset]]
    a, b = rows["MonoCD"], rows[THEIR_BASELINE]
    return {bn: {"MonoCD": a[k], THEIR_BASELINE: b[k], "difference": round(a[k] - b[k], 4)} for k, bn in enumerate(BINS)}


def reading(dataset: str, variant: str, b: str, cell: dict) -> str:
    """One generated sentence on a paired difference, set against the supplement's sign (MonoCD lower)."""
    th = theirs(dataset)[b]["difference"]
    head = f"{dataset}, {variant}, " + ("all matched cars" if b == "All" else f"{b} m")
    m = cell.get("inference")
    if m is None:
        return f"{head}: too few frames with cars matched by every model ({cell['frames']}) for an interval."
    est, f, s = m["estimate"], m["frame"], m["seed"]
    both = [f] + ([s] if s else [])
    if all(c["high"] < 0 for c in both):
        what = "MonoCD's depth error is lower (every interval below 0)"
    elif all(c["low"] > 0 for c in both):
        what = "MonoCD's depth error is higher (every interval above 0)"
    else:
        what = (f"no detectable difference (an interval includes 0; detectable about {m['sdd_frame']:.2f} m by "
                f"frame" + (f", {m['sdd_seed']:.2f} m by seed" if s else "") + ")")
    sign = "against the supplement" if est > 0 else "the supplement's direction" if est < 0 else "no sign"
    return (f"{head}: MonoCD - baseline {est:+.3f} m on {cell['cars']} cars; {what}; {sign} (theirs, MonoCD - "
            f"{THEIR_BASELINE}: {th:+.2f} m).")


# --- the run -------------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict:
    t0 = time.time()
    P.check_budget(args.budget_min)
    if args.seeds < 1:
        raise SystemExit(f"--seeds {args.seeds}: at least 1 (2 or more for the seed-level interval)")
    work = Path(args.work)
    common = [f"data.root={work / 'data'}", *(SMOKE_SETS if args.smoke else []), *args.overrides]
    cfg0 = P.arm_config(BASELINE, ROOT, common)
    kitti_root = P.prepare_data(cfg0)
    nus_root = prepare_nuscenes(work / "nuscenes", smoke=args.smoke)
    reference = analysis.training_focal(cfg0)
    sets = test_sets(cfg0, kitti_root, nus_root)
    train_frames = len(build.build_dataset(cfg0, split=cfg0.data.train_split, train=True))
    ipe = max(1, train_frames // cfg0.solver.batch_size)
    boot = n_boot(args.smoke)
    match_iou = match_iou_of(args)
    if args.smoke:
        rates, eval_s, warm_n, fine_n = {"warm": 1.0, "arm": 1.0}, 0.0, 2, 2
    else:
        rates = {"warm": P.probe(cfg0, work / "probe" / "warm", args.device),
                 "arm": P.probe(P.arm_config(MONOCD, ROOT, common), work / "probe" / "arm", args.device)}
        t = time.time()
        score_model(cfg0, build.build_model(cfg0), sets, reference, args.device, boot=10)
        eval_s = time.time() - t
        p = P.plan(args.budget_min * 60 - (time.time() - t0),
                   {"warm": rates["warm"], "baseline": rates["warm"], "monocd": rates["arm"]}, eval_s, len(ARMS),
                   args.seeds)
        warm_n, fine_n = p["warm_iterations"], p["fine_iterations"]
    chunk, cap = P.warm_chunks(warm_n) if not args.smoke else (warm_n, warm_n)
    epochs = math.ceil((cap + fine_n) / ipe) + 1
    say(json.dumps({"warm": warm_n, "fine": fine_n, "seeds": args.seeds, "epochs": epochs, "rates": rates,
                    "scoring_s": eval_s}))
    warm_cfg = P.arm_config(BASELINE, ROOT, common, [f"solver.epochs={epochs}", f"seed={WARM_SEED}"])
    if args.smoke:  # seconds: the stopping rule is exercised by complementary.py's smoke test
        P.train_to(warm_cfg, work / "warm", warm_n, args.device)
        warm = {"iterations": warm_n, "criterion_met": False, "vacuous": True, "history": [],
                "checkpoint": str(work / "warm" / "last.pth"), "smoke": "no stopping-rule check"}
    else:
        warm = P.warm_start(warm_cfg, work / "warm", planned=warm_n, chunk=chunk, cap=cap, device=args.device)
    results: dict[str, list[dict]] = {}
    for key, arm in ARMS.items():
        results[key] = []
        for k in range(args.seeds):
            out = work / f"{arm.stem}_seed{k}"
            cfg, model = P.fine_tune(arm, ROOT, common, warm["checkpoint"], out, fine_n, SEED_BASE + k, epochs,
                                     args.device)
            cached = out / "cross_scores.pkl"
            if cached.is_file() and cached.stat().st_mtime >= (out / "last.pth").stat().st_mtime:
                r = pickle.loads(cached.read_bytes())
            else:
                r = score_model(cfg, model, sets, reference, args.device, boot=boot, match_iou=match_iou)
                cached.write_bytes(pickle.dumps(r))
            results[key].append(r)
    first = results["baseline"][0]
    meta = {"command": " ".join(["python", "benchmarks/cross_camera.py", *args.argv]),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine_info(args.device), "smoke": bool(args.smoke), "budget_min": args.budget_min,
            "probe": {"rates": rates, "scoring_s": eval_s}, "warm_start": warm, "fine_iterations": fine_n,
            "seeds": [SEED_BASE + k for k in range(args.seeds)],
            "arms": {k: {"name": a.name, "config": a.config, "overrides": list(a.overrides)} for k, a in ARMS.items()},
            "reference_focal_px": reference,
            "datasets": {ds: {"root": str(s["root"]), "split": s["split"], "fit": s["fit"],
                              "frames": first[ds]["frames"], "focal_px": first[ds]["focal_px"],
                              "images": first[ds]["fit"]} for ds, s in sets.items()},
            "kitti_like": {"frames": cfg0.data.synthetic_frames, "size": list(cfg0.data.synthetic_size),
                           "train_frames": train_frames},
            "nuscenes_like": {"size": list(SMOKE_NUS_SIZE if args.smoke else NUS_SIZE), "camera": "nuscenes"},
            "n_boot": boot, "match_iou": match_iou}
    res = analyse(results, boot=boot)
    meta["seconds"] = time.time() - t0
    return {"meta": meta, "bins": BINS, "results": res,
            "supplement": {ds: theirs(ds) for ds in DATASETS}, "their_baseline": THEIR_BASELINE}


def match_iou_of(args: argparse.Namespace) -> float:
    """``--match-iou``, else 0.7 (the supplement-like rule), or 0 in a smoke run (its barely trained boxes rarely
    overlap a car: with 0 every detection pairs with some car, so the statistics run end to end)."""
    if args.match_iou is None:
        return 0.0 if args.smoke else MATCH_IOU
    if not 0.0 <= args.match_iou <= 1.0:
        raise SystemExit(f"--match-iou must be in [0, 1], got {args.match_iou}")
    return float(args.match_iou)


# --- the report ----------------------------------------------------------------------------------------------
def _num(v: float, signed: bool = False) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:{'+' if signed else ''}.2f}"


def report(r: dict) -> str:
    meta, res = r["meta"], r["results"]
    L = ["# Cross-camera: trained on the KITTI-like camera, tested on it and on a nuScenes-like camera", "",
         f"Command: `{meta['command']}` ({meta['date']}" + (", **smoke run: tiny sizes, no reading**" if meta["smoke"]
                                                            else "") + ").  ",
         f"Machine: {meta['machine']}  ", f"Wall time: {meta['seconds'] / 60:.1f} min of a {meta['budget_min']:g} min "
         "budget.", "", "## Setup", "",
         "- Arms: " + "; ".join(f"{a['name']} (`{a['config']}`)" for a in meta["arms"].values())
         + f", fine-tuned {meta['fine_iterations']} iterations from one warm MonoFlex start "
         f"({meta['warm_start']['iterations']} iterations), paired seeds {meta['seeds']}.",
         "- Probe (s per iteration): " + ", ".join(f"{k} {v:.3f}" for k, v in meta["probe"]["rates"].items())
         + f"; scoring on both test sets {meta['probe']['scoring_s']:.0f} s per model.",
         f"- Training: the KITTI-like set {meta['kitti_like']}; reference focal length {meta['reference_focal_px']:.1f} px."]
    for ds, d in meta["datasets"].items():
        L.append(f"- {ds} test set: `{d['root']}` split {d['split']}, {d['frames']} frames, focal length as fed "
                 f"{d['focal_px']:.1f} px; images: " + "; ".join(f"{t} ({n})" for t, n in d["images"].items()) + ".")
    L += ["- The nuScenes-like camera differs from the KITTI-like one in its intrinsics and image shape only (the "
          "scenes, and so the camera's height above the ground, come from the same synthetic profile); the decode "
          "keeps the training config's camera height.", "",
          "## Depth MAE (m) of matched cars by range, mean over seeds", "",
          f"Each arm on its own matched cars (2D IoU >= {meta['match_iou']:g}, greedy one-to-one; "
          "`monocd/eval/depth_range.py`), merged depth.",
          "", "| Dataset | Direct depth | Arm | " + " | ".join(r["bins"]) + " | matched / cars (All, seed 1) |",
          "|---|---|---|" + "---|" * len(r["bins"]) + "---|"]
    for ds, variants in res.items():
        for v, x in variants.items():
            for arm, tab in x["arms"].items():
                L.append(f"| {ds} | {v} | {meta['arms'][arm]['name']} | "
                         + " | ".join(_num(tab[b]["mean"]) for b in r["bins"])
                         + f" | {tab['All']['matched'][0]} / {tab['All']['cars']} |")
    L += ["", "## Paired differences MonoCD - baseline (m), cars matched by every model", "",
          "| Dataset | Direct depth | Bin | cars (frames) | estimate | frame bootstrap 95 % | seed-level t 95 % "
          "| smallest detectable (seed / frame) | theirs (MonoCD - " + r["their_baseline"] + ") |",
          "|---|---|---|---|---|---|---|---|---|"]
    sentences = []
    for ds, variants in res.items():
        for v, x in variants.items():
            for b in r["bins"]:
                cell = x["paired"]["bins"].get(b)
                th = r["supplement"][ds][b]["difference"]
                if cell is None:
                    L.append(f"| {ds} | {v} | {b} | 0 | - | - | - | - | {th:+.2f} |")
                    sentences.append(f"{ds}, {v}, {b} m: no car matched by every model.")
                    continue
                m = cell["inference"]
                if m is None:
                    L.append(f"| {ds} | {v} | {b} | {cell['cars']} ({cell['frames']}) | - | - | - | - | {th:+.2f} |")
                else:
                    fr, se, sdd = P.inference_text(m, digits=3)
                    L.append(f"| {ds} | {v} | {b} | {cell['cars']} ({cell['frames']}) | {m['estimate']:+.3f} | {fr} "
                             f"| {se} | {sdd} | {th:+.2f} |")
                sentences.append(reading(ds, v, b, cell))
    L += ["", "Negative favours MonoCD. The frame bootstrap resamples whole frames (shared by the seeds); the "
          "seed-level t interval has S - 1 degrees of freedom (none with one seed). Only cars matched by every "
          "model of both arms enter, so the two arms are compared on the same cars.", "",
          "## The supplement's numbers (theirs, not ours)", "",
          "MonoCD supplement Sec. A: trained on KITTI train, evaluated on KITTI val and nuScenes frontal val; "
          f"MonoFlex is not in its table, {r['their_baseline']} is the listed method nearest to it.", "",
          "| Dataset | Method | " + " | ".join(r["bins"]) + " |", "|---|---|" + "---|" * len(r["bins"])]
    for ds, rows in SUPPLEMENT_CROSS.items():
        for k, (method, vals) in enumerate(rows.items()):
            L.append(f"| {ds if k == 0 else ''} | {method} (theirs) | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    L += ["", "## Reading (generated per comparison)", ""]
    L += [f"- {s}" for s in sentences]
    L += ["", "The supplement has MonoCD better on both datasets in every bin; a sentence says \"against the "
          "supplement\" where our estimate has the other sign (whether or not its interval includes 0).", ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    P.add_common_arguments(p, work="runs/bench_cross_camera", out="docs/results/cross_camera.md")
    p.add_argument("--match-iou", type=float, default=None,
                   help="2D IoU pairing a Car detection with a car (default 0.7; 0 in --smoke)")
    p.set_defaults(seeds=3, budget_min=85.0)
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    out = Path(args.out)
    js = Path(args.json) if args.json else out.with_suffix(".json")
    if args.from_json:
        r = json.loads(Path(args.from_json).read_text())
    else:
        r = run(args)
        js.parent.mkdir(parents=True, exist_ok=True)
        P.write_json(js, r)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report(r))
    print(json.dumps({"report": str(out), "json": str(js), "seconds": r["meta"]["seconds"]}, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
