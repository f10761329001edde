"""The pre-registered experiment (benchmarks/preregistered.py) at tiny sizes: the plan registered before any
training and guarded, the per-car npz, the report regenerated from the npz alone, the statistics by hand."""

import json

import numpy as np
import pytest

from tests.benchmarks.helpers import load_benchmark


def test_preregistered_smoke_plan_npz_and_report_only(tmp_path, monkeypatch):
    bench = load_benchmark("preregistered")
    out, work = tmp_path / "prereg.md", tmp_path / "work"
    plan_file = tmp_path / "prereg.plan.md"
    seen = []
    train_to = bench.P.train_to

    def spy(cfg, o, iterations, device, log=bench.P.say):  # the plan must exist before anything trains
        registered = json.loads(out.with_suffix(".json").read_text())["plan"] if out.with_suffix(".json").is_file() else None
        seen.append(plan_file.is_file() and registered == bench.read_plan(plan_file))
        return train_to(cfg, o, iterations, device, log)

    monkeypatch.setattr(bench.P, "train_to", spy)
    args = ["--smoke", "--seeds", "2", "--work", str(work), "--out", str(out)]
    assert bench.main(args) == 0
    assert seen and all(seen) and len(seen) == 2 + 2 * 2  # warm, shared, 2 arms x 2 seeds
    plan = bench.read_plan(plan_file)
    assert plan["design"]["primary_endpoint"].startswith("merged depth MAE")
    assert plan["design"]["seeds"] == [2000, 2001] and plan["shared_iterations"] == 2
    assert "**Decision rule**" in plan_file.read_text()
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["plan"] == plan and r["run"]["mid_probe"]["cut"] is False

    # the per-car results: float32, [S, N, ...] per arm; the primary estimate recomputed from them by hand
    npz = tmp_path / "prereg_objects.npz"
    with np.load(npz) as f:
        z = f["z_true"]
        assert z.dtype == np.float32 and f["monocd.depths"].shape == (2, z.size, 7)
        assert f["control.depths"].shape == (2, z.size, 4) and f["monocd.keypoint_rows"].shape == (2, z.size, 10)
        assert f["location_true"].shape == (z.size, 3) and f["frame"].max() + 1 == len(f["frame_names"])
        d = np.abs(f["monocd.depth"].astype(float) - z) - np.abs(f["control.depth"].astype(float) - z)
        frames = f["frame"]
    p = r["results"]["primary"]
    assert p["estimate"] == pytest.approx(d.mean(), abs=1e-9)
    assert p["seed"]["per_seed"] == pytest.approx(d.mean(axis=1).tolist(), abs=1e-9)
    assert p["frame"]["clusters"] == len(np.unique(frames)) == r["run"]["dataset"]["valtest_frames"]
    text = out.read_text()
    for section in ("## Primary endpoint (pre-registered)", "**Decision (registered rule):",
                    "## Exploratory (no decision attached)", "## Run against the plan", "## Power",
                    "## What drives the error correlation"):
        assert section in text, section
    # the decomposition of every MonoCD seed is in the run's meta, and its geometry check holds
    dec = r["run"]["decomposition"]
    assert len(dec) == 2 and all(d["objects"] == z.size for d in dec)
    assert all(d["all_true_max_abs_m"] < 1e-3 for d in dec)
    assert "Seed 1:" in text and "| true rows and H |" in text and "Pearson / Spearman" in text
    assert "| 2001 |" in text and "| seed | control merged |" in text

    # --report-only regenerates the same report and JSON from the npz and the plan alone
    again = tmp_path / "again"
    again.mkdir()
    rerun = ["--report-only", "--out", str(again / "prereg.md"), "--npz", str(npz), "--plan-file", str(plan_file)]
    assert bench.main(rerun) == 0
    assert (again / "prereg.md").read_text() == text
    assert json.loads((again / "prereg.json").read_text())["results"] == r["results"]

    # another design against the registered plan is refused before anything trains; so is a budget over 90 min
    seen.clear()
    with pytest.raises(SystemExit, match="another design"):
        bench.main([*args, "--budget-min", "60"])
    assert seen == []
    with pytest.raises(SystemExit, match="ceiling"):
        bench.main([*args, "--budget-min", "95"])


def test_mid_run_probe_cuts_iterations_never_seeds():
    bench = load_benchmark("preregistered")
    # 1000 s left, scoring 10 s x 5 seeds x 2 arms = 100 s -> 900 s / (5 x 2 x 1.5 s) = 60 iterations
    c = bench.mid_run_cut(100, 1.5, 1000.0, seeds=5, arms=2, eval_s=10.0)
    assert (c["used"], c["cut"]) == (60, True)
    assert bench.mid_run_cut(50, 1.5, 1000.0, seeds=5, arms=2, eval_s=10.0)["used"] == 50  # fits: no change
    assert bench.mid_run_cut(50, 1.5, 50.0, seeds=5, arms=2, eval_s=10.0)["used"] == 1  # nothing fits: 1


def test_a_restart_after_a_set_aside_mid_run_probe_is_reported_as_a_deviation():
    bench = load_benchmark("preregistered")
    assert bench.restart_lines(None) == []
    sup = {"measured_rate_s": 6.35, "slower_than_probe_1": 5.86, "used": 10, "planned": 220, "reason": "contention",
           "first_process_started": "T0", "stopped": "T1"}
    (line,) = bench.restart_lines(sup)
    assert line.startswith("- **Deviation: restarted.**")
    for part in ("6.35 s per iteration", "5.9x", "10 of the planned 220", "Why: contention", "from T0 to T1"):
        assert part in line, part


def test_seeds_needed_is_the_first_seed_count_whose_detectable_difference_reaches_the_estimate():
    bench = load_benchmark("preregistered")
    from monocd.eval import stats

    per = [-0.78, -0.004, -0.337, -0.239, -0.148]  # sd 0.294 m
    pr = {"estimate": float(np.mean(per)), "seed": {"per_seed": per}}
    n = bench.seeds_needed(pr)
    sd = float(np.std(per, ddof=1))
    sdd = [stats.detectable_difference(sd / np.sqrt(k), df=k - 1) for k in (n - 1, n)]
    assert sdd[0] > abs(pr["estimate"]) >= sdd[1]
    assert 8 <= n <= 12  # ((t_.975 + t_.8) sd / 0.30)^2 with small-df t quantiles, by hand about 10
    assert bench.seeds_needed({"estimate": -0.3, "seed": {"per_seed": [-0.3]}}) is None
