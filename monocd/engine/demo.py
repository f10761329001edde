"""``monocd demo``: the whole product on a CPU with no downloads, in minutes.

synthetic KITTI-format scenes -> the untrained network scored (the reference point) -> training ->
evaluation -> the complementarity analysis -> a report folder (``report.md``, PNG pictures, JSON).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from monocd.engine import analysis, build, inference
from monocd.engine.config import load_config, save_config
from monocd.engine.trainer import seed_everything, train

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo_cpu.yaml"
HEADLINE = [("bbox", "loose"), ("bev", "loose"), ("3d", "loose"), ("bbox", "strict"), ("bev", "strict"),
            ("3d", "strict")]


def _ap_rows(name: str, ap: dict, cls: str = "Car") -> str:
    vals = []
    for metric, setting in HEADLINE:
        r = ap[cls][setting][metric]["R40"]
        vals.append(f"{r['easy']:.1f} / {r['moderate']:.1f} / {r['hard']:.1f}")
    return f"| {name} | " + " | ".join(vals) + " |"


def _pictures(cfg, model, device, dataset, preds, out: Path, n: int = 3) -> list[str]:
    from monocd.data.dataset import read_image
    from monocd.data.kitti import read_p2
    from monocd.engine.pictures import branch_panels, prediction_view
    from monocd.geometry import Calibration, horizon_to_plane
    from monocd.viz import overlay_heatmap, side_by_side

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
        view = prediction_view(bgr, P2, det, gt=gt, plane=plane, title=f"val {fid}: gt (colour), detections (red), "
                                                                     "predicted horizon")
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
        over = overlay_heatmap(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), heat, pad=pad, down_ratio=cfg.data.down_ratio)
        gt_over = overlay_heatmap(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), sample["horizon_heatmap"][0, 0].numpy(),
                                  pad=pad, down_ratio=cfg.data.down_ratio)
        cv2.imwrite(str(out / "horizon_heatmap.png"), side_by_side(gt_over, over))
        names.append("horizon_heatmap.png")
    return names


def run_demo(out: str | Path = "runs/demo", config: str | Path | None = None, overrides: tuple[str, ...] = (),
             device: str = "cpu", log=print) -> Path:
    t0 = time.time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(config or DEFAULT_CONFIG, [f"data.root={out / 'data'}", *overrides])
    dev = torch.device(device)
    timings: dict[str, float] = {}

    t = time.time()
    root = build.ensure_data(cfg)
    timings["synthetic data"] = time.time() - t
    log(f"[demo] synthetic dataset at {root} ({timings['synthetic data']:.0f} s)")

    t = time.time()
    seed_everything(cfg.seed)
    untrained = build.build_model(cfg).to(dev)
    before = inference.evaluate_split(cfg, untrained, dev, split=cfg.data.val_split)
    timings["untrained evaluation"] = time.time() - t
    log(f"[demo] untrained network scored on val ({timings['untrained evaluation']:.0f} s)")

    t = time.time()
    result = train(cfg, out / "train", device=device, log=log)
    timings["training"] = time.time() - t
    model = result.model

    t = time.time()
    after = inference.evaluate_split(cfg, model, dev, split=cfg.data.val_split, out_dir=out / "results_val")
    timings["evaluation"] = time.time() - t
    log(after["table"])

    t = time.time()
    res = analysis.analyze(cfg, model, dev, metric="Car/loose/bev/R40/moderate")
    analysis.plot_flip(res, out / "flip.png")
    timings["analysis"] = time.time() - t

    t = time.time()
    dataset = build.build_dataset(cfg, split=cfg.data.val_split, train=False)
    preds = inference.predict_split(cfg, model, dev, dataset, detection_records=True)
    pictures = _pictures(cfg, model, dev, dataset, preds, out)
    timings["pictures"] = time.time() - t
    timings["total"] = time.time() - t0

    save_config(cfg, out / "config.yaml")
    (out / "metrics.json").write_text(json.dumps({"untrained": before["ap"], "trained": after["ap"],
                                                  "depth": after["depth"], "seconds": timings}, indent=1))
    lines = [
        "# monocd demo report", "",
        f"MonoCD trained from scratch on {len(build.build_dataset(cfg, split=cfg.data.train_split, train=True))} "
        f"synthetic KITTI-format frames ({cfg.data.synthetic_size[0]}x{cfg.data.synthetic_size[1]}), evaluated on "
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
        "Front view (ground truth in class colours, detections in red, predicted horizon) and bird's-eye views "
        "that differ only in the depth used: combined, direct, keypoint, complementary (like the paper's Fig. 5).",
        "",
        *[f"![{p}]({p})" for p in pictures], "",
        "`horizon_heatmap.png`: the ground-truth horizon heatmap (left) and the predicted one (right).", "",
        "## Time (s)", "", "| step | seconds |", "|---|---|",
        *[f"| {k} | {v:.0f} |" for k, v in timings.items()], "",
        "Full evaluator tables: see the log; per-frame result files in `results_val/`.",
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    log(f"[demo] done in {timings['total']:.0f} s; report: {out / 'report.md'}")
    return out / "report.md"
