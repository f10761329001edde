"""The paired protocol of the complementarity experiments (issue #12): warm start, fine-tuned arms, paired CIs.

Used by ``benchmarks/complementary.py`` (MonoFlex baseline vs the horizon-head control vs MonoCD) and
``benchmarks/table2.py`` (each host with and without the complementary depths). The steps:

1. **Data.** The synthetic KITTI-format benchmark (``kitti`` scene profile), generated once under ``work``;
   its val frames are split in two: ``valcheck`` (the first :data:`CHECK_FRAMES`, only for the warm start's
   stopping rule) and ``valtest`` (the rest: every reported number), so the rule never sees the test frames.
2. **Probe.** Seconds per training iteration of each network, measured here, at the start (the machine class
   varies 2-3x from week to week); the run sizes itself from it to the time budget.
3. **Warm start.** One shared host baseline trained in chunks; after each chunk its uncertainty-weighted
   merge (Eq. 2) is compared with each of its single branches on ``valcheck``. It stops at the first chunk at or
   after the planned length where the merge beats every branch, or at the cap (the run then says the
   criterion was not met). With one depth branch (MonoDLE, MonoCon hosts) the rule is vacuous and the planned
   length is used.
4. **Arms.** Each arm is fine-tuned from the warm start for the same number of iterations, with the same seeds
   and so the same data order (the sampler's order depends on the seed only); what the warm start lacks (the
   horizon head, the complementary sigmas) starts fresh (``solver.init_weights``). Several seeds per arm.
5. **Scores** on ``valtest``: per ground-truth object the depth of every branch and the merged one (read at the
   object's target centre), per frame the detections. Paired differences against the first arm with
   bootstrap 95 % intervals over objects (or frames, for AP) and seeds (:mod:`monocd.eval.stats`).
6. **Frame and seed inference** (issue #20; :func:`mean_inference`, :func:`depth_inference`,
   :func:`correlation_inference`): a frame's cars share its camera height, horizon fit and pitch, so within a
   seed the frames are resampled (``Scores.frame`` names every object's frame), and across trainings the
   per-seed paired differences give a t interval (S - 1 df); both come with the smallest detectable
   difference. ``compare_arms`` adds them (``by_frame_and_seed``) beside the object-level intervals, which
   only the earlier reports read.
"""

from __future__ import annotations

import json
import math
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from monocd.data.kitti import objects_to_arrays
from monocd.engine import build, inference
from monocd.engine.config import Config, load_config
from monocd.engine.trainer import train
from monocd.eval import stats
from monocd.eval.kitti import evaluate
from monocd.geometry import depth_ensemble

CHECK_FRAMES = 100  # val frames of the warm start's stopping rule (the rest are the test frames)
AP_KEYS = {"BEV AP@0.5": ("loose", "bev"), "3D AP@0.5": ("loose", "3d"), "BEV AP@0.7": ("strict", "bev"),
           "3D AP@0.7": ("strict", "3d")}
DIFFS = ("easy", "moderate", "hard")


def quiet(_msg: str) -> None:
    pass


def say(msg: str) -> None:
    """Progress lines, flushed (the benchmarks usually run with their output in a file)."""
    print(msg, flush=True)


@dataclass(frozen=True)
class Arm:
    name: str
    config: str  # a YAML under the repo
    overrides: tuple[str, ...] = ()
    stem: str = ""  # its run folders: <work>/<stem>_seed<k>


@dataclass
class Scores:
    """One trained model on ``valtest``: per object (N rows, the same objects in every model) and per frame."""

    branches: tuple[str, ...]
    z_true: np.ndarray  # [N]
    depth: np.ndarray  # [N] the merged depth
    depths: np.ndarray  # [N, n]
    sigmas: np.ndarray  # [N, n]
    frame: list[str]  # [N] the frame of every object (the resampling unit of the depth intervals)
    detections: dict  # frame id -> LabelArrays
    ap: dict  # the evaluator's JSON dict
    depth_metrics: dict
    extra: dict = field(default_factory=dict)  # per object: y_glo, y_true and the records' extras [N, ...]


# ---------------------------------------------------------------------------------------------------------
def prepare_data(cfg: Config) -> Path:
    """Generate the benchmark once (``build.ensure_data``) and write the ``valcheck`` / ``valtest`` splits."""
    root = build.ensure_data(cfg)
    sets = root / "ImageSets"
    val = (sets / f"{cfg.data.val_split}.txt").read_text().split()
    if len(val) <= CHECK_FRAMES:
        raise SystemExit(f"{sets / (cfg.data.val_split + '.txt')}: {len(val)} val frames, need more than "
                         f"{CHECK_FRAMES} (valcheck) + some to test on")
    for name, ids in (("valcheck", val[:CHECK_FRAMES]), ("valtest", val[CHECK_FRAMES:])):
        path = sets / f"{name}.txt"
        text = "\n".join(ids) + "\n"
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
    return root


def arm_config(arm: Arm, root: Path, common: list[str], extra: list[str] = ()) -> Config:
    return load_config(root / arm.config, [*common, *arm.overrides, *extra])


def probe(cfg: Config, work: Path, device: str, iterations: int = 6) -> float:
    """Seconds per training iteration of ``cfg`` here and now: two short trainings (2 and 2 + ``iterations``
    steps) into ``work``, the difference divided by ``iterations`` (start-up costs cancel)."""
    times = []
    for k, n in enumerate((2, 2 + iterations)):
        t = time.perf_counter()
        train(cfg, work / f"probe{k}", device=device, progress=False, log=quiet, stop_at=n)
        times.append(time.perf_counter() - t)
    return max((times[1] - times[0]) / iterations, 1e-3)


def _trained_to(out: Path) -> int:
    last = out / "last.pth"
    if not last.is_file():
        return 0
    return int(torch.load(last, map_location="cpu", weights_only=False)["iteration"])


def train_to(cfg: Config, out: Path, iterations: int, device: str, log=say) -> torch.nn.Module:
    """Train ``cfg`` into ``out`` until ``iterations`` in total, continuing a run already there (so a killed
    benchmark redoes only what it had not finished); returns the model."""
    done = _trained_to(out)
    res = train(cfg, out, resume=done > 0, device=device, progress=False, log=quiet, stop_at=iterations)
    if res.iterations != iterations:
        raise SystemExit(f"{out}: trained to {res.iterations} iterations, expected {iterations}")
    log(f"  {out.name}: {iterations} iterations (continued from {done})" if done else
        f"  {out.name}: {iterations} iterations")
    return res.model


def score(cfg: Config, model: torch.nn.Module, device: str, split: str = "valtest") -> Scores:
    """The depths at every ground-truth centre and the detections of ``model`` on ``split``."""
    dataset = build.build_dataset(cfg, split=split, train=False)
    preds = inference.predict_split(cfg, model, torch.device(device), dataset)
    gt = inference.read_ground_truth(dataset)
    dt = {f: objects_to_arrays(o) for f, o in preds.detections.items()}
    ap = evaluate(gt, dt, ["Car"], sampling=cfg.eval.sampling).to_json_dict()
    rec = preds.records
    return Scores(branches=tuple(rec.branches), z_true=rec.z_true, depth=rec.depth, depths=rec.depths,
                  sigmas=rec.sigmas, frame=list(rec.frame), detections=dt, ap=ap,
                  depth_metrics=inference.depth_metrics(rec),
                  extra={"y_glo": rec.y_glo, "y_true": rec.y_true, **rec.extra})


def merge_beats_branches(s: Scores) -> tuple[bool, dict]:
    """The warm start's rule: the merged depth's MAE below every single branch's (``s`` on valcheck)."""
    maes = {"merged": float(np.abs(s.depth - s.z_true).mean())}
    maes.update({b: float(np.abs(s.depths[:, j] - s.z_true).mean()) for j, b in enumerate(s.branches)})
    branch = [v for k, v in maes.items() if k != "merged"]
    return len(branch) > 1 and maes["merged"] < min(branch), maes


def warm_chunks(planned: int, parts: int = 4, extra: int = 2) -> tuple[int, int]:
    """``(chunk, cap)`` of a warm start planned at ``planned`` iterations: ``parts`` chunks reach the plan (the
    chunk rounded up, so that the check "at or after planned" falls on the plan's last chunk and not one chunk
    later) and at most ``extra`` chunks more are allowed while the criterion is not met."""
    chunk = max(1, math.ceil(planned / parts))
    return chunk, planned + extra * chunk


def warm_start(cfg: Config, out: Path, *, planned: int, chunk: int, cap: int, device: str, log=say) -> dict:
    """Train the shared baseline ``cfg`` into ``out`` in chunks until :func:`merge_beats_branches` holds at or
    after ``planned`` iterations (checked after every chunk from ``planned // 2`` on), or ``cap`` is reached."""
    saved = out / "warm_history.json"  # the checks so far, kept across restarts of the benchmark
    history = json.loads(saved.read_text()) if saved.is_file() else []
    done = _trained_to(out)
    it = 0
    met = False
    model = None
    while it < cap:
        it = min(cap, it + chunk)
        if it < done:  # passed before a restart (its check, if any, is in the saved history)
            h = next((h for h in history if h["iterations"] == it), None)
            if h and it >= planned and (h["met"] or len(h["mae"]) == 2):
                met = h["met"]
                break
            continue
        model = train_to(cfg, out, it, device, log)
        if it < planned // 2:
            continue
        ok, maes = merge_beats_branches(score(cfg, model, device, split="valcheck"))
        history = [h for h in history if h["iterations"] != it] + [{"iterations": it, "met": ok, "mae": maes}]
        out.mkdir(parents=True, exist_ok=True)
        saved.write_text(json.dumps(history))
        log(f"  warm start at {it}: merge {maes['merged']:.3f} m vs best branch "
            f"{min(v for k, v in maes.items() if k != 'merged'):.3f} m -> {'met' if ok else 'not met'}")
        single = len(maes) == 2
        if it >= planned and (ok or single):
            met = ok
            break
    return {"iterations": it, "criterion_met": met, "vacuous": len(history[-1]["mae"]) == 2 if history else True,
            "history": history, "checkpoint": str(out / "last.pth")}


def fine_tune(arm: Arm, root: Path, common: list[str], init: str, out: Path, iterations: int, seed: int,
              epochs: int, device: str, log=say) -> tuple[Config, torch.nn.Module]:
    cfg = arm_config(arm, root, common, [f"seed={seed}", f"solver.init_weights={init}", f"solver.epochs={epochs}"])
    return cfg, train_to(cfg, out, iterations, device, log)


def save_scores(s: Scores, path: Path) -> None:
    path.write_bytes(pickle.dumps(s))


def load_scores(path: Path) -> Scores:
    return pickle.loads(path.read_bytes())


# ---------------------------------------------------------------------------------------------------------
def ap_value(ap: dict, key: str, diff: str = "moderate") -> float:
    setting, metric = AP_KEYS[key]
    return float(ap["Car"][setting][metric]["R40"][diff])


def frame_ap(gt: dict, dets: list[dict], frames: list[str], idx: np.ndarray, key: str, sampling: str) -> list[float]:
    """AP (``key``, moderate) of each detection set on the frames ``idx`` (a resample, repeats allowed)."""
    setting, metric = AP_KEYS[key]
    g = {f"{k}": gt[frames[i]] for k, i in enumerate(idx)}
    out = []
    for d in dets:
        dd = {f"{k}": d[frames[i]] for k, i in enumerate(idx) if frames[i] in d}
        r = evaluate(g, dd, ["Car"], metrics=(metric,), settings=(setting,), sampling=sampling).to_json_dict()
        out.append(float(r["Car"][setting][metric]["R40"]["moderate"]))
    return out


def paired_ap_ci(gt: dict, arm_a: list[Scores], arm_b: list[Scores], key: str, *, n_boot: int, seed: int = 0,
                 sampling: str = "devkit") -> dict:
    """Interval of AP(a) - AP(b) (``key``, moderate), seeds paired by index: each replicate draws the seeds with
    replacement and one resample of the frames, shared by both arms and every drawn seed; the statistic is
    the mean over the drawn seeds of AP(a) - AP(b) on the resampled frames (a two-level frame bootstrap)."""
    frames = sorted(gt)
    S = len(arm_a)
    rng = np.random.default_rng(seed)
    full = np.arange(len(frames))
    est = np.mean([np.subtract(*frame_ap(gt, [a.detections, b.detections], frames, full, key, sampling))
                   for a, b in zip(arm_a, arm_b)])
    boot = np.empty(n_boot)
    for r in range(n_boot):
        seeds = rng.integers(0, S, size=S)
        idx = rng.integers(0, len(frames), size=len(frames))
        diffs = {}
        for s in set(seeds.tolist()):
            a, b = frame_ap(gt, [arm_a[s].detections, arm_b[s].detections], frames, idx, key, sampling)
            diffs[s] = a - b
        boot[r] = np.mean([diffs[s] for s in seeds])
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"estimate": float(est), "low": float(lo), "high": float(hi), "boot_sd": float(boot.std()),
            "level": 0.95, "n_boot": n_boot, "seeds": S, "frames": len(frames)}


def stack(arm: list[Scores], get) -> np.ndarray:
    return np.stack([get(s) for s in arm])  # [S, N]


def check_same_objects(arms: dict[str, list[Scores]]) -> None:
    ref = next(iter(arms.values()))[0]
    for name, runs in arms.items():
        for s in runs:
            if s.frame != ref.frame or not np.allclose(s.z_true, ref.z_true):
                raise SystemExit(f"{name}: scored on other objects than {next(iter(arms))} (pairing broken)")


def merged(s: Scores, branches: tuple[str, ...]) -> np.ndarray:
    """Eq. 2 over a subset of the branches, with the model's own sigmas ``[N]``."""
    cols = [s.branches.index(b) for b in branches]
    z, _ = depth_ensemble(torch.as_tensor(s.depths[:, cols]), torch.as_tensor(s.sigmas[:, cols]))
    return z.numpy()


def correlation_ci(x: np.ndarray, y: np.ndarray, *, n_boot: int, seed: int = 0) -> dict:
    """Mean over seeds of the Pearson correlation of ``x [S, N]`` and ``y [S, N]``, objects resampled (shared)."""
    rng = np.random.default_rng(seed)

    def corr(idx):
        a, b = x[:, idx] - x[:, idx].mean(1, keepdims=True), y[:, idx] - y[:, idx].mean(1, keepdims=True)  # [S, n]
        den = np.sqrt((a * a).sum(1) * (b * b).sum(1))
        return float(np.mean((a * b).sum(1) / den)) if (den > 0).all() else math.nan  # a constant resample: nan

    n = x.shape[1]
    boot = np.array([corr(rng.integers(0, n, size=n)) for _ in range(n_boot)])
    lo, hi = np.nanquantile(boot, [0.025, 0.975])
    return {"estimate": corr(np.arange(n)), "low": float(lo), "high": float(hi), "n_boot": n_boot}


def within_model(arm: list[Scores], *, n_boot: int) -> dict:
    """Inside one arm: ESOP and error correlation of the complementary vs the keypoint (and direct) depths, and
    the merge's gain from the complementary branches (all branches vs the host's own), with intervals."""
    b = arm[0].branches
    z = stack(arm, lambda s: s.z_true)
    err = {name: stack(arm, lambda s, j=j: s.depths[:, j]) - z for j, name in enumerate(b)}
    out: dict = {}
    pairs = [("comp_center", "key_center"), ("comp_center", "direct"), ("key_center", "direct")]
    for p, q in pairs:
        if p in err and q in err:
            opposite = 100.0 * (np.sign(err[p]) != np.sign(err[q]))  # [S, N]
            out[f"esop {p} vs {q}"] = stats.two_level_ci(opposite, shared_objects=True, n_boot=n_boot)
            out[f"corr {p} vs {q}"] = correlation_ci(err[p], err[q], n_boot=min(n_boot, 500))
    comp = tuple(x for x in b if x.startswith("comp_"))
    if comp:
        host = tuple(x for x in b if not x.startswith("comp_"))
        z_all = stack(arm, lambda s: merged(s, b))
        z_host = stack(arm, lambda s: merged(s, host))
        out["merge all vs host branches"] = stats.compare_depths(z, z_all, z_host, n_boot=n_boot)
        out["merge check"] = float(np.abs(z_all - stack(arm, lambda s: s.depth)).max())
    return out


def compare_arms(gt: dict, arms: dict[str, list[Scores]], *, n_boot: int, n_boot_ap: int, sampling: str,
                 log=say) -> dict:
    """Each arm against the first: paired depth metrics over objects x seeds and AP over frames x seeds."""
    check_same_objects(arms)
    names = list(arms)
    base = arms[names[0]]
    z = stack(base, lambda s: s.z_true)
    out = {}
    for name in names[1:]:
        t = time.time()
        a = arms[name]
        res = stats.compare_depths(z, stack(a, lambda s: s.depth), stack(base, lambda s: s.depth), n_boot=n_boot)
        # the intervals above resample objects (kept for the reports that read them); these resample frames
        # and seeds (issue #20)
        res["by_frame_and_seed"] = depth_inference(z, stack(a, lambda s: s.depth), stack(base, lambda s: s.depth),
                                                   base[0].frame, n_boot=n_boot)
        for key in ("BEV AP@0.5", "3D AP@0.5"):
            res[key.replace(" ", "_")] = paired_ap_ci(gt, a, base, key, n_boot=n_boot_ap, sampling=sampling)
        out[name] = res
        log(f"  paired intervals {name} vs {names[0]}: {time.time() - t:.0f} s")
    return out


def summary(arm: list[Scores]) -> dict:
    """Mean over seeds (and the per-seed values) of the AP and depth numbers of one arm."""
    out: dict = {"seeds": len(arm), "ap": {}, "depth": {}}
    for key in AP_KEYS:
        for d in DIFFS:
            v = [ap_value(s.ap, key, d) for s in arm]
            out["ap"][f"{key} {d}"] = {"mean": float(np.mean(v)), "per_seed": v}
    for k in arm[0].depth_metrics:
        v = [s.depth_metrics.get(k, math.nan) for s in arm]
        out["depth"][k] = {"mean": float(np.mean(v)), "per_seed": v}
    for t in stats.SHARE_THRESHOLDS:
        v = [float(100 * (np.abs(s.depth - s.z_true) / s.z_true < t).mean()) for s in arm]
        out["depth"][f"share_within_{round(t * 100)}pct"] = {"mean": float(np.mean(v)), "per_seed": v}
    return out


# --- frame- and seed-level inference (issue #20): the frame is the resampling unit within a seed (its cars
# share the camera height, the horizon fit and the pitch), the seed the unit across trainings ----------------
def mean_inference(d: np.ndarray, frames, *, n_boot: int, seed: int = 0) -> dict:
    """Inference on the mean of per-object values ``d [S, N]`` (S seeds on the same N objects, e.g. paired
    differences), three ways side by side:

    - ``frame``: the frame bootstrap (:func:`stats.cluster_ci`; one frame resample shared by every seed);
    - ``seed``: the t interval of the S per-seed means (S - 1 degrees of freedom; ``None`` for one seed);
    - ``sdd_seed`` / ``sdd_frame``: the smallest difference detectable (two-sided 5 %, 80 % power) from the
      seed-level standard error (t with S - 1 df) and from the frame-level one of the seed-averaged values
      (:func:`stats.cluster_se`, t with F - 1 df);
    - ``object_level_comparison``: the standard error and detectable difference if the objects were
      independent (too narrow: kept only to show how much the clustering matters).
    """
    arr = np.atleast_2d(np.asarray(d, dtype=np.float64))  # [S, N]
    S = arr.shape[0]
    pooled = arr.mean(axis=0)  # [N] the seed-averaged values
    frame = stats.cluster_ci(arr, frames, n_boot=n_boot, seed=seed)
    frame_se = stats.cluster_se(pooled, frames)
    out = {"estimate": float(arr.mean()), "frame": {**frame, "se": frame_se}, "seed": None, "sdd_seed": math.nan,
           "sdd_frame": stats.detectable_difference(frame_se, df=frame["clusters"] - 1)
           if frame["clusters"] > 1 else math.nan}
    if S >= 2:
        t = stats.t_interval(arr.mean(axis=1))
        out["seed"] = {**t, "per_seed": [float(v) for v in arr.mean(axis=1)]}
        out["sdd_seed"] = stats.detectable_difference(t["se"], df=S - 1)
    ose = stats.object_se(pooled)
    out["object_level_comparison"] = {"se": ose, "sdd": stats.detectable_difference(ose)}
    return out


def depth_inference(z_true, z_a, z_b, frames, *, n_boot: int, seed: int = 0) -> dict:
    """:func:`mean_inference` of every depth metric of arm a minus arm b (``[S, N]`` depths of the same
    objects; ``mae_m``, ``share_5pct``, ``share_10pct`` as in :func:`stats.depth_differences`)."""
    diffs = stats.depth_differences(z_true, z_a, z_b)
    return {name: mean_inference(d, frames, n_boot=n_boot, seed=seed + j) for j, (name, d) in enumerate(diffs.items())}


def opposite_signs(e_a: np.ndarray, e_b: np.ndarray) -> np.ndarray:
    """100 x [the two errors have strictly opposite signs], per object (the mean is ESOP, ``eval.complementarity``)."""
    return 100.0 * (np.asarray(e_a) * np.asarray(e_b) < 0)


def correlation_inference(x: np.ndarray, y: np.ndarray, frames, *, n_boot: int, seed: int = 0) -> dict:
    """Pearson and Spearman correlation of ``x`` and ``y [S, N]`` (e.g. two branches' errors): per seed with
    its frame-bootstrap interval (:func:`stats.correlation_cluster_ci`), their mean over seeds and, with
    two or more seeds, the t interval of the per-seed values."""
    x, y = np.atleast_2d(x), np.atleast_2d(y)
    out = {}
    for method in ("pearson", "spearman"):
        per = [stats.correlation_cluster_ci(x[s], y[s], frames, method=method, n_boot=n_boot, seed=seed)
               for s in range(len(x))]
        v = np.array([c["estimate"] for c in per])
        out[method] = {"estimate": float(v.mean()), "per_seed": per,
                       "seed": stats.t_interval(v) if len(v) >= 2 else None}
    return out


def inference_text(m: dict, digits: int = 3, signed: bool = True) -> tuple[str, str, str]:
    """(frame-bootstrap interval, seed-level t interval, detectable differences) of a :func:`mean_inference`."""
    f = m["frame"]
    frame = ci_text({"estimate": m["estimate"], "low": f["low"], "high": f["high"]}, digits, signed=signed)
    seed = ci_text(m["seed"], digits, signed=signed) if m["seed"] else "-"
    sdd = f"{m['sdd_seed']:.{digits}f} / {m['sdd_frame']:.{digits}f}"
    return frame, seed, sdd


# ---------------------------------------------------------------------------------------------------------
def ci_text(c: dict, digits: int = 2, unit: str = "", signed: bool = True) -> str:
    f = "+" if signed else ""
    return f"{c['estimate']:{f}.{digits}f}{unit} [{c['low']:{f}.{digits}f}, {c['high']:{f}.{digits}f}]"


def verdict(c: dict, better: str) -> str:
    """What an interval says, without a seed-level verdict (issue #20): ``better`` ("lower" / "higher") is the
    good direction of the difference (arm minus baseline). The interval is the two-level bootstrap of these
    runs, so it is conditional on them; an interval containing 0 is reported with the smallest difference it
    could have detected at 80 % power (``stats.detectable_difference`` of its bootstrap sd)."""
    sd = c.get("boot_sd")
    reach = f"; untested below about {stats.detectable_difference(sd):.3g}" if sd is not None else ""
    if c["low"] <= 0 <= c["high"]:
        return "interval includes 0" + reach
    good = c["high"] < 0 if better == "lower" else c["low"] > 0
    return ("interval excludes 0, " + ("better" if good else "worse") + " in these runs (no seed-level verdict)")


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1, default=float))


#: The longest a benchmark command may be planned for (minutes): every long command stays within 90 minutes.
BUDGET_CEILING_MIN = 90.0


def check_budget(budget_min: float) -> None:
    """Refuse a ``--budget-min`` above :data:`BUDGET_CEILING_MIN` before anything runs."""
    if budget_min > BUDGET_CEILING_MIN:
        raise SystemExit(f"--budget-min {budget_min}: the ceiling is {BUDGET_CEILING_MIN:.0f} min")


def plan(budget_s: float, rates: dict[str, float], eval_s: float, arms: int, seeds: int, share_warm: float = 0.35,
         reserve: float = 0.12) -> dict:
    """Split ``budget_s`` into warm-start and per-arm iterations: ``rates`` = seconds per iteration of the
    warm-start network (``"warm"``) and of each arm (by name); ``eval_s`` = scoring one model. A ``reserve``
    share of the budget is kept for the statistics, a late warm-start chunk and the machine's drift."""
    scoring = eval_s * (arms * seeds + 4)
    train_s = budget_s * (1 - reserve) - scoring
    if train_s <= 0:
        raise SystemExit(f"a budget of {budget_s / 60:.0f} min leaves no time to train (scoring alone "
                         f"{scoring / 60:.0f} min): raise --budget-min")
    warm = int(share_warm * train_s / rates["warm"])
    per_arm_s = (1 - share_warm) * train_s / seeds
    arm_rates = [v for k, v in rates.items() if k != "warm"]
    fine = int(per_arm_s / sum(arm_rates))
    return {"warm_iterations": warm, "fine_iterations": fine, "expected_s": budget_s * (1 - reserve)}


def add_common_arguments(p, *, work: str, out: str) -> None:
    """The command-line options both experiment scripts share (``--work`` / ``--out``: their defaults)."""
    p.add_argument("--device", default="cpu")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--budget-min", type=float, default=80.0, help="the whole command's time budget (minutes)")
    p.add_argument("--ap-boot", type=int, default=300, help="bootstrap replicates of the AP intervals")
    p.add_argument("--work", default=work, help="folder for data and runs")
    p.add_argument("--out", default=out, help="the Markdown report")
    p.add_argument("--json", default=None, help="every number as JSON (default: next to --out)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and a few steps (CI)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--from-json", default=None, help="only rewrite the report from a saved results JSON")


def write_report(out: Path, text: str) -> None:
    """Write a Markdown report, with the human-written reading (``<out>.reading.md``, kept across reruns) in
    place of its ``READING_PLACEHOLDER``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    reading = out.with_suffix(".reading.md")
    if reading.is_file():
        text = text.replace("READING_PLACEHOLDER", reading.read_text().strip())
    out.write_text(text)
