"""The synthetic complementary-depth benchmark at tiny sizes: every section, finite numbers."""

import json
import math

from tests.benchmarks.helpers import load_benchmark


def test_smoke_run_produces_every_section(tmp_path):
    bench = load_benchmark("complementary")
    out = tmp_path / "complementary.md"
    assert bench.main(["--smoke", "--seeds", "2", "--work", str(tmp_path / "work"), "--out", str(out)]) == 0
    text = out.read_text()
    for section in ("## AP|R40, Car", "## Depth at the ground-truth centres", "## Combined-depth MAE by distance",
                    "## Robustness", "## Decode-time ablations", "## Flip experiment",
                    "## Where the keypoint and complementary depth errors come from", "KITTI-like road tilt",
                    "## Reading"):
        assert section in text, section
    data = json.loads(out.with_suffix(".json").read_text())
    assert set(data["models"]) == {"MonoFlex baseline", "MonoCD (paper)"}
    for runs in data["models"].values():
        assert len(runs) == 2
        for r in runs:
            assert math.isfinite(r["depth"]["combined_mae"]) and math.isfinite(r["depth"]["cs"])
            assert all(math.isfinite(v) for v in r["flip_count"].values())
            diag = r["diagnostics"]
            # with every input of Eq. 13 / Eq. 14 replaced by its ground truth, both depths are exact
            exact = diag["error_sources"]["depth"]["all true"]
            assert exact["key_center"]["mae"] < 1e-3 and exact["comp_center"]["mae"] < 1e-3
            assert math.isfinite(diag["error_sources"]["depth"]["predicted"]["key_center"]["mae"])
            assert math.isfinite(diag["kitti_tilt"]["depth"]["combined_mae"])
    mono = data["models"]["MonoCD (paper)"][0]
    assert math.isfinite(mono["depth"]["y_glo_mae"]) and len(mono["ablations"]) == 6
    assert (tmp_path / "complementary_flip.png").is_file()


def test_ablation_and_diagnose_extend_a_finished_run(tmp_path):
    bench = load_benchmark("complementary")
    out, work = tmp_path / "complementary.md", str(tmp_path / "work")
    common = ["--smoke", "--work", work, "--out", str(out)]
    assert bench.main([*common, "--seeds", "1"]) == 0
    assert bench.main([*common, "--seeds", "1", "--ablation"]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    name = next(iter(bench.ABLATION))
    assert list(data["models"]) == ["MonoFlex baseline", "MonoCD (paper)", name]
    assert "ablation_command" in data and name in out.read_text()
    assert bench.main([*common, "--diagnose"]) == 0
    cached = json.loads((tmp_path / "work" / "monocd_nograd_seed0" / "diagnostics.json").read_text())
    assert cached["error_sources"]["depth"]["all true"]["comp_center"]["mae"] < 1e-3
    assert "Val cars whose box centre" in out.read_text()
