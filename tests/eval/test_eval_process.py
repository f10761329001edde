"""``monocd eval --gt-dir --pred-dir`` as a whole process: nothing heavy imported, each label file parsed once."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from monocd.cli import main
from tests.eval.test_eval_command import results_from_labels

ROOT = Path(__file__).resolve().parents[2]


def test_folder_eval_imports_no_torch_timm_or_matplotlib(kitti_root, tmp_path):
    """The folder-mode path is numpy only: a fresh interpreter runs it and then lists what it imported."""
    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred")
    code = ("import sys; from monocd.cli import main; "
            f"rc = main(['eval', '--gt-dir', {str(labels)!r}, '--pred-dir', {str(pred)!r}, '--sampling', 'recall']); "
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'timm', 'matplotlib', 'PIL', 'cv2', "
            "'scipy', 'yaml', 'onnxruntime', 'shapely'}); print('HEAVY', heavy); sys.exit(rc)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Car AP_R40" in out.stdout and "HEAVY []" in out.stdout, out.stdout[-500:]


def test_the_label_check_reuses_the_evaluator_parse(kitti_root, tmp_path, monkeypatch, capsys):
    """With the check on, each ground-truth file is parsed once: the check gets the evaluator's parse."""
    import monocd.data.check as check
    import monocd.data.label_files as label_files

    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred")
    calls = []
    real = label_files.read_label_files

    def counting(paths, **kw):
        calls.append([Path(p).parent.name for p in paths])
        return real(paths, **kw)

    monkeypatch.setattr("monocd.eval.kitti.read_label_files", counting)
    monkeypatch.setattr(check, "read_label_files", lambda *a, **k: (_ for _ in ()).throw(AssertionError("re-parsed")))
    assert main(["eval", "--gt-dir", str(labels), "--pred-dir", str(pred), "--sampling", "recall"]) == 0
    assert calls == [["label_2"] * 3, ["pred"] * 3]
    # and a bad ground-truth value is still reported by the check, naming file, line and field
    bad = tmp_path / "gt"
    bad.mkdir()
    for i in ("000000", "000001", "000002"):
        (bad / f"{i}.txt").write_text((labels / f"{i}.txt").read_text())
    lines = (bad / "000001.txt").read_text().splitlines()
    fields = lines[1].split()
    fields[13] = "-3.00"  # z behind the camera
    lines[1] = " ".join(fields)
    (bad / "000001.txt").write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main(["eval", "--gt-dir", str(bad), "--pred-dir", str(pred)]) == 2
    err = capsys.readouterr().err
    assert f"{bad / '000001.txt'}:2: z: box centre depth z=-3 m" in err and "--no-check" in err


def test_unknown_ground_truth_types_pass_the_check_but_not_the_scoring(kitti_root, tmp_path, capsys):
    """The check accepts any type (other datasets' classes); scoring needs the KITTI types, as before."""
    labels = kitti_root / "training" / "label_2"
    pred = results_from_labels(labels, tmp_path / "pred")
    gt = tmp_path / "gt"
    gt.mkdir()
    for i in ("000000", "000001", "000002"):
        (gt / f"{i}.txt").write_text((labels / f"{i}.txt").read_text())
    text = (gt / "000002.txt").read_text().splitlines()
    text[0] = "Bus" + text[0][text[0].index(" "):]
    (gt / "000002.txt").write_text("\n".join(text) + "\n")
    assert main(["eval", "--gt-dir", str(gt), "--pred-dir", str(pred)]) == 2
    assert f"{gt / '000002.txt'}:1: unknown object type 'Bus'" in capsys.readouterr().err
