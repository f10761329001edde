"""A pre-registered test of the complementary depths against the horizon-only control (issue #20).

    python benchmarks/preregistered.py                  # CPU, sized to --budget-min (default 85, at most 90)
    python benchmarks/preregistered.py --smoke          # tiny sizes, seconds (CI)
    python benchmarks/preregistered.py --report-only    # rewrite the report from the per-object npz + the plan

The plan (primary endpoint, arms, seeds, iterations, analysis, decision rule, the expected smallest
detectable difference, the date and the command) is written to ``docs/results/preregistered.plan.md`` and
into the results JSON BEFORE any training starts; a later run with a different plan is refused unless
``--replan`` (a restarted run with the same design continues under its saved plan).

Design. Primary endpoint: the merged depth MAE on the ``valtest`` cars, MonoCD minus the horizon-only
control (``model.horizon_only=true``: the horizon head trained, no complementary depths). Shared start: the
warm MonoFlex start (``protocol.warm_start``), then the control's recipe for :data:`SHARED_ITERATIONS`, so
the horizon head is trained and only the complementary sigmas are fresh in the MonoCD arm; both arms are
continued from it with :data:`SEEDS` paired seeds (the same data order per seed), the same iterations and
recipe. A second probe after the shared start re-measures the seconds per iteration: if the plan no longer
fits the budget, the arms' iterations are cut (never the seeds) and the cut is recorded.

Analysis (``benchmarks/protocol.py``): per seed the paired per-car differences; the frame bootstrap (frames
resampled, shared by the seeds) and the seed-level t interval (S - 1 df) side by side; smallest detectable
differences from both standard errors. Exploratory: the host 4-branch merge of MonoCD vs the control's, ESOP
(complementary vs keypoint, complementary vs direct), the error correlation (Pearson and Spearman with frame
intervals), BEV AP@0.5 (frame x seed bootstrap). Every per-car number is saved to
``docs/results/preregistered_objects.npz`` (float32); ``--report-only`` recomputes the report from it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import protocol as P  # noqa: E402  (benchmarks/protocol.py)
from complementary import BASELINE, CONTROL, MONOCD, SMOKE  # noqa: E402
from machine import machine_info  # noqa: E402

from monocd.engine import build, inference  # noqa: E402
from monocd.eval import stats  # noqa: E402

ARMS = {"control": CONTROL, "monocd": MONOCD}  # npz key -> arm; the primary difference is monocd - control
SEEDS = 5
SHARED_ITERATIONS = 150
BUDGET_CEILING_MIN = P.BUDGET_CEILING_MIN
SEED_BASE = 2000
PRIMARY = "merged depth MAE (m) on the valtest cars, MonoCD minus the horizon-only control"
DECISION_RULE = (
    "MonoCD is declared better on the primary endpoint when the upper ends of BOTH 95 % intervals of "
    "MonoCD - control (the seed-level t interval, S - 1 df, and the frame bootstrap) are below 0; worse when "
    "both lower ends are above 0; otherwise no detectable difference (then the estimate is read against the "
    "smallest detectable differences, not as evidence of no effect). Everything else is exploratory.")
ANALYSIS = (
    "per seed the paired per-car differences |z_MonoCD - z| - |z_control - z| (same cars, same frames, same "
    "seed and data order); frame bootstrap ({n_boot} replicates, the frames resampled once per replicate for every "
    "seed) and the t interval of the S per-seed means; smallest detectable difference (two-sided 5 %, 80 % "
    "power) from the seed-level se (t, S - 1 df) and from the frame-level se (t, F - 1 df)")
EXPLORATORY = ("share of cars within 5 % / 10 % of z (same analysis)",
               "host 4-branch merge (direct + 3 keypoint depths, the model's own sigmas) of MonoCD minus the "
               "control's merge: does training the complementary depths hurt the host branches?",
               "ESOP complementary vs keypoint and complementary vs direct inside MonoCD (frame / seed intervals)",
               "error correlation complementary vs keypoint (Pearson and Spearman, frame intervals per seed)",
               "BEV AP@0.5 moderate, MonoCD minus control (frame x seed bootstrap)",
               "per-branch depth MAE, y_glo and H errors of each arm",
               "error-source decomposition of the MonoCD arm, every seed (each input of the depth branches replaced "
               "by its ground truth): what drives the keypoint / complementary error correlation")
DECOMPOSITION_COST = 1.5  # scoring cost per model with the MonoCD arm's decomposition (one more pass), for the plan
DECOMPOSITION_BOOT = 300


def say(msg: str) -> None:
    print(f"[prereg] {msg}", flush=True)


# --- the plan ----------------------------------------------------------------------------------------------
def design(args: argparse.Namespace) -> dict:
    """The part of the plan fixed before any measurement (a restarted run must have the same)."""
    return {"primary_endpoint": PRIMARY,
            "arms": {k: {"name": a.name, "config": a.config, "overrides": list(a.overrides)} for k, a in ARMS.items()},
            "shared_start": {"warm": {"name": BASELINE.name, "config": BASELINE.config, "seed": 1000},
                             "then": f"the control's recipe for {shared_iterations(args)} iterations (seed 1500)"},
            "seeds": [SEED_BASE + k for k in range(args.seeds)], "analysis": ANALYSIS.format(n_boot=n_boot(args.smoke)),
            "decision_rule": DECISION_RULE, "exploratory": list(EXPLORATORY), "budget_min": args.budget_min,
            "smoke": bool(args.smoke), "overrides": list(args.overrides)}


def n_boot(smoke: bool) -> int:
    """Bootstrap replicates of the depth intervals."""
    return 200 if smoke else 2000


def shared_iterations(args: argparse.Namespace) -> int:
    return 2 if args.smoke else SHARED_ITERATIONS


def expected_sdd(prior: Path, seeds: int) -> dict:
    """A rough smallest detectable difference of the primary endpoint, from the earlier 2-seed run
    (``docs/results/complementary.json``: other iterations, object-level intervals): the sd of its per-seed
    MonoCD - control MAE differences (1 df) scaled to ``seeds`` seeds, and its bootstrap sd."""
    if not prior.is_file():
        return {"source": None, "note": "no earlier run to estimate it from"}
    r = json.loads(prior.read_text())
    try:
        a = np.array(r["arms"][MONOCD.name]["depth"]["combined_mae"]["per_seed"])
        b = np.array(r["arms"][CONTROL.name]["depth"]["combined_mae"]["per_seed"])
        boot_sd = float(r["paired_vs_control"][MONOCD.name]["mae_m"]["boot_sd"])
    except KeyError as e:
        return {"source": str(prior), "note": f"missing {e}"}
    out = {"source": str(prior.relative_to(ROOT)) if prior.is_relative_to(ROOT) else str(prior), "prior_seeds": len(a), "prior_boot_sd_m": boot_sd,
           "sdd_from_prior_boot_sd_m": stats.detectable_difference(boot_sd),
           "note": "rough: another run length; its interval resampled objects (too narrow for frame clustering)"}
    if len(a) >= 2:
        sd = float(np.std(a - b, ddof=1))
        out["prior_seed_sd_m"] = sd
        out["sdd_seed_expected_m"] = stats.detectable_difference(sd / math.sqrt(seeds), df=seeds - 1)
    return out


def plan_markdown(plan: dict) -> str:
    d = plan["design"]
    L = ["# Pre-registered plan: the complementary depths against the horizon-only control", "",
         f"Registered {plan['date']} by `{plan['command']}`, before any training of the experiment (only the "
         "timing probe had run). The report (`preregistered.md`) refers to this file; a run with a different "
         "plan refuses to overwrite it (`--replan`).", "",
         f"- **Primary endpoint**: {d['primary_endpoint']}.",
         "- **Arms**: " + "; ".join(f"{a['name']} (`{a['config']}` {' '.join(a['overrides'])})".replace(" )", ")")
                                     for a in d["arms"].values()) + ".",
         f"- **Shared start**: the warm MonoFlex start (`{d['shared_start']['warm']['config']}`, seed 1000, planned "
         f"{plan['warm_iterations']} iterations, stopping rule of `protocol.warm_start`), then "
         f"{d['shared_start']['then']}; both arms continue from it.",
         f"- **Seeds**: {len(d['seeds'])} paired seeds {d['seeds']} (the same data order in both arms).",
         f"- **Iterations per arm**: {plan['fine_iterations']} (cut only if the mid-run probe says the budget no "
         "longer allows it; never the seeds).",
         f"- **Analysis**: {d['analysis']}.", f"- **Decision rule**: {d['decision_rule']}",
         "- **Exploratory** (no decision): " + "; ".join(d["exploratory"]) + ".",
         f"- **Budget**: {d['budget_min']} min; probe: " + ", ".join(f"{k} {v:.3f} s/it" for k, v in plan["probe"]["rates"].items())
         + f", scoring {plan['probe']['scoring_s']:.0f} s per model.",
         "- **Expected smallest detectable difference** (primary): " + sdd_text(plan["expected_sdd"]) + ".", "",
         "```json", json.dumps(plan, indent=1, sort_keys=True, default=float), "```", ""]
    return "\n".join(L)


def sdd_text(e: dict) -> str:
    if "sdd_seed_expected_m" in e:
        return (f"about {e['sdd_seed_expected_m']:.3f} m at the seed level (the per-seed sd {e['prior_seed_sd_m']:.3f} m "
                f"of {e['source']}, {e['prior_seeds']} seeds) and {e['sdd_from_prior_boot_sd_m']:.3f} m from its "
                f"bootstrap sd; {e['note']}")
    return e.get("note", "not estimated")


def read_plan(path: Path) -> dict | None:
    if not path.is_file():
        return None
    m = re.search(r"```json\n(.*?)\n```", path.read_text(), re.S)
    if not m:
        raise SystemExit(f"{path}: no ```json block with the plan (was it edited by hand?)")
    try:
        return json.loads(m.group(1))
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path}: line {e.lineno} of its json block: {e.msg}") from e


def register(path: Path, make, args: argparse.Namespace, results: Path | None = None) -> dict:
    """The plan of this run: the saved one when its design is this run's (a restarted run continues), a new
    one (``make()``, written before anything trains, to ``path`` and as the only entry of the ``results``
    JSON) when none is saved or with ``--replan``; a saved plan with another design is refused."""
    saved = read_plan(path)
    want = json.loads(json.dumps(design(args), default=float))
    if saved is not None and not args.replan:
        if saved["design"] != want:
            diff = sorted(k for k in set(want) | set(saved["design"]) if want.get(k) != saved["design"].get(k))
            raise SystemExit(f"{path}: a plan with another design is registered (differs in: {', '.join(diff)}); "
                             "rerun with the registered options, or pass --replan to register a new plan")
        say(f"continuing under the plan registered {saved['date']} ({path})")
        return saved
    plan = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(plan_markdown(plan))
    if results is not None:  # replaced by the full results when the run ends
        P.write_json(results, {"plan": plan, "plan_file": str(path), "status": "registered; the run has not ended"})
    say(f"plan registered: {path}")
    return plan


def mid_run_cut(planned: int, rate: float, remaining_s: float, *, seeds: int, arms: int, eval_s: float) -> dict:
    """The arms' iterations after the mid-run probe: ``planned`` if ``seeds x arms`` trainings of it at ``rate``
    s/iteration plus their scoring fit ``remaining_s``, else as many as fit (at least 1); never more."""
    train_s = remaining_s - eval_s * seeds * arms
    fit = int(train_s / (seeds * arms * rate)) if train_s > 0 else 0
    used = max(1, min(planned, fit))
    return {"planned": planned, "used": used, "cut": used < planned, "rate_s": rate, "remaining_s": remaining_s}


# --- the run -----------------------------------------------------------------------------------------------
def paths(args: argparse.Namespace) -> dict[str, Path]:
    out = Path(args.out)
    return {"out": out, "json": Path(args.json) if args.json else out.with_suffix(".json"),
            "plan": Path(args.plan_file) if args.plan_file else out.with_suffix(".plan.md"),
            "npz": Path(args.npz) if args.npz else out.with_name(out.stem + "_objects.npz")}


def run(args: argparse.Namespace, where: dict[str, Path]) -> None:
    t0 = time.time()
    P.check_budget(args.budget_min)
    if args.seeds < 2:
        raise SystemExit(f"--seeds {args.seeds}: the seed-level interval needs at least 2")
    work = Path(args.work)
    common = [f"data.root={work / 'data'}", *(SMOKE if args.smoke else []), *args.overrides]
    warm_cfg0 = P.arm_config(BASELINE, ROOT, common)
    P.prepare_data(warm_cfg0)
    train_frames = len(build.build_dataset(warm_cfg0, split=warm_cfg0.data.train_split, train=True))
    ipe = train_frames // warm_cfg0.solver.batch_size
    shared_n = shared_iterations(args)

    def make() -> dict:  # probe 1, then the plan (nothing of the experiment trained yet)
        if args.smoke:
            rates, eval_s = {"warm": 1.0, "arm": 1.0}, 0.0
            warm_n, fine_n = 2, 2
        else:
            rates = {"warm": P.probe(warm_cfg0, work / "probe" / "warm", args.device),
                     "arm": P.probe(P.arm_config(MONOCD, ROOT, common), work / "probe" / "arm", args.device)}
            t = time.time()
            P.score(warm_cfg0, build.build_model(warm_cfg0), args.device, split="valcheck")
            eval_s = (time.time() - t) * (len(build.build_dataset(warm_cfg0, split="valtest", train=False).ids)
                                          / P.CHECK_FRAMES)
            left = args.budget_min * 60 - (time.time() - t0) - shared_n * rates["arm"]
            p = P.plan(left, {"warm": rates["warm"], "control": rates["arm"], "monocd": rates["arm"]},
                       eval_s * DECOMPOSITION_COST, len(ARMS), args.seeds)
            warm_n, fine_n = p["warm_iterations"], p["fine_iterations"]
        return {"design": design(args), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "command": " ".join(["python", "benchmarks/preregistered.py", *(args.argv or [])]),
                "probe": {"rates": rates, "scoring_s": eval_s, "seconds_at_plan": time.time() - t0},
                "warm_iterations": warm_n, "shared_iterations": shared_n, "fine_iterations": fine_n,
                "expected_sdd": expected_sdd(ROOT / "docs/results/complementary.json", args.seeds)}

    plan = register(where["plan"], make, args, where["json"])
    warm_n, fine_n = plan["warm_iterations"], plan["fine_iterations"]
    chunk, cap = P.warm_chunks(warm_n) if not args.smoke else (warm_n, warm_n)
    epochs = math.ceil((cap + shared_n + fine_n) / ipe) + 1
    say(json.dumps({"warm": warm_n, "shared": shared_n, "fine": fine_n, "seeds": args.seeds, "epochs": epochs}))

    # the shared start: warm MonoFlex, then the control's recipe
    warm_cfg = P.arm_config(BASELINE, ROOT, common, [f"solver.epochs={epochs}", "seed=1000"])
    if args.smoke:  # seconds: the warm start's stopping rule (scoring 100 frames) is exercised by complementary.py's
        P.train_to(warm_cfg, work / "warm", warm_n, args.device)
        warm = {"iterations": warm_n, "criterion_met": False, "vacuous": True, "history": [],
                "checkpoint": str(work / "warm" / "last.pth"), "smoke": "no stopping-rule check"}
    else:
        warm = P.warm_start(warm_cfg, work / "warm", planned=warm_n, chunk=chunk, cap=cap, device=args.device)
    shared_cfg = P.arm_config(CONTROL, ROOT, common, [f"solver.epochs={epochs}", "seed=1500",
                                                      f"solver.init_weights={warm['checkpoint']}"])
    P.train_to(shared_cfg, work / "shared", shared_n, args.device)
    init = str(work / "shared" / "last.pth")

    # probe 2 (after the shared start): if the machine got slower, cut the arms' iterations, never the seeds
    mid_file = work / "mid_probe.json"  # a restarted run keeps its mid-run probe (and so its arms' length)
    if mid_file.is_file() and not args.smoke:
        mid = json.loads(mid_file.read_text())
    elif args.smoke:
        mid = {"rate_s": None, "skipped": "smoke"} | mid_run_cut(fine_n, 1.0, 1e9, seeds=args.seeds,
                                                                 arms=len(ARMS), eval_s=0.0)
    else:
        rate = P.probe(P.arm_config(MONOCD, ROOT, common), work / "probe_mid", args.device)
        remaining = args.budget_min * 60 * (1 - 0.12) - (time.time() - t0)  # protocol.plan's reserve kept
        mid = mid_run_cut(fine_n, rate, remaining, seeds=args.seeds, arms=len(ARMS),
                          eval_s=plan["probe"]["scoring_s"] * DECOMPOSITION_COST)
        mid["measured_rate_s"] = rate
        mid["slower_than_probe_1"] = rate / plan["probe"]["rates"]["arm"]
        mid_file.write_text(json.dumps(mid))
    fine_used = mid["used"]
    say(f"mid-run probe: {mid}")
    # a mid-run probe set aside by hand (the run stopped and restarted from its saved start), kept for the report
    superseded = work / "mid_probe_superseded.json"
    superseded = json.loads(superseded.read_text()) if superseded.is_file() else None

    scores: dict[str, list[P.Scores]] = {}
    decomposition: list[dict] = []  # the MonoCD arm's, per seed
    for key, arm in ARMS.items():
        scores[key] = []
        for k in range(args.seeds):
            out = work / f"{arm.stem}_seed{k}"
            cfg, model = P.fine_tune(arm, ROOT, common, init, out, fine_used, SEED_BASE + k, epochs, args.device)
            cached = out / "scores.pkl"
            if cached.is_file() and cached.stat().st_mtime >= (out / "last.pth").stat().st_mtime:
                s = P.load_scores(cached)
            else:
                s = P.score(cfg, model, args.device)
                P.save_scores(s, cached)
            scores[key].append(s)
            if key == "monocd":
                decomposition.append(decompose(cfg, model, args.device, out / "decomposition.json",
                                               n_boot=20 if args.smoke else DECOMPOSITION_BOOT, seed=k))
    P.check_same_objects(scores)
    gt = inference.read_ground_truth(build.build_dataset(warm_cfg0, split="valtest", train=False))
    t = time.time()
    ap = {"per_seed": {key: {name: [P.ap_value(s.ap, name) for s in runs] for name in P.AP_KEYS}
                       for key, runs in scores.items()},
          "BEV AP@0.5 monocd - control": P.paired_ap_ci(gt, scores["monocd"], scores["control"], "BEV AP@0.5",
                                                         n_boot=20 if args.smoke else args.ap_boot,
                                                         sampling=warm_cfg0.eval.sampling)}
    meta = {"plan_file": str(where["plan"]), "plan": plan, "machine": machine_info(args.device),
            "dataset": {"frames": warm_cfg0.data.synthetic_frames, "size": list(warm_cfg0.data.synthetic_size),
                        "profile": warm_cfg0.data.synthetic_profile, "train_frames": train_frames,
                        "valcheck_frames": P.CHECK_FRAMES, "valtest_frames": len(gt)},
            "warm_start": warm, "shared_iterations": shared_n, "mid_probe": mid, "fine_iterations": fine_used,
            "superseded_mid_probe": superseded,
            "seeds": [SEED_BASE + k for k in range(args.seeds)], "ap": ap, "ap_s": time.time() - t,
            "decomposition": decomposition, "power": power_excerpt(ROOT / "docs/results/oracle.json", args.seeds),
            "seconds": time.time() - t0, "smoke": bool(args.smoke)}
    save_objects(where["npz"], scores, meta)


def power_excerpt(path: Path, seeds: int) -> dict:
    """The simulated power at ``seeds`` seeds (``benchmarks/oracle.py``'s JSON), copied into the run's meta so
    that the report stands on the npz alone."""
    if not path.is_file():
        return {"source": None}
    r = json.loads(path.read_text())
    pw = r.get("power", {})
    row = pw.get("power", {}).get(str(seeds))
    return {"source": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
            "effects_relative": pw.get("effects"), "power": row, "replicates": pw.get("replicates"),
            "paper_gains_relative": r.get("paper_gains_relative"), "seeds": seeds}


def decompose(cfg, model, device: str, cached: Path, *, n_boot: int, seed: int) -> dict:
    """The error-source decomposition (:func:`monocd.engine.analysis.depth_error_sources`) of one trained model on
    the ``valtest`` cars, cached next to its checkpoint."""
    if cached.is_file() and cached.stat().st_mtime >= (cached.parent / "last.pth").stat().st_mtime:
        return json.loads(cached.read_text())
    import torch

    from monocd.engine import analysis

    t = time.time()
    dataset = build.build_dataset(cfg, split="valtest", train=False)
    d = analysis.depth_error_sources(cfg, model, torch.device(device), dataset, n_boot=n_boot, seed=seed)
    d = json.loads(json.dumps(d.get("decomposition", {}), default=float))
    d["seconds"] = time.time() - t
    cached.write_text(json.dumps(d))
    say(f"decomposition {cached.parent.name}: {d['seconds']:.0f} s")
    return d


# --- per-object results ------------------------------------------------------------------------------------
def save_objects(path: Path, scores: dict[str, list[P.Scores]], meta: dict) -> None:
    """Every car of every arm and seed, float32 (``[S, N, ...]`` per arm), and the run's meta as JSON."""
    ref = next(iter(scores.values()))[0]
    frames, inv = np.unique(np.array(ref.frame), return_inverse=True)
    f32 = np.float32
    out = {"frame_names": frames, "frame": inv.astype(np.int32), "z_true": ref.z_true.astype(f32),
           "location_true": ref.extra["location_true"].astype(f32), "dims_true": ref.extra["dims_true"].astype(f32),
           "meta": np.array(json.dumps(meta, default=float))}
    for key, runs in scores.items():
        out[f"{key}.branches"] = np.array(runs[0].branches)
        for name, get in (("depths", lambda s: s.depths), ("sigmas", lambda s: s.sigmas), ("depth", lambda s: s.depth),
                          ("y_glo", lambda s: s.extra["y_glo"]), ("height", lambda s: s.extra["dims"][:, 0]),
                          ("keypoint_rows", lambda s: s.extra["keypoints"][..., 1])):
            out[f"{key}.{name}"] = np.stack([get(s) for s in runs]).astype(f32)  # [S, N, ...]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)


def load_objects(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"{path}: no per-object results (run benchmarks/preregistered.py first)")
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    data["meta"] = json.loads(str(data["meta"]))
    return data


# --- the analysis (from the npz alone) --------------------------------------------------------------------
def analyse(data: dict, *, n_boot: int) -> dict:
    f64 = np.float64
    frames = data["frame"]
    z = data["z_true"].astype(f64)  # [N]
    meta = data["meta"]
    arms = {k: {name: data[f"{k}.{name}"].astype(f64) for name in ("depths", "sigmas", "depth", "y_glo", "height")}
            | {"branches": [str(b) for b in data[f"{k}.branches"]]} for k in ARMS}
    S = arms["monocd"]["depth"].shape[0]
    zz = np.broadcast_to(z, (S, z.size))
    y_true = data["location_true"][:, 1].astype(f64)
    h_true = data["dims_true"][:, 0].astype(f64)
    res: dict = {"cars": int(z.size), "frames": int(frames.max()) + 1 if z.size else 0, "seeds": S}
    # primary
    res["primary"] = P.depth_inference(zz, arms["monocd"]["depth"], arms["control"]["depth"], frames,
                                       n_boot=n_boot)["mae_m"]
    res["primary"]["verdict"] = decide(res["primary"])
    # exploratory
    ex: dict = {}
    shares = P.depth_inference(zz, arms["monocd"]["depth"], arms["control"]["depth"], frames, n_boot=n_boot, seed=10)
    ex["share within 5 % (pp)"], ex["share within 10 % (pp)"] = shares["share_5pct"], shares["share_10pct"]
    host = arms["control"]["branches"]  # the control decodes the host's own branches only
    cols = [arms["monocd"]["branches"].index(b) for b in host]
    host4 = host_merge(arms["monocd"]["depths"][..., cols], arms["monocd"]["sigmas"][..., cols])
    ex["host 4-branch merge MAE (m), MonoCD - control"] = P.depth_inference(
        zz, host4, arms["control"]["depth"], frames, n_boot=n_boot, seed=20)["mae_m"]
    ex["merge check (m)"] = float(np.abs(host_merge(arms["control"]["depths"], arms["control"]["sigmas"])
                                         - arms["control"]["depth"]).max())
    b = arms["monocd"]["branches"]
    err = {name: arms["monocd"]["depths"][..., j] - zz for j, name in enumerate(b)}
    for p, q in (("comp_center", "key_center"), ("comp_center", "direct")):
        ex[f"ESOP {p} vs {q} (%)"] = P.mean_inference(P.opposite_signs(err[p], err[q]), frames, n_boot=n_boot, seed=30)
    ex["correlation of errors comp_center vs key_center"] = P.correlation_inference(
        err["comp_center"], err["key_center"], frames, n_boot=min(n_boot, 500), seed=40)
    res["exploratory"] = ex
    # descriptive, per arm
    desc = {}
    for k, a in arms.items():
        d = {f"{name} MAE (m)": per_seed(np.abs(a["depths"][..., j] - zz)) for j, name in enumerate(a["branches"])}
        d["merged MAE (m)"] = per_seed(np.abs(a["depth"] - zz))
        d["H MAE (m)"] = per_seed(np.abs(a["height"] - h_true))
        if np.isfinite(a["y_glo"]).all():
            d["y_glo MAE (m)"] = per_seed(np.abs(a["y_glo"] - y_true))
        desc[k] = d
    res["arms"] = desc
    res["ap"] = meta["ap"]
    return res


def host_merge(depths: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """Eq. 2 over the last axis (weights 1 / sigma)."""
    w = 1.0 / sigmas
    return (w * depths).sum(-1) / w.sum(-1)


def per_seed(v: np.ndarray) -> dict:
    m = v.mean(axis=1)
    return {"mean": float(m.mean()), "per_seed": [float(x) for x in m]}


def decide(m: dict) -> str:
    """The registered decision rule on a :func:`protocol.mean_inference` of MonoCD - control (lower is better)."""
    f, s = m["frame"], m["seed"]
    if s is None:
        return "undecided (one seed)"
    if f["high"] < 0 and s["high"] < 0:
        return "MonoCD better (both intervals below 0)"
    if f["low"] > 0 and s["low"] > 0:
        return "MonoCD WORSE (both intervals above 0)"
    return "no detectable difference"


# --- the report --------------------------------------------------------------------------------------------
def results_json(data: dict, npz: Path, n_boot: int) -> dict:
    meta = data["meta"]
    return {"plan": meta["plan"], "plan_file": meta["plan_file"], "npz": str(npz), "run": {k: v for k, v in meta.items()
            if k not in ("plan", "plan_file", "ap")}, "n_boot": n_boot, "results": analyse(data, n_boot=n_boot)}


def report(r: dict) -> str:
    plan, run_, res = r["plan"], r["run"], r["results"]
    mid = run_["mid_probe"]
    pr = res["primary"]
    frame, seed, sdd = P.inference_text(pr)
    L = ["# Pre-registered: MonoCD against the horizon-only control (synthetic KITTI-like scenes)", "",
         f"Plan: `{r['plan_file']}`, registered {plan['date']} (`{plan['command']}`); this report follows it and "
         "does not change it.  ",
         f"Per-car results: `{r['npz']}` (this report is `benchmarks/preregistered.py --report-only` of it).  ",
         f"Machine: {run_['machine']}  ", f"Wall time: {run_['seconds'] / 60:.1f} min. Data: {run_['dataset']}.", "",
         "## Run against the plan", "",
         "- Probe at the start (s per iteration): " + ", ".join(f"{k} {v:.3f}" for k, v in plan["probe"]["rates"].items())
         + f"; scoring {plan['probe']['scoring_s']:.0f} s per model.",
         f"- Warm start: {run_['warm_start']['iterations']} iterations (planned {plan['warm_iterations']}), criterion "
         + (run_["warm_start"].get("smoke") or "vacuous" if run_["warm_start"]["vacuous"] else "met" if run_["warm_start"]["criterion_met"] else "NOT met")
         + f"; shared start: {run_['shared_iterations']} iterations of the control's recipe.",
         "- Probe after the shared start: " + (f"{mid['measured_rate_s']:.3f} s per iteration" if mid.get("measured_rate_s")
                                               else "skipped (smoke)")
         + f"; arms' iterations {mid['used']} of the planned {mid['planned']}"
         + (" (**CUT**: the remaining budget did not allow the plan)" if mid["cut"] else " (no cut)") + ".",
         *restart_lines(run_.get("superseded_mid_probe")),
         f"- Seeds: {run_['seeds']} (paired), {res['cars']} cars in {res['frames']} `valtest` frames.", "",
         "## Primary endpoint (pre-registered)", "",
         f"{plan['design']['primary_endpoint']}.", "",
         "| estimate (m) | frame bootstrap 95 % | seed-level t 95 % (df = S - 1) | smallest detectable (seed / frame) |"
         " object-level se (comparison only) |", "|---|---|---|---|---|",
         f"| {pr['estimate']:+.3f} | {frame} | {seed} | {sdd} | {pr['object_level_comparison']['se']:.3f} |", "",
         f"Per-seed differences: {', '.join(f'{v:+.3f}' for v in pr['seed']['per_seed'])} m.  " if pr["seed"] else "",
         f"**Decision (registered rule): {pr['verdict']}.**", "",
         "## Exploratory (no decision attached)", "",
         "| quantity | estimate | frame bootstrap 95 % | seed-level t 95 % | smallest detectable (seed / frame) |",
         "|---|---|---|---|---|"]
    for k, m in res["exploratory"].items():
        if isinstance(m, dict) and "frame" in m:
            digits = 1 if "%" in k or "pp" in k else 3
            signed = not k.startswith("ESOP")  # a share, not a difference
            fr, se, sd = P.inference_text(m, digits, signed)
            L.append(f"| {k} | {m['estimate']:{'+' if signed else ''}.{digits}f} | {fr} | {se} | {sd} |")
    c = res["exploratory"]["correlation of errors comp_center vs key_center"]
    L += ["", "Error correlation, complementary vs keypoint depth inside MonoCD (per seed: estimate [frame "
          "bootstrap 95 %]; mean over seeds [seed-level t 95 %]):", ""]
    for method, v in c.items():
        per = "; ".join(P.ci_text(x, 3) for x in v["per_seed"])
        mean = P.ci_text(v["seed"], 3) if v["seed"] else f"{v['estimate']:+.3f}"
        L.append(f"- {method}: {per}; mean {mean}")
    ap = res["ap"]["BEV AP@0.5 monocd - control"]
    L += ["", f"BEV AP@0.5 moderate, MonoCD - control: {P.ci_text(ap, 1)} pp (frame x seed bootstrap, "
          f"{ap['n_boot']} replicates).",
          f"Host 4-branch merge recomputed for the control equals its decoded merge to "
          f"{res['exploratory']['merge check (m)']:.1e} m.", "",
          "## The arms (descriptive, mean over seeds)", "",
          "| quantity | " + " | ".join(ARMS[k].name for k in res["arms"]) + " |", "|---" * (len(res["arms"]) + 1) + "|"]
    names = list(dict.fromkeys(q for d in res["arms"].values() for q in d))
    for q in names:
        L.append(f"| {q} | " + " | ".join(f"{d[q]['mean']:.3f}" if q in d else "-" for d in res["arms"].values()) + " |")
    for name in P.AP_KEYS:
        L.append(f"| {name} moderate | " + " | ".join(f"{np.mean(res['ap']['per_seed'][k][name]):.1f}"
                                                    for k in res["arms"]) + " |")
    L += ["", "Per seed (merged MAE in m; BEV AP@0.5 moderate):", "",
          "| seed | control merged | MonoCD merged | difference | control BEV AP@0.5 | MonoCD BEV AP@0.5 |",
          "|---|---|---|---|---|---|"]
    a, b = res["arms"]["control"]["merged MAE (m)"]["per_seed"], res["arms"]["monocd"]["merged MAE (m)"]["per_seed"]
    apc, apm = res["ap"]["per_seed"]["control"]["BEV AP@0.5"], res["ap"]["per_seed"]["monocd"]["BEV AP@0.5"]
    for k, seed in enumerate(run_["seeds"]):
        L.append(f"| {seed} | {a[k]:.3f} | {b[k]:.3f} | {b[k] - a[k]:+.3f} | {apc[k]:.1f} | {apm[k]:.1f} |")
    L += ["", "Differences are MonoCD minus the control: negative MAE / positive share and AP favour MonoCD. The "
          "frame bootstrap resamples whole frames (a frame's cars share the camera height, horizon and pitch); "
          "the seed-level interval treats the S trainings as the replicates; the object-level se is shown only to "
          "compare (it treats the cars as independent and is too small).", "",
          *power_lines(run_.get("power"), pr), *decomposition_lines(run_.get("decomposition") or []),
          "## Reading", "", "READING_PLACEHOLDER", ""]
    return "\n".join(x for x in L if x is not None)


def restart_lines(sup: dict | None) -> list[str]:
    """The deviation from the plan, when a first mid-run probe was set aside and the run restarted."""
    if not sup:
        return []
    return [f"- **Deviation: restarted.** A first mid-run probe measured {sup['measured_rate_s']:.2f} s per iteration "
            f"({sup['slower_than_probe_1']:.1f}x the start probe) and cut the arms to {sup['used']} of the planned "
            f"{sup['planned']} iterations. Why: {sup['reason']}. The first process ran from "
            f"{sup['first_process_started']} to {sup['stopped']}; the wall time above is the restarted process "
            "only, so the whole experiment took longer than the registered budget. The plan, the warm and shared "
            "start and the seeds are unchanged, and no outcome had been computed before the restart."]


def power_lines(pw: dict | None, pr: dict) -> list[str]:
    """The power section: the simulated probability of detecting relative effects at this many seeds, next to
    the smallest detectable differences this run measured."""
    L = ["## Power", ""]
    if not pw or not pw.get("power"):
        return L + ["No simulated power analysis was available (`benchmarks/oracle.py`).", ""]
    eff, row = pw["effects_relative"], pw["power"]
    L += [f"Simulated (`{pw['source']}`, {pw['replicates']} replicates; errors of the measured sizes and correlation "
          f"pushed through the merge, {pw['seeds']} seeds and these statistics): probability that the interval "
          "excludes 0 for a true relative improvement of the merged MAE of", "",
          "| relative effect | " + " | ".join(f"{100 * e:.0f} %" for e in eff) + " |", "|---" * (len(eff) + 1) + "|"]
    for name, label in (("t_over_seeds", "seed-level t"), ("frame_bootstrap_within_seed", "frame bootstrap")):
        if row.get(name):
            L.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in row[name]) + " |")
    gains = pw.get("paper_gains_relative") or {}
    L += ["", "The paper's Table 2 gains, relative: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in gains.items())
          + ". Measured here: smallest detectable difference (seed / frame) " + P.inference_text(pr)[2] + " m.", ""]
    n = seeds_needed(pr)
    if n is not None:
        sd = float(np.std(pr["seed"]["per_seed"], ddof=1))
        L += [f"With the seed-to-seed sd of the per-seed differences measured here ({sd:.3f} m), a seed-level t "
              f"test detects a true difference of the estimate's size ({abs(pr['estimate']):.3f} m) with 80 % power "
              f"from {n} seeds on (`seeds_needed`).", ""]
    return L


def seeds_needed(pr: dict, limit: int = 200) -> int | None:
    """The fewest seeds S for which the seed-level smallest detectable difference (t, S - 1 df, 80 % power) of
    a difference with this run's per-seed sd is at most this run's |estimate| (None: one seed, or no effect)."""
    per = (pr.get("seed") or {}).get("per_seed") or []
    if len(per) < 2 or pr["estimate"] == 0:
        return None
    sd = float(np.std(per, ddof=1))
    for n in range(2, limit + 1):
        if stats.detectable_difference(sd / math.sqrt(n), df=n - 1) <= abs(pr["estimate"]):
            return n
    return None


def decomposition_lines(per_seed: list[dict]) -> list[str]:
    """The MonoCD arm's error-source decomposition: the main pair's correlation under each substitution per seed,
    the generated readings per seed, and seed 0's tables in full."""
    from monocd.engine.decomposition import decomposition_markdown, decomposition_readings

    L = ["## What drives the error correlation (error-source decomposition of the MonoCD arm; exploratory)", ""]
    per_seed = [d for d in per_seed if d.get("objects")]
    if not per_seed:
        return L + ["Not computed in this run.", ""]
    main = per_seed[0].get("main_pair")
    if main:
        key = f"{main[0]} vs {main[1]}"
        subs = list(per_seed[0]["substitutions"])
        L += [f"Correlation of the {key} errors with each input taken true, per seed, as Pearson / Spearman "
              "(`exact`: a branch has no error left; the branches are recomputed unclamped, so Pearson follows their "
              f"heavy tails and Spearman is the robust reading); then the MAE (m) of {main[0]} / {main[1]} averaged "
              "over the seeds:", "",
              "| substitution | " + " | ".join(f"seed {k}" for k in range(len(per_seed))) + f" | MAE {main[0]} | "
              f"MAE {main[1]} |", "|---" * (len(per_seed) + 3) + "|"]
        for name in subs:
            cells = []
            for d in per_seed:
                pair = d["substitutions"][name]["pairs"].get(key)
                cells.append("-" if pair is None else "exact" if pair.get("exact")
                             else f"{pair['pearson']['estimate']:+.2f} / {pair['spearman']['estimate']:+.2f}")
            mae = [np.mean([d["substitutions"][name]["branches"][b]["mae"] for d in per_seed
                            if d["substitutions"][name]["branches"][b]["mae"] is not None] or [np.nan]) for b in main]
            L.append(f"| {name} | " + " | ".join(cells) + f" | {mae[0]:.2f} | {mae[1]:.2f} |")
        L.append("")
    for k, d in enumerate(per_seed):
        L += [f"Seed {k}:", ""] + [f"- {x}." for x in decomposition_readings(d)] + [""]
    L += ["Seed 0 in full:", "", decomposition_markdown(per_seed[0]).replace("### ", "#### "), ""]
    return L


def write(where: dict[str, Path]) -> dict:
    data = load_objects(where["npz"])
    replicates = n_boot(bool(data["meta"].get("smoke")))
    r = results_json(data, where["npz"], replicates)
    registered = read_plan(Path(r["plan_file"]))
    if registered is not None and registered != r["plan"]:
        raise SystemExit(f"{r['plan_file']}: the registered plan differs from the one the run in {where['npz']} "
                         "followed (re-registered since?)")
    P.write_report(where["out"], report(r))
    P.write_json(where["json"], r)
    return r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seeds", type=int, default=SEEDS, help=f"paired seeds (the registered design: {SEEDS})")
    p.add_argument("--budget-min", type=float, default=85.0,
                   help=f"the whole command's time budget (minutes, at most {BUDGET_CEILING_MIN:.0f})")
    p.add_argument("--ap-boot", type=int, default=300, help="bootstrap replicates of the AP interval")
    p.add_argument("--work", default="runs/bench_prereg", help="folder for data and runs")
    p.add_argument("--out", default="docs/results/preregistered.md", help="the Markdown report")
    p.add_argument("--json", default=None, help="every number as JSON (default: next to --out)")
    p.add_argument("--plan-file", default=None, help="the registered plan (default: <out>.plan.md)")
    p.add_argument("--npz", default=None, help="the per-object results (default: <out stem>_objects.npz)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and a few steps (CI)")
    p.add_argument("--replan", action="store_true",
                   help="register a new plan over a different saved one (use a fresh --work: the runs there "
                        "followed the old plan)")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from the npz and the plan")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    where = paths(args)
    if not args.report_only:
        run(args, where)
    r = write(where)
    print(json.dumps({"report": str(where["out"]), "primary": {k: r["results"]["primary"][k] for k in ("estimate", "verdict")},
                      "npz_bytes": where["npz"].stat().st_size}, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
