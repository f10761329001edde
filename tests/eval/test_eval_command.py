"""``monocd eval`` folder mode on the real KITTI fixtures, and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from monocd.cli import main
from monocd.errors import FileFormatError, MonocdError
from monocd.eval.kitti import evaluate_folders
from tests.conftest import FIXTURE_IDS


def results_from_labels(label_dir: Path, out: Path, ids=FIXTURE_IDS) -> Path:
    """The ground truth as a result folder: every line with a score appended (DontCare rows kept)."""
    out.mkdir(parents=True, exist_ok=True)
    for i in ids:
        lines = (label_dir / f"{i}.txt").read_text().splitlines()
        (out / f"{i}.txt").write_text("".join(f"{ln} 1.0\n" for ln in lines if ln.strip()))
    return out


def test_ground_truth_as_predictions(kitti_root, tmp_path, capsys):
    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred")
    out_json = tmp_path / "out" / "ap.json"
    assert main(["eval", "--gt-dir", str(labels), "--pred-dir", str(pred), "--json", str(out_json),
                 "--sampling", "recall"]) == 0
    text = capsys.readouterr().out
    assert "Car AP_R40@0.70, 0.70, 0.70 (strict):" in text and "3d   AP:" in text
    ap = json.loads(out_json.read_text())
    assert set(ap) == {"Car", "Pedestrian", "Cyclist", "seconds"}
    # every class/difficulty that has valid objects in the 3 frames scores 100, in every metric
    result = evaluate_folders(labels, pred, sampling="recall")
    checked = 0
    for cls, per_d in result.num_gt.items():
        for d, n in per_d.items():
            for s in ("strict", "loose"):
                for m in ("bbox", "aos", "bev", "3d"):
                    for r in ("R40", "R11"):
                        assert ap[cls][s][m][r][d] == (pytest.approx(100.0) if n else 0.0), (cls, s, m, r, d)
                        checked += n > 0
    assert checked >= 4 * 2 * 4 * 2  # Car moderate/hard, Pedestrian easy/moderate/hard at least
    # devkit sampling: the same detections, but one object per class is a single curve point (R11 = 1/11)
    devkit = evaluate_folders(labels, pred)
    assert devkit.ap["Pedestrian"]["strict"]["3d"]["R11"]["easy"] == pytest.approx(100 / 11)
    assert devkit.ap["Pedestrian"]["strict"]["3d"]["R40"]["easy"] == 0.0
    assert any("only 1 valid" in f for f in devkit.flags)


def test_split_and_missing_prediction_files(kitti_root, tmp_path):
    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred", ids=("000000",))
    split = tmp_path / "val.txt"
    split.write_text("000000\n000001\n")
    assert main(["eval", "--gt-dir", str(labels), "--pred-dir", str(pred), "--split", str(split),
                 "--classes", "Pedestrian", "--sampling", "recall"]) == 0
    res = evaluate_folders(labels, pred, ["000000", "000001"], classes=("Pedestrian",), sampling="recall")
    assert res.num_frames == 2
    assert res.ap["Pedestrian"]["strict"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert any("1 of 2 frames have no result file" in f for f in res.flags)
    # without a split, a result file with no ground truth is an error
    (pred / "999999.txt").write_text("")
    with pytest.raises(MonocdError, match="999999"):
        evaluate_folders(labels, pred)


@pytest.mark.parametrize(("line", "message"), [
    ("Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57", "score"),
    ("Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49", "fields"),
    ("Car 0.00 0 1.85 387.63 181.54 423.81 abc 1.67 1.87 3.69 -16.53 2.39 58.49 1.57 0.9", "number"),
])
def test_malformed_prediction_line_names_file_and_line(kitti_root, tmp_path, line, message, capsys):
    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred")
    bad = pred / "000001.txt"
    bad.write_text(bad.read_text() + line + "\n")
    n_lines = len(bad.read_text().splitlines())
    with pytest.raises(FileFormatError, match=message) as err:
        evaluate_folders(labels, pred)
    assert err.value.path == str(bad) and err.value.line == n_lines
    assert main(["eval", "--gt-dir", str(labels), "--pred-dir", str(pred)]) == 2
    assert f"{bad}:{n_lines}" in capsys.readouterr().err


def test_checkpoint_mode_and_missing_folders(tmp_path, capsys):
    assert main(["eval", "configs/x.yaml", "--ckpt", "model.pth"]) == 2
    assert "config file not found" in capsys.readouterr().err
    assert main(["eval", "configs/tiny_cpu.yaml"]) == 2
    assert "needs both CONFIG and --ckpt" in capsys.readouterr().err
    assert main(["eval", "--gt-dir", str(tmp_path)]) == 2
    assert main(["eval", "--gt-dir", str(tmp_path / "no"), "--pred-dir", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
