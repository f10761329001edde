"""The paper's complementarity study on a validation split (Sec. 3.2, Sec. 4.3, supplementary tables).

- per-branch depth MAE, ESOP of every branch against the direct depth, CS, y_glo MAE (Table 3,
  supplementary Table 1), depth MAE by distance (cross-dataset table), the robustness table binned by the
  y_glo error (supplementary last table): all read at the ground-truth centres
  (:class:`~monocd.engine.inference.BranchRecords`);
- the **flip experiment**: reflect chosen branches of the detections about the matched ground-truth depth,
  ``z' = z* - (z - z*)``, for a fraction of the objects, re-combine the branches with their predicted
  sigmas, rebuild the boxes and re-evaluate AP (Fig. 2, supplementary Tables 2-3);
- decode-time ablations: the source of y (predicted horizon, fixed camera-height plane, ground-truth
  plane; Table 3) and the form of the complementary depth (Eq. z_glo, Eq. 15, Eq. 14; Table 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from monocd.data.kitti import KittiObject, LabelArrays, objects_to_arrays
from monocd.engine import build, inference
from monocd.engine.config import Config
from monocd.eval import complementarity as comp
from monocd.eval.kitti import evaluate
from monocd.geometry import Calibration, depth_ensemble, ry_from_alpha

FLIP_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass
class AnalysisResult:
    depth: dict  # inference.depth_metrics
    by_distance: dict  # branch -> comp.mae_by_distance
    robustness: dict | None  # comp.robustness_table (MonoCD only)
    flip_fraction: dict  # branch -> {fraction: AP}
    flip_count: dict  # number of flipped branches -> AP
    ablations: dict  # name -> {"ap": {...}, "depth": {...}}
    ap: dict  # the model's own AP table (json dict)
    metric: str  # which AP the flip / ablation tables report


def _ap_value(ap: dict, key: str) -> float:
    node = ap
    for part in key.split("/"):
        node = node[part]
    return float(node)


def rebuild_objects(rec: inference.DetectionRecords, depth: np.ndarray, classes: tuple[str, ...]
                    ) -> LabelArrays:
    """Detections of one frame with new combined depths: the 3D centre moves along its camera ray to
    ``depth`` (exact, through the frame's P2), the yaw follows the new viewing angle."""
    n = len(rec.score)
    if n == 0:
        return objects_to_arrays([])
    calib = Calibration(torch.as_tensor(rec.P2, dtype=torch.float64))
    loc = torch.as_tensor(rec.location, dtype=torch.float64)
    h = torch.as_tensor(rec.dims[:, 0], dtype=torch.float64)
    centre = loc - torch.stack((torch.zeros_like(h), h / 2, torch.zeros_like(h)), -1)
    uv, _ = calib.project(centre)
    new_c = calib.unproject(uv[:, 0], uv[:, 1], torch.as_tensor(depth, dtype=torch.float64))
    new_loc = new_c + torch.stack((torch.zeros_like(h), h / 2, torch.zeros_like(h)), -1)
    ry = ry_from_alpha(torch.as_tensor(rec.alpha, dtype=torch.float64), new_c[:, 0], new_c[:, 2])
    objs = [KittiObject(classes[int(rec.cls[i])], 0.0, 0, float(rec.alpha[i]), tuple(map(float, rec.box2d[i])),
                        tuple(map(float, rec.dims[i])), tuple(map(float, new_loc[i])), float(ry[i]),
                        float(rec.score[i])) for i in range(n)]
    return objects_to_arrays(objs)


def flip_and_score(preds: inference.SplitPredictions, gt: dict[str, LabelArrays], classes: tuple[str, ...],
                   branches: list[int], fraction: float, seed: int, metric: str, sampling: str = "devkit"
                   ) -> float:
    """AP after flipping ``branches`` (columns of the branch depths) for ``fraction`` of the matched
    detections (the same objects in every chosen branch), re-combining with the predicted sigmas."""
    ids = sorted(preds.frames)
    recs = [preds.frames[i] for i in ids]
    if not recs:
        return math.nan
    depths = np.concatenate([r.depths for r in recs])
    sigmas = np.concatenate([r.sigmas for r in recs])
    z_gt = np.concatenate([r.z_match for r in recs])
    matched = np.isfinite(z_gt)
    flipped = depths.copy()
    if matched.any() and branches:
        sub, _ = comp.flip_depths(depths[matched], z_gt[matched], fraction, seed=seed, branches=branches)
        flipped[matched] = sub
    z, _ = depth_ensemble(torch.as_tensor(flipped), torch.as_tensor(sigmas))
    z = z.numpy()
    dt, start = {}, 0
    for fid, r in zip(ids, recs):
        n = len(r.score)
        dt[fid] = rebuild_objects(r, z[start:start + n], classes)
        start += n
    result = evaluate(gt, dt, [c for c in classes if c in ("Car", "Pedestrian", "Cyclist")], sampling=sampling)
    return _ap_value(result.to_json_dict(), metric)


def analyze(cfg: Config, model: torch.nn.Module, device: torch.device, *, split: str | None = None,
            metric: str = "Car/strict/3d/R40/moderate", seed: int = 0, max_frames: int = 0,
            ablations: bool = True) -> AnalysisResult:
    split = split or cfg.data.val_split
    dataset = build.build_dataset(cfg, split=split, train=False)
    if max_frames and len(dataset.ids) > max_frames:
        dataset.ids = dataset.ids[:max_frames]
    gt = inference.read_ground_truth(dataset)
    classes = tuple(cfg.data.classes)
    eval_classes = [c for c in classes if c in ("Car", "Pedestrian", "Cyclist")]
    preds = inference.predict_split(cfg, model, device, dataset, detection_records=True)
    sampling = cfg.eval.sampling
    ap = evaluate(gt, {f: objects_to_arrays(o) for f, o in preds.detections.items()}, eval_classes,
                  sampling=sampling).to_json_dict()
    rec = preds.records
    depth = inference.depth_metrics(rec)
    by_distance, robustness = {}, None
    if rec is not None and len(rec.z_true):
        by_distance["combined"] = comp.mae_by_distance(rec.depth, rec.z_true)
        for j, name in enumerate(rec.branches):
            by_distance[name] = comp.mae_by_distance(rec.depths[:, j], rec.z_true)
        if "comp_center" in rec.branches:
            robustness = comp.robustness_table(rec.depth, rec.z_true, rec.y_glo, rec.y_true)

    branch_names = list(rec.branches if rec is not None else inference.BRANCHES_BASELINE)
    flip_fraction = {}
    for j, name in enumerate(branch_names[:4]):  # direct and the 3 keypoint branches (suppl. Table 2)
        flip_fraction[name] = {f: flip_and_score(preds, gt, classes, [j], f, seed, metric, sampling)
                             for f in FLIP_FRACTIONS}
    flip_count = {k: flip_and_score(preds, gt, classes, list(range(k)), 0.5, seed, metric, sampling)
                  for k in range(0, len(branch_names) + 1)}

    results_ab: dict = {}
    if ablations and cfg.model.complementary:
        variants = {
            "y: predicted horizon (gl.)": {},
            "y: fixed camera-height plane (fi.)": {"y_source": "fixed"},
            "y: ground-truth plane (gt.)": {"y_source": "plane"},
            "form: Eq. z_glo": {"comp_form": "z_glo"},
            "form: Eq. 15": {"comp_form": "eq15"},
            "form: Eq. 14": {},
        }
        cache: dict = {}
        for name, over in variants.items():
            key = tuple(sorted(over.items()))
            if key not in cache:
                p = preds if not over else inference.predict_split(cfg, model, device, dataset,
                                                                   decode_overrides=over)
                a = evaluate(gt, {f: objects_to_arrays(o) for f, o in p.detections.items()}, eval_classes,
                             sampling=sampling)
                cache[key] = {"ap": a.to_json_dict(), "depth": inference.depth_metrics(p.records)}
            results_ab[name] = cache[key]
    return AnalysisResult(depth=depth, by_distance=by_distance, robustness=robustness,
                          flip_fraction=flip_fraction, flip_count=flip_count, ablations=results_ab, ap=ap,
                          metric=metric)


# ---------------------------------------------------------------------------------------------------------
def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def format_markdown(res: AnalysisResult) -> str:
    """The study as Markdown tables (the report and ``docs/complementary.md`` use it)."""
    L: list[str] = []
    d = res.depth
    if d.get("objects"):
        L += ["### Depth branches at the ground-truth centres", "",
              f"{d['objects']} objects. MAE in metres; ESOP = share of objects whose error has the opposite sign "
              "to the direct depth's; CS = ESOP / MAE of the complementary (for the baseline: keypoint) centre "
              "branch.", "", "| branch | MAE (m) | ESOP vs direct (%) |", "|---|---|---|",
              f"| combined | {_fmt(d['combined_mae'])} | - |"]
        for k in d:
            if k.endswith("_mae") and k != "combined_mae" and k != "y_glo_mae":
                name = k[:-4]
                L.append(f"| {name} | {_fmt(d[k])} | {_fmt(d.get('esop_' + name))} |")
        L += ["", f"CS = {_fmt(d.get('cs'))}" + (f"; y_glo MAE = {d['y_glo_mae']:.3f} m" if "y_glo_mae" in d else ""),
              ""]
    if res.by_distance:
        bins = [b for b in next(iter(res.by_distance.values())) if b != "overall"]
        L += ["### Depth MAE by distance (m)", "", "| branch | " + " | ".join(bins) + " | all |",
              "|---" * (len(bins) + 2) + "|"]
        for name, tab in res.by_distance.items():
            L.append(f"| {name} | " + " | ".join(_fmt(tab[b]["mae"]) for b in bins) + f" | {_fmt(tab['overall']['mae'])} |")
        counts = next(iter(res.by_distance.values()))
        L += ["| objects | " + " | ".join(str(counts[b]["count"]) for b in bins) + f" | {counts['overall']['count']} |",
              ""]
    if res.robustness:
        bins = [b for b in res.robustness if b != "overall"]
        L += ["### Robustness: combined-depth MAE by y_glo error", "", "| y_glo error (m) | " + " | ".join(bins)
              + " | overall |", "|---" * (len(bins) + 2) + "|",
              "| share of objects (%) | " + " | ".join(_fmt(res.robustness[b]["share"]) for b in bins) + " | 100 |",
              "| depth MAE (m) | " + " | ".join(_fmt(res.robustness[b]["depth_mae"]) for b in bins)
              + f" | {_fmt(res.robustness['overall']['depth_mae'])} |", ""]
    L += [f"### Flip experiment ({res.metric.replace('/', ' ')} AP)", "",
          "Each flipped depth is reflected about the matched ground-truth depth, then the branches are "
          "re-combined with their predicted sigmas.", "",
          "| flipped branch | " + " | ".join(f"{int(f * 100)}%" for f in FLIP_FRACTIONS) + " |",
          "|---" * (len(FLIP_FRACTIONS) + 1) + "|"]
    for name, row in res.flip_fraction.items():
        L.append(f"| {name} | " + " | ".join(_fmt(row[f]) for f in FLIP_FRACTIONS) + " |")
    L += ["", "| flipped branches (50% of objects) | " + " | ".join(str(k) for k in res.flip_count) + " |",
          "|---" * (len(res.flip_count) + 1) + "|",
          "| AP | " + " | ".join(_fmt(v) for v in res.flip_count.values()) + " |", ""]
    if res.ablations:
        L += ["### Decode-time ablations (paper Tables 3 and 4)", "",
              f"| setting | {res.metric.replace('/', ' ')} AP | y MAE (m) | z_comp MAE (m) | ESOP (%) | CS |",
              "|---|---|---|---|---|---|"]
        for name, r in res.ablations.items():
            dd = r["depth"]
            L.append(f"| {name} | {_fmt(_ap_value(r['ap'], res.metric))} | {_fmt(dd.get('y_glo_mae'))} | "
                     f"{_fmt(dd.get('comp_center_mae'))} | {_fmt(dd.get('esop_comp_center'))} | {_fmt(dd.get('cs'))} |")
        L.append("")
    return "\n".join(L)


def plot_flip(res: AnalysisResult, path: Path) -> None:
    """A Fig. 2-like plot: AP against the share of flipped objects, one line per flipped branch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for name, row in res.flip_fraction.items():
        ax[0].plot([100 * f for f in row], list(row.values()), marker="o", label=name)
    ax[0].set_xlabel("flipped objects (%)")
    ax[0].set_ylabel(res.metric.replace("/", " ") + " AP")
    ax[0].legend(fontsize=8)
    ax[0].grid(alpha=0.3)
    ax[1].bar([str(k) for k in res.flip_count], list(res.flip_count.values()), color="tab:orange")
    ax[1].set_xlabel("number of flipped branches (50% of objects)")
    ax[1].grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
