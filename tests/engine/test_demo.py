"""`monocd demo` end to end at tiny sizes: the report folder has every table and picture."""

import json

import cv2

from monocd.cli import main
from monocd.engine.demo import PANELS
from monocd.viz.scene import display_scale

TINY = ["data.synthetic_frames=12", "data.synthetic_size=[256,96]", "data.canvas=[256,96]", "solver.epochs=1",
        "solver.batch_size=2", "model.head_conv=16", "eval.sampling=recall", "decode.score_threshold=0.05",
        "data.num_workers=0"]


def test_demo_writes_the_report(tmp_path, capsys):
    args = ["demo", "--out", str(tmp_path / "demo"), "--no-probe"]
    for o in TINY:
        args += ["--set", o]
    assert main(args) == 0
    out = tmp_path / "demo"
    report = (out / "report.md").read_text()
    for part in ("## Car AP|R40", "untrained (random init)", "trained (", "## Complementarity analysis",
                 "Flip experiment", "Decode-time ablations", "![flip experiment](flip.png)", "horizon_heatmap.png"):
        assert part in report, part
    pngs = {p.name for p in out.glob("*.png")}
    assert {"flip.png", "horizon_heatmap.png"} <= pngs and sum(n.startswith("val_") for n in pngs) >= 1
    assert (out / "train" / "last.pth").is_file() and (out / "metrics.json").is_file()
    assert f"report: {out / 'report.md'}" in capsys.readouterr().out
    # the report's "see the log" points at a real file holding the full evaluator tables
    log = (out / "log.txt").read_text()
    assert "`log.txt`" in report and "untrained network on val" in log and "AP_R11@0.70" in log
    assert "[demo] machine probe" in log and "trained 5 iterations" in (out / "train" / "log.txt").read_text()
    rows = [json.loads(s) for s in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["kind"] == "train" for r in rows)
    # each val picture: the front view, then the 4 bird's-eye panels the report names, all as tall as it
    k = display_scale(96)
    val = cv2.imread(str(out / sorted(n for n in pngs if n.startswith("val_"))[0]))
    assert val.shape[:2] == (96 * k, 256 * k + 4 + 4 * 96 * k + 3 * 4)
    assert "four bird's-eye views" in report and PANELS in report
