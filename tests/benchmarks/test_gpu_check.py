"""benchmarks/gpu_check.py in its tiny CPU mode: every section runs, errors and the budget are recorded."""

import json
import math

from tests.benchmarks.helpers import ROOT, load_benchmark


def load():
    return load_benchmark("gpu_check")


def test_tiny_run_has_every_section(tmp_path, capsys):
    bench = load()
    res = bench.main(["--tiny", "--device", "cpu", "--json", str(tmp_path / "gc.json")])
    out = capsys.readouterr()
    assert json.loads(out.out) == res == json.loads((tmp_path / "gc.json").read_text())
    assert "section compile" in out.err  # progress lines on stderr
    assert res["mode"] == "tiny" and res["errors"] == [] and res["complete"]
    assert res["machine"]["device"] == "cpu" and "torch" in res["machine"]
    s = res["sections"]
    assert set(s["latency"]) == {"fp32_b1", "bf16_b1", "fp16_b1", "fp16_channels_last_b1", "fp32_b2", "bf16_b2",
                                 "fp16_b2"}
    for key, row in s["latency"].items():
        assert row["median_ms"] > 0 and row["ms_per_frame"] == row["median_ms"] / row["batch"], key
        assert set(row["max_rel_diff_vs_fp32"]) >= {"heatmap", "depth", "keypoints"}
    assert max(s["latency"]["fp32_b1"]["max_rel_diff_vs_fp32"].values()) == 0.0  # fp32 against itself
    assert 0 < max(s["latency"]["bf16_b1"]["max_rel_diff_vs_fp32"].values()) < 0.1
    for impl in ("gather", "grid_sample"):
        assert s["dcn"][impl]["passed"], s["dcn"][impl]
    assert s["train"]["fp32"]["finite"] and s["train"]["bf16"]["finite"] and s["train"]["bf16"]["images_per_s"] > 0
    assert "emulated" in s["train"]["fp16"]["skipped"]
    assert s["compile"]["fp16_b1_default"]["compile_s"] > 0
    assert "skipped" in s["onnxruntime"]["note"]
    assert math.isfinite(res["best_b1_ms_per_frame"]) and res["goal_met"] is None


def test_errors_and_the_budget_are_recorded_not_raised(tmp_path, monkeypatch, capsys):
    bench = load()
    import monocd.models.dcn as dcn

    def broken(*args, **kwargs):
        raise RuntimeError("kernel exploded")

    monkeypatch.setattr(dcn, "deform_conv2d_gather", broken)
    res = bench.main(["--tiny", "--device", "cpu", "--sections", "dcn"])
    assert "kernel exploded" in res["sections"]["dcn"]["gather"]["error"]
    assert res["sections"]["dcn"]["grid_sample"]["passed"]  # the next row still ran
    assert res["errors"] and not res["complete"]
    res = bench.main(["--tiny", "--device", "cpu", "--sections", "latency,train", "--budget-s", "0"])
    assert "time budget" in res["sections"]["latency"]["skipped"] and "time budget" in res["sections"]["train"]["skipped"]
    assert not res["complete"]
    capsys.readouterr()


def test_watchdog_ends_an_overrunning_run_with_its_rows(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--tiny", "--device", "cpu",
                           "--sections", "dcn,compile", "--hard-limit-s", "0.5", "--json", str(tmp_path / "gc.json")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 3, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert "hard limit" in res["aborted"] and res["complete"] is False
    assert json.loads((tmp_path / "gc.json").read_text())["aborted"] == res["aborted"]
