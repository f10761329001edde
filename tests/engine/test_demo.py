"""`monocd demo` end to end at tiny sizes: the report folder has every table and picture."""

from monocd.cli import main

TINY = ["data.synthetic_frames=12", "data.synthetic_size=[256,96]", "data.canvas=[256,96]", "solver.epochs=1",
        "solver.batch_size=2", "model.head_conv=16", "eval.sampling=recall", "decode.score_threshold=0.05",
        "data.num_workers=0"]


def test_demo_writes_the_report(tmp_path, capsys):
    args = ["demo", "--out", str(tmp_path / "demo")]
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
