"""``monocd demo``: the whole product on a CPU with no downloads, in minutes.

synthetic KITTI-format scenes -> the untrained network scored (the reference point) -> training ->
one inference pass over val (evaluation, analysis and pictures all read it) -> the complementarity analysis
-> a report folder (``report.md``, PNG pictures, ``metrics.json``, ``log.txt`` with everything printed).

The run starts with the machine probe (:mod:`monocd.engine.probe`) and quotes it beside its times, so that
times measured on another machine (or the same one under load) can be compared. ``long=True`` runs the
longer recipe (``configs/demo_cpu_long.yaml``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from monocd.engine import analysis, build, inference
from monocd.engine.config import load_config, replace, save_config
from monocd.engine.probe import PROBE_NAME, machine_probe
from monocd.engine.progress import RunLog, say
from monocd.engine.trainer import seed_everything, train

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEFAULT_CONFIG = CONFIGS / "demo_cpu.yaml"
LONG_CONFIG = CONFIGS / "demo_cpu_long.yaml"
HEADLINE = [("bbox", "loose"), ("bev", "loose"), ("3d", "loose"), ("bbox", "strict"), ("bev", "strict"),
            ("3d", "strict")]
#: The bird's-eye panels of a ``val_*.png`` after its front view, in order (the report describes them).
PANELS = "z_soft (the combined depth), z_dir, z_key (mean of 3), z_comp (mean of 3)"


def _ap_rows(name: str, ap: dict, cls: str = "Car") -> str:
    vals = []
    for metric, setting in HEADLINE:
        r = ap[cls][setting][metric]["R40"]
        vals.append(f"{r['easy']:.1f} / {r['moderate']:.1f} / {r['hard']:.1f}")
    return f"| {name} | " + " | ".join(vals) + " |"


def _pictures(cfg, model, device, dataset, preds, out: Path, n: int = 3) -> list[str]:
    from monocd.data.dataset import read_image
    from monocd.data.kitti import read_p2
    from monocd.engine.pictures import branch_panels, horizon_heatmap_picture
    from monocd.geometry import Calibration, horizon_to_plane
    from monocd.viz import frame_view, side_by_side
    from monocd.viz.scene import display_scale

    names = []
    ids = dataset.ids[:n]
    branch_names = build.branch_names(cfg)
    for fid in ids:
        rgb = read_image(dataset.path("image_2", fid, "png"))
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        P2 = read_p2(dataset.path("calib", fid))
        gt = inference.read_ground_truth_frame(dataset, fid)
        det = preds.detections.get(fid, [])
        k_b = preds.horizons.get(fid)
        rec = preds.frames.get(fid)
        plane = None
        if k_b is not None and all(np.isfinite(k_b)):
            plane = horizon_to_plane(torch.tensor(k_b[0], dtype=torch.float64), torch.tensor(k_b[1], dtype=torch.float64),
                                     Calibration(torch.as_tensor(P2)), cfg.decode.camera_height).numpy()
        view = frame_view(bgr, gt, P2, plane=plane, dt=det, keypoints=True, bev=False,
                          horizon_label="horizon (predicted)", scale=display_scale(bgr.shape[0]),
                          title=f"val {fid}: ground truth (class colours), detections (red)")
        order = np.argsort(-rec.score) if rec is not None and len(rec.score) else []
        depths = rec.depths[order] if rec is not None and len(order) else np.zeros((0, len(branch_names)))
        panels = branch_panels(sorted(det, key=lambda o: -(o.score or 0)), depths, branch_names, P2, rgb.shape[1],
                               gt=gt, side=view.shape[0])
        name = f"val_{fid}.png"
        cv2.imwrite(str(out / name), side_by_side(view, panels))
        names.append(name)
    # the predicted horizon heatmap of the first frame
    if cfg.model.complementary and ids:
        sample = build.collate([dataset[dataset.ids.index(ids[0])]])
        with torch.no_grad():
            model.eval()
            o = model(sample["image"].to(device), sample["edge_indices"].to(device), sample["edge_len"].to(device))
        heat = torch.sigmoid(o["horizon"][0, 0]).cpu().numpy()
        rgb = read_image(dataset.path("image_2", ids[0], "png"))
        pad = tuple(int(v) for v in sample["pad"][0])
        picture = horizon_heatmap_picture(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), sample["horizon_heatmap"][0, 0].numpy(),
                                          heat, pad=pad, down_ratio=cfg.data.down_ratio,
                                          scale=display_scale(rgb.shape[0]), frame=f"val {ids[0]}")
        cv2.imwrite(str(out / "horizon_heatmap.png"), picture)
        names.append("horizon_heatmap.png")
    return names


def run_demo(out: str | Path = "runs/demo", config: str | Path | None = None, overrides: tuple[str, ...] = (),
             device: str = "cpu", log=say, long: bool = False, probe: bool = True) -> Path:
    """The demo into ``out``; returns the report's path. Every message goes to ``log`` and ``out/log.txt``."""
    t0 = time.time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "log.txt").unlink(missing_ok=True)
    log = RunLog(out / "log.txt", echo=log)
    do_probe = probe
    probe = machine_probe() if do_probe else float("nan")
    log(f"[demo] machine probe ({PROBE_NAME}): " + (f"{probe:.3f} s" if do_probe else "skipped"))
    config = config or (LONG_CONFIG if long else DEFAULT_CONFIG)
    cfg = load_config(config, list(overrides))
    d = cfg.data
    # one data folder per dataset recipe, so that a short and a long run in one folder never share frames
    root = out / (f"data_{d.synthetic_profile}_{d.synthetic_frames}_{d.synthetic_size[0]}x{d.synthetic_size[1]}"
                  f"_{d.synthetic_seed}")
    cfg = replace(cfg, data={"root": str(root)})
    dev = torch.device(device)
    timings: dict[str, float] = {}

    t = time.time()
    root = build.ensure_data(cfg)
    timings["synthetic data"] = time.time() - t
    log(f"[demo] synthetic dataset at {root} ({timings['synthetic data']:.0f} s)")

    t = time.time()
    seed_everything(cfg.seed)
    untrained = build.build_model(cfg).to(dev)
    before = inference.evaluate_split(cfg, untrained, dev, split=cfg.data.val_split, progress="untrained eval")
    timings["untrained evaluation"] = time.time() - t
    log(f"[demo] untrained network scored on val ({timings['untrained evaluation']:.0f} s)")
    log.to_file(inference.format_metrics(before, title="untrained network on val"))

    t = time.time()
    result = train(cfg, out / "train", device=device, log=log)
    timings["training"] = time.time() - t
    model = result.model
    log(f"[demo] trained {result.iterations} iterations ({timings['training']:.0f} s)")

    # one network pass over val: evaluation, the analysis (with its decode-time ablations) and the pictures
    t = time.time()
    dataset = build.build_dataset(cfg, split=cfg.data.val_split, train=False)
    preds = inference.predict_split(cfg, model, dev, dataset, detection_records=True, progress="val inference",
                                    decode_variants=analysis.ablation_variants(cfg))
    after = inference.score_predictions(cfg, dataset, preds, out_dir=out / "results_val")
    timings["evaluation"] = time.time() - t
    log(inference.format_metrics(after, title="trained network (last epoch) on val"))

    t = time.time()
    res = analysis.analyze(cfg, model, dev, metric="Car/loose/bev/R40/moderate", dataset=dataset, preds=preds,
                           log=log)
    analysis.plot_flip(res, out / "flip.png")
    timings["analysis"] = time.time() - t
    log(f"[demo] complementarity analysis ({timings['analysis']:.0f} s)")

    t = time.time()
    pictures = _pictures(cfg, model, dev, dataset, preds, out)
    timings["pictures"] = time.time() - t
    timings["total"] = time.time() - t0
    # the probe again: a machine whose load changed during the run shows it here
    probe_end = machine_probe() if do_probe else float("nan")

    save_config(cfg, out / "config.yaml")
    (out / "metrics.json").write_text(json.dumps({
        "untrained": before["ap"], "trained": after["ap"], "depth": after["depth"], "seconds": timings,
        "probe": {"name": PROBE_NAME, "seconds_start": probe, "seconds_end": probe_end},
        "iterations": result.iterations}, indent=1))
    n_train = len(build.build_dataset(cfg, split=cfg.data.train_split, train=True))
    lines = [
        "# monocd demo report", "",
        f"MonoCD trained from scratch on {n_train} synthetic KITTI-format frames "
        f"({cfg.data.synthetic_size[0]}x{cfg.data.synthetic_size[1]}) for {result.iterations} iterations, evaluated on "
        f"{after['frames']} validation frames with the KITTI evaluator. Network: {cfg.model.backbone} features, "
        f"{cfg.model.neck} neck, head width {cfg.model.head_conv} (a CPU-sized model; the paper's is DLA-34 with "
        f"a deformable neck). Config: `config.yaml`. Last-epoch model (no checkpoint selection).", "",
        "## Car AP|R40 (easy / moderate / hard), %", "",
        "| model | 2D @0.5 | BEV @0.5 | 3D @0.5 | 2D @0.7 | BEV @0.7 | 3D @0.7 |",
        "|---|---|---|---|---|---|---|",
        _ap_rows("untrained (random init)", before["ap"]),
        _ap_rows(f"trained ({result.iterations} iterations)", after["ap"]), "",
        "Synthetic boxes are scored with KITTI's pixel-based difficulty rules (minimum box heights 40 / 25 / 25 px), "
        f"so on these {cfg.data.synthetic_size[0]}x{cfg.data.synthetic_size[1]} images 'easy' and 'moderate' hold "
        "only the nearer objects.", "",
        "## Complementarity analysis (validation split)", "",
        analysis.format_markdown(res), "",
        "![flip experiment](flip.png)", "",
        "## Pictures", "",
        "Each `val_*.png`: the front view (ground truth in class colours with keypoints, detections in red with "
        f"their class and score, the predicted horizon), then four bird's-eye views that differ only in the depth used: "
        f"{PANELS} (like the paper's Fig. 5); distances ahead of the camera are marked up their left edges, lateral "
        "offsets along the bottom; the legend is in the front view's top-right corner.",
        "",
        *[f"![{p}]({p})" for p in pictures], "",
        "`horizon_heatmap.png`: the ground-truth horizon heatmap (left) and the predicted one (right) of the first "
        "validation frame, both over its image (each panel names the frame), with a colour bar of the heat values.",
        "",
        "## Time (s)", "",
        f"Machine probe ({PROBE_NAME}): {probe:.3f} s at the start, {probe_end:.3f} s at the end (times scale "
        "roughly with it; a large difference means the machine's load changed during the run).", "",
        "| step | seconds |", "|---|---|",
        *[f"| {k} | {v:.0f} |" for k, v in timings.items()], "",
        "Full evaluator tables (2D / AOS / BEV / 3D, R40 and R11, both overlaps, untrained and trained): `log.txt`; "
        "per-frame result files in `results_val/`; the training log in `train/log.txt` and `train/metrics.jsonl`.",
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    log(f"[demo] done in {timings['total']:.0f} s (machine probe {probe:.3f} s at the start, {probe_end:.3f} s at "
        f"the end); report: {out / 'report.md'}")
    return out / "report.md"
