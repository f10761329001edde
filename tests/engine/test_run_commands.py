"""Run folders through the commands: outputs checked before any work, one job per folder, failed starts that
leave nothing, and a real ``kill -9`` + ``--resume`` (monocd/engine/rundir.py).

"Before any work" is shown by replacing each command's first piece of work (reading the checkpoint, training,
generating, exporting) with a function that fails the test if called. Unwritable folders: see
:func:`tests.engine.test_rundir.unwritable_folder` (as root, where ``chmod`` does not stop writes, the probe
file's creation is made to fail for that folder).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from monocd.cli import main
from monocd.engine.checkpoint import load_checkpoint
from monocd.engine.rundir import LOCK_NAME, LockOwner
from tests.conftest import KITTI_FIXTURE
from tests.engine.test_commands import write_checkpoint
from tests.engine.test_rundir import unwritable_folder, write_lock

TINY = "configs/tiny_cpu.yaml"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from monocd.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("runcmd") / "data"
    generate_dataset(root, frames=6, seed=5, size=(256, 96), val_fraction=0.34)
    return root


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("runckpt") / "random.pth"
    write_checkpoint(path)
    return path


def no_work(monkeypatch):
    """Make the first piece of work of every command fail the test."""
    import monocd.commands.show
    import monocd.data.synthetic
    import monocd.deploy.export
    import monocd.engine.checkpoint
    import monocd.engine.demo
    import monocd.engine.predictor
    import monocd.engine.trainer
    import monocd.eval.kitti
    import monocd.models.convert

    def work(*args, **kwargs):
        pytest.fail("the command started its work before checking its output path")

    for module, name in ((monocd.engine.checkpoint, "load_checkpoint"), (monocd.engine.trainer, "train"),
                         (monocd.data.synthetic, "generate_dataset"), (monocd.engine.demo, "run_demo"),
                         (monocd.deploy.export, "export_onnx"), (monocd.commands.show, "show_frame"),
                         (monocd.eval.kitti, "evaluate_folders"),
                         (monocd.models.convert, "convert_official_checkpoint")):
        monkeypatch.setattr(module, name, work)
    monkeypatch.setattr(monocd.engine.predictor.Predictor, "from_checkpoint", staticmethod(work))


def commands(out_dir: Path, ckpt: Path, root: Path) -> dict[str, list[str]]:
    """Every command that writes, with its output under ``out_dir``."""
    img = KITTI_FIXTURE / "training" / "image_2" / "000000.png"
    calib = KITTI_FIXTURE / "training" / "calib" / "000000.txt"
    data = ["--data-root", str(root), "--set", "data.synthetic=false"]
    return {
        "train": ["train", TINY, *data, "--out", str(out_dir / "run")],
        "eval --out": ["eval", TINY, "--ckpt", str(ckpt), *data, "--out", str(out_dir / "res")],
        "eval --json": ["eval", "--gt-dir", str(KITTI_FIXTURE / "training" / "label_2"), "--pred-dir",
                        str(KITTI_FIXTURE / "training" / "label_2"), "--json", str(out_dir / "ap.json")],
        "analyze": ["analyze", TINY, "--ckpt", str(ckpt), *data, "--out", str(out_dir / "an")],
        "predict": ["predict", "--ckpt", str(ckpt), "--images", str(img), "--calib", str(calib), "--out",
                    str(out_dir / "pred")],
        "export": ["export", "--ckpt", str(ckpt), "--out", str(out_dir / "m.onnx")],
        "demo": ["demo", "--out", str(out_dir / "demo"), "--no-probe"],
        "synth": ["synth", "--out", str(out_dir / "syn"), "--frames", "2"],
        "show": ["show", str(KITTI_FIXTURE), "--id", "0", "--out", str(out_dir / "x.png")],
        "convert-official": ["convert-official", str(ckpt), str(out_dir / "converted.pth")],
    }


def test_every_command_refuses_an_output_under_a_regular_file_before_any_work(ckpt, tiny_root, tmp_path,
                                                                            monkeypatch, capsys):
    no_work(monkeypatch)
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for name, cmd in commands(blocker, ckpt, tiny_root).items():
        assert main(cmd) == 2, name
        err = capsys.readouterr().err
        assert f"{blocker} is a regular file, so nothing can be written under it" in err, (name, err)
        assert "Traceback" not in err
    assert blocker.read_text() == "x"


def test_every_command_refuses_an_unwritable_folder_before_any_work(ckpt, tiny_root, tmp_path, monkeypatch,
                                                                  capsys):
    no_work(monkeypatch)
    ro = unwritable_folder(tmp_path / "ro", monkeypatch)
    for name, cmd in commands(ro, ckpt, tiny_root).items():
        assert main(cmd) == 2, name
        err = capsys.readouterr().err
        assert f"cannot write in the folder {ro} (Permission denied)" in err, (name, err)
    ro.chmod(0o755)
    assert list(ro.iterdir()) == []


def test_export_with_too_little_disk_stops_before_writing(ckpt, tmp_path, monkeypatch, capsys):
    import monocd.deploy.export
    from monocd.engine import rundir

    monkeypatch.setattr(monocd.deploy.export, "export_onnx", lambda *a, **k: pytest.fail("exported"))
    monkeypatch.setattr(rundir, "_free_bytes", lambda folder: 1000)
    assert main(["export", "--ckpt", str(ckpt), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "the ONNX model's weights need about" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_second_job_into_a_locked_folder_stops_at_once_and_writes_nothing(ckpt, tiny_root, tmp_path, capsys):
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        data = ["--data-root", str(tiny_root), "--set", "data.synthetic=false"]
        img = KITTI_FIXTURE / "training" / "image_2" / "000000.png"
        calib = KITTI_FIXTURE / "training" / "calib" / "000000.txt"
        for name, cmd in {
            "train": ["train", TINY, *data],
            "eval": ["eval", TINY, "--ckpt", str(ckpt), *data],
            "analyze": ["analyze", TINY, "--ckpt", str(ckpt), *data],
            "predict": ["predict", "--ckpt", str(ckpt), "--images", str(img), "--calib", str(calib)],
            "synth": ["synth", "--frames", "1"],
            "demo": ["demo", "--no-probe"],
        }.items():
            out = tmp_path / name
            lock = write_lock(out, LockOwner(pid=sleeper.pid, host=socket.gethostname(),
                                             started="2026-12-18T10:00:00.000000Z", job="train"))
            assert main([*cmd, "--out", str(out)]) == 2, name
            err = capsys.readouterr().err
            assert f"{out} is in use by another monocd job: pid {sleeper.pid} on host {socket.gethostname()}" \
                   in err, (name, err)
            assert [p.name for p in out.iterdir()] == [LOCK_NAME] and lock.is_file(), name
        out = tmp_path / "m.onnx"
        (tmp_path / ".m.onnx.lock").write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(),
                                                           "started": "now", "job": "export"}))
        assert main(["export", "--ckpt", str(ckpt), "--out", str(out), "--no-verify"]) == 2
        assert f"{out} is in use by another monocd job: pid {sleeper.pid}" in capsys.readouterr().err
        assert not out.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_failed_train_start_leaves_no_run_folder(tiny_root, tmp_path, capsys):
    out = tmp_path / "runs" / "tiny"
    assert main(["train", TINY, "--data-root", str(tmp_path / "missing"), "--set", "data.synthetic=false",
                 "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    # in a folder that held something before, only that stays
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    assert main(["train", TINY, "--data-root", str(tiny_root), "--set", "data.synthetic=false", "--set",
                 "data.train_split=nosuchsplit", "--out", str(out)]) == 2
    capsys.readouterr()
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_a_failed_eval_or_analyze_start_leaves_no_folder(tiny_root, tmp_path, capsys):
    other = tmp_path / "other.pth"
    write_checkpoint(other, "model.head_conv=8")
    data = ["--data-root", str(tiny_root), "--set", "data.synthetic=false"]
    for cmd in ("eval", "analyze"):
        assert main([cmd, TINY, "--ckpt", str(other), *data, "--out", str(tmp_path / cmd)]) == 2
        assert "do not fit the network" in capsys.readouterr().err
        assert not (tmp_path / cmd).exists(), cmd


def test_a_failed_demo_synth_predict_or_export_start_leaves_nothing(ckpt, tmp_path, capsys):
    img = KITTI_FIXTURE / "training" / "image_2" / "000000.png"
    for name, cmd, expected in (
        ("demo", ["demo", "--no-probe", "--config", str(tmp_path / "missing.yaml")], "missing.yaml"),
        ("synth", ["synth", "--frames", "2", "--size", "8x8"], "--size 8x8"),
        ("predict", ["predict", "--ckpt", str(tmp_path / "missing.pth"), "--images", str(img), "--intrinsics",
                     "700,700,600,170"], "missing.pth"),
    ):
        out = tmp_path / "new" / name
        assert main([*cmd, "--out", str(out)]) == 2, name
        assert expected in capsys.readouterr().err, name
        assert not (tmp_path / "new").exists(), name
    assert main(["export", "--ckpt", str(tmp_path / "missing.pth"), "--out", str(tmp_path / "e" / "m.onnx")]) == 2
    assert "missing.pth" in capsys.readouterr().err and not (tmp_path / "e").exists()


def _iterations(path: Path, kind: str) -> list[int]:
    """The iterations of the ``kind`` records of ``metrics.jsonl``, complete lines only (a killed job may have
    left half a line)."""
    lines = path.read_text().split("\n")[:-1]
    return [r["iteration"] for r in map(json.loads, lines) if r["kind"] == kind]


@pytest.mark.slow
def test_kill_9_then_resume_logs_every_iteration_once_and_ends_on_the_uninterrupted_weights(tmp_path, capsys):
    from monocd.data.synthetic import generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, frames=16, seed=3, size=(256, 96), val_fraction=0.2)  # 13 train frames: 6 steps an epoch
    # timm's test_resnet: 15 MB checkpoints instead of resnet18's 175 MB, the same code paths
    args = ["train", TINY, "--data-root", str(root), "--set", "data.synthetic=false", "--set", "solver.epochs=2",
            "--set", "deterministic=true", "--set", "eval.interval=1", "--set", "model.backbone=test_resnet",
            "--set", "model.head_conv=8"]
    run = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "monocd.cli", *args, "--out", str(run)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    second_tried = False
    try:
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            if not second_tried and (run / LOCK_NAME).is_file():  # a second train into the same folder
                assert main([*args, "--out", str(run)]) == 2
                assert f"is in use by another monocd job: pid {proc.pid}" in capsys.readouterr().err
                second_tried = True
            metrics = run / "metrics.jsonl"
            if (run / "last.pth").is_file() and metrics.is_file() and \
                    max(_iterations(metrics, "train") or [0]) >= 8:
                proc.send_signal(signal.SIGKILL)  # two steps after the epoch-1 checkpoint, four before the next
                break
            time.sleep(0.01)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    assert second_tried
    ckpt = load_checkpoint(run / "last.pth")
    assert ckpt["iteration"] == 6, "the kill came too late: the next checkpoint was written"
    assert max(_iterations(run / "metrics.jsonl", "train")) > 6  # lines after the checkpoint, to be dropped
    assert json.loads((run / LOCK_NAME).read_text())["pid"] == proc.pid  # the dead job's lock is left

    resumed = subprocess.run([sys.executable, "-m", "monocd.cli", *args, "--out", str(run), "--resume"], cwd=REPO,
                             env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"was locked by pid {proc.pid} on host {socket.gethostname()}" in resumed.stderr
    assert "which is no longer running; taking the lock over" in resumed.stderr

    straight = tmp_path / "straight"
    assert main([*args, "--out", str(straight)]) == 0
    capsys.readouterr()

    for folder in (run, straight):
        assert _iterations(folder / "metrics.jsonl", "train") == list(range(1, 13)), folder
        assert [r["epoch"] for r in map(json.loads, (folder / "metrics.jsonl").read_text().splitlines())
                if r["kind"] == "val"] == [1, 2], folder
        assert not (folder / LOCK_NAME).exists()
    # the same losses step by step (all 13 named losses, exactly) ...
    losses = [[r["losses"] for r in map(json.loads, (f / "metrics.jsonl").read_text().splitlines())
               if r["kind"] == "train"] for f in (run, straight)]
    assert losses[0] == losses[1]
    # ... each epoch's evaluation once in log.txt, and the resume said once
    log = (run / "log.txt").read_text()
    for ep in (1, 2):
        assert log.count(f"== epoch {ep}: last model on val ==") == 1, log
    assert log.count("resumed from") == 1 and log.count("dropped what was logged after the checkpoint") == 1
    # and bit-for-bit the same final weights
    a, b = load_checkpoint(run / "last.pth")["model"], load_checkpoint(straight / "last.pth")["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
