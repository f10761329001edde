"""Run folders (monocd/engine/rundir.py): the lock, the output checks, the failed-start clean-up, the log rewind.

Unwritable folders: the tests run as root in CI, where ``chmod`` stops no write. :func:`unwritable_folder` then
makes the probe-file creation fail for that one folder (monkeypatched, as a read-only mount would); as another
user it is a real ``chmod 555``. The real permission check runs anyway in
``test_the_probe_meets_real_permissions_as_another_user`` (root drops to ``nobody`` in a subprocess).
"""

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from monocd.engine import rundir
from monocd.engine.rundir import LOCK_NAME, LockOwner, RunFolder, check_output, rewind_logs
from monocd.errors import MonocdError

REPO = Path(__file__).resolve().parents[2]


def unwritable_folder(folder: Path, monkeypatch) -> Path:
    """``folder`` made unwritable for this process: ``chmod 555``, and where that does not stop writes (root)
    the probe file's creation in it fails with EACCES."""
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o555)
    if os.access(folder, os.W_OK):  # root: the permission bits do not apply
        real = rundir._probe

        def probe(f: Path) -> None:
            if Path(f).resolve() == folder.resolve():
                raise PermissionError(errno.EACCES, "Permission denied", str(f))
            real(f)

        monkeypatch.setattr(rundir, "_probe", probe)
    return folder


def exited_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def write_lock(folder: Path, owner: LockOwner) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_NAME
    lock.write_text(json.dumps(owner.__dict__))
    return lock


def owner(pid: int, host: str | None = None, proc_start: str | None = None) -> LockOwner:
    return LockOwner(pid=pid, host=host or socket.gethostname(), started="2026-12-18T10:00:00.000000Z",
                     job="train", proc_start=proc_start)


# ------------------------------------------------------------------------------------------------ locks


def test_a_folder_locked_by_a_live_process_stops_the_second_job_naming_folder_pid_and_host(tmp_path):
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        lock = write_lock(tmp_path / "run", owner(sleeper.pid))
        before = lock.read_text()
        with pytest.raises(MonocdError) as err:
            with RunFolder(tmp_path / "run", job="train"):
                pytest.fail("the second job must not start")
        msg = str(err.value)
        assert str(tmp_path / "run") in msg and f"pid {sleeper.pid}" in msg and socket.gethostname() in msg
        assert "in use by another monocd job" in msg
        assert lock.read_text() == before  # the owner's lock is untouched
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_folder_held_by_this_process_refuses_a_second_claim(tmp_path):
    with RunFolder(tmp_path / "run", job="eval") as first:
        with pytest.raises(MonocdError, match=f"pid {os.getpid()}"):
            with RunFolder(tmp_path / "run", job="eval"):
                pass
        assert rundir.read_lock(first.lock) == first.owner
    assert not (tmp_path / "run" / LOCK_NAME).exists()  # released at the end


def test_a_stale_lock_of_an_exited_process_is_taken_over_with_a_message(tmp_path):
    dead = exited_pid()
    write_lock(tmp_path / "run", owner(dead))
    said = []
    with RunFolder(tmp_path / "run", job="train", log=said.append) as run:
        held = rundir.read_lock(run.lock)
        assert held.pid == os.getpid() and held.job == "train" and held.host == socket.gethostname()
    assert len(said) == 1 and f"pid {dead}" in said[0] and "no longer running" in said[0]
    assert not (tmp_path / "run" / LOCK_NAME).exists()
    assert [p.name for p in (tmp_path / "run").iterdir()] == []  # no stale copy left beside it


def test_a_reused_pid_and_a_zombie_count_as_dead(tmp_path):
    # our own pid, but recorded with another process start time: the pid was reused
    assert rundir.owner_alive(owner(os.getpid(), proc_start=rundir._proc_start(os.getpid())))
    assert not rundir.owner_alive(owner(os.getpid(), proc_start="1"))
    # a killed child its parent has not reaped yet is a zombie
    child = subprocess.Popen(["sleep", "60"])
    child.kill()
    os.waitid(os.P_PID, child.pid, os.WEXITED | os.WNOWAIT)  # dead, not reaped
    try:
        assert not rundir.owner_alive(owner(child.pid))
    finally:
        child.wait()


def test_a_lock_from_another_host_stops_the_job_and_says_which_file_to_delete(tmp_path):
    lock = write_lock(tmp_path / "run", owner(exited_pid(), host="another-host"))
    with pytest.raises(MonocdError) as err:
        RunFolder(tmp_path / "run", job="train").__enter__()
    assert "another-host" in str(err.value) and f"delete {lock}" in str(err.value)


def test_an_unreadable_lock_is_an_error_naming_it(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / LOCK_NAME).write_text("")
    with pytest.raises(MonocdError, match="lock file is unreadable.*delete the file"):
        rundir.acquire_lock(tmp_path / "run" / LOCK_NAME, job="train", target=tmp_path / "run")


def test_taking_over_a_dead_jobs_lock_removes_its_cut_atomic_saves_only(tmp_path):
    from monocd.io import atomic_save

    run = tmp_path / "run"
    atomic_save({"x": 1}, run / "last.pth")
    cut = run / ".last.pth.k2j3h4.tmp"  # what atomic_save leaves when killed mid-write
    cut.write_bytes(b"half")
    (run / ".notes.tmp").write_text("not an atomic save's")
    with RunFolder(run, job="train"):  # no stale lock: nothing is removed
        assert cut.is_file()
    write_lock(run, owner(exited_pid()))
    with RunFolder(run, job="train", log=lambda m: None):
        assert not cut.exists()
    assert sorted(p.name for p in run.iterdir()) == [".notes.tmp", "last.pth"]


def test_release_leaves_a_lock_that_another_job_took_over(tmp_path):
    with RunFolder(tmp_path / "run", job="train") as run:
        other = owner(12345)
        run.lock.write_text(json.dumps(other.__dict__))  # taken over meanwhile (e.g. we were thought dead)
    assert rundir.read_lock(tmp_path / "run" / LOCK_NAME) == other


# ------------------------------------------------------------------------------------- failed starts


def test_a_failed_start_removes_the_folder_it_created_and_its_new_parents(tmp_path):
    out = tmp_path / "a" / "b" / "run"
    with pytest.raises(MonocdError, match="bad input"):
        with RunFolder(out, job="train"):
            (out / "config.yaml").write_text("x")
            (out / "tb").mkdir()
            (out / "tb" / "events").write_text("x")
            raise MonocdError("bad input")
    assert not (tmp_path / "a").exists()


def test_a_failed_start_in_an_existing_folder_removes_only_what_it_created(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.pth").write_text("old")
    (out / "notes").mkdir()
    with pytest.raises(MonocdError):
        with RunFolder(out, job="train"):
            (out / "last.pth").write_text("rewritten")  # existed: stays (rewritten)
            (out / "metrics.jsonl").write_text("{}\n")
            (out / "notes" / "new.txt").write_text("x")  # inside an old folder: stays
            raise MonocdError("bad input")
    assert sorted(p.name for p in out.iterdir()) == ["last.pth", "notes"]
    assert (out / "notes" / "new.txt").is_file()


def test_after_the_start_or_on_a_crash_the_folder_is_kept(tmp_path):
    with pytest.raises(MonocdError):
        with RunFolder(tmp_path / "started", job="train") as run:
            (tmp_path / "started" / "metrics.jsonl").write_text("{}\n")
            run.started()
            raise MonocdError("non-finite losses")
    with pytest.raises(KeyboardInterrupt):
        with RunFolder(tmp_path / "crashed", job="train"):
            (tmp_path / "crashed" / "metrics.jsonl").write_text("{}\n")
            raise KeyboardInterrupt
    for name in ("started", "crashed"):
        assert [p.name for p in (tmp_path / name).iterdir()] == ["metrics.jsonl"], name


def test_mark_started_reaches_the_folder_this_process_holds_only(tmp_path):
    rundir.mark_started(tmp_path / "nothing-held")  # no-op
    with RunFolder(tmp_path / "run", job="train") as run:
        rundir.mark_started(tmp_path / "other")
        assert not run.is_started
        rundir.mark_started(tmp_path / "." / "run")  # the same folder, spelled otherwise
        assert run.is_started


def test_a_failed_file_output_removes_the_new_file_and_keeps_an_old_one(tmp_path):
    new = tmp_path / "out" / "model.onnx"
    with pytest.raises(MonocdError):
        with RunFolder(new, job="export", kind="file") as run:
            assert run.lock == tmp_path / "out" / ".model.onnx.lock"
            new.write_bytes(b"half")
            (tmp_path / "out" / "other.txt").write_text("not ours to judge")
            raise MonocdError("export failed")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["other.txt"]
    old = tmp_path / "old.onnx"
    old.write_bytes(b"old")
    with pytest.raises(MonocdError):
        with RunFolder(old, job="export", kind="file"):
            raise MonocdError("export failed")
    assert old.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["old.onnx", "out"]


# ------------------------------------------------------------------------------------- output checks


def test_an_output_under_a_regular_file_is_refused(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    for kind, path in (("dir", f / "run"), ("file", f / "m.onnx"), ("dir", f / "a" / "b")):
        with pytest.raises(MonocdError, match=f"--out {path}: {f} is a regular file"):
            check_output(path, flag="--out", kind=kind)
    with pytest.raises(MonocdError, match="exists and is a regular file, expected a folder"):
        check_output(f, flag="--out")
    with pytest.raises(MonocdError, match="is a folder, expected a file name"):
        check_output(tmp_path, flag="--out", kind="file")


def test_an_unwritable_folder_is_refused_and_the_probe_leaves_nothing(tmp_path, monkeypatch):
    ro = unwritable_folder(tmp_path / "ro", monkeypatch)
    for kind, path in (("dir", ro), ("dir", ro / "new" / "run"), ("file", ro / "m.onnx")):
        with pytest.raises(MonocdError, match=f"cannot write in the folder {ro} "):
            check_output(path, flag="--out", kind=kind)
    ok = tmp_path / "ok"
    ok.mkdir()
    assert check_output(ok / "run", flag="--out") == ok / "run"
    assert list(ok.iterdir()) == [] and not (ok / "run").exists()  # probe removed, nothing created


def test_the_probe_meets_real_permissions_as_another_user(tmp_path):
    # A plain interpreter as the user nobody, importing rundir from this tree (it imports no torch).
    if os.geteuid() != 0 or not Path("/usr/bin/python3").is_file():
        pytest.skip("needs root (to run a subprocess as another user) and /usr/bin/python3")
    base = Path(tempfile.mkdtemp(prefix="monocd-probe-"))
    try:
        base.chmod(0o755)
        ro, rw = base / "ro", base / "rw"
        ro.mkdir(mode=0o555)
        rw.mkdir()
        rw.chmod(0o777)
        code = ("import sys; from monocd.engine.rundir import check_output\n"
                "from monocd.errors import MonocdError\n"
                "for p in sys.argv[1:]:\n"
                "    try: check_output(p, flag='--out'); print('ok', p)\n"
                "    except MonocdError as e: print('error', e)\n")
        res = subprocess.run(["/usr/bin/python3", "-c", code, str(ro / "run"), str(rw / "run")], user=65534,
                             env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, capture_output=True,
                             text=True, cwd="/")
        if res.returncode and "Permission denied" in res.stderr and "monocd" in res.stderr:
            pytest.skip(f"the tree is not readable by nobody: {res.stderr[-200:]}")
        assert res.returncode == 0, res.stderr
        lines = res.stdout.splitlines()
        assert lines[0].startswith(f"error --out {ro / 'run'}: cannot write in the folder {ro} (Permission denied)")
        assert lines[1] == f"ok {rw / 'run'}"
        assert list(rw.iterdir()) == []
    finally:
        shutil.rmtree(base)


def test_free_disk_is_checked_where_the_size_is_known(tmp_path, monkeypatch):
    monkeypatch.setattr(rundir, "_free_bytes", lambda folder: 10 * 2**20)
    assert check_output(tmp_path / "run", flag="--out", need_bytes=10 * 2**20) == tmp_path / "run"
    with pytest.raises(MonocdError, match=r"--out .*: checkpoints need about 12.0 MB, but the disk of .* has "
                                          r"10.0 MB free"):
        check_output(tmp_path / "run", flag="--out", need_bytes=12 * 2**20, what="checkpoints")


def test_checkpoint_and_onnx_sizes_from_the_parameter_count(tmp_path):
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    # state: linear 3*2 + 2, batch norm weight 2 + bias 2 + running mean 2 + var 2 (float32) + num_batches (int64)
    weights = (8 + 8) * 4 + 8
    assert rundir.weight_bytes(net) == weights
    # Adam's two moments per trained float parameter: 8 + 4 parameters
    assert rundir.checkpoint_bytes(net) == weights + 2 * 12 * 4
    net[0].weight.requires_grad_(False)
    assert rundir.checkpoint_bytes(net) == weights + 2 * 6 * 4
    # last.pth + best.pth + a temporary copy, less the files already there
    assert rundir.checkpoint_space(tmp_path, 100) == 300
    (tmp_path / "last.pth").write_bytes(b"x" * 90)
    assert rundir.checkpoint_space(tmp_path, 100) == 210


# ----------------------------------------------------------------------------------------- log rewind


def test_rewind_cuts_both_logs_back_to_the_checkpoints_sizes(tmp_path):
    metrics = b'{"iteration": 1}\n{"iteration": 2}\n'
    log = b"started\n"
    (tmp_path / "metrics.jsonl").write_bytes(metrics)
    (tmp_path / "log.txt").write_bytes(log)
    sizes = rundir.log_sizes(tmp_path)
    assert sizes == {"metrics.jsonl": len(metrics), "log.txt": len(log)}
    (tmp_path / "metrics.jsonl").write_bytes(metrics + b'{"iteration": 3}\n{"iteration": 4}\n{"itera')
    (tmp_path / "log.txt").write_bytes(log + b"== epoch 1 ==\n")
    said = []
    dropped = rewind_logs(tmp_path, {"iteration": 2, rundir.LOG_SIZES_KEY: sizes}, log=said.append)
    assert dropped == {"metrics.jsonl": 3, "log.txt": 1}  # two lines and the one cut by the kill
    assert (tmp_path / "metrics.jsonl").read_bytes() == metrics and (tmp_path / "log.txt").read_bytes() == log
    assert said == ["dropped what was logged after the checkpoint (iteration 2): 3 line(s) of metrics.jsonl, "
                    "1 line(s) of log.txt"]
    # nothing to drop: nothing said
    assert rewind_logs(tmp_path, {"iteration": 2, rundir.LOG_SIZES_KEY: sizes}, log=said.append) == {}
    assert len(said) == 1


def test_rewind_empties_a_log_that_did_not_exist_at_the_checkpoint(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 5}\n')
    (tmp_path / "log.txt").write_text("after\n")
    assert rewind_logs(tmp_path, {"iteration": 4, rundir.LOG_SIZES_KEY: {"log.txt": 0}}) == {
        "metrics.jsonl": 1, "log.txt": 1}
    assert (tmp_path / "metrics.jsonl").read_text() == "" and (tmp_path / "log.txt").read_text() == ""


def test_rewind_of_an_old_checkpoint_filters_metrics_by_iteration(tmp_path):
    lines = ['{"kind": "train", "iteration": 3}', '{"kind": "val", "iteration": 4, "epoch": 1}', "[1, 2]",
             '{"kind": "train", "iteration": 5}', '{"kind": "note"}', '{"kind": "train", "iteration": 6}']
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + '\n{"kind": "tr')
    (tmp_path / "log.txt").write_text("kept as it is\n")
    assert rewind_logs(tmp_path, {"iteration": 4}) == {"metrics.jsonl": 3}
    assert (tmp_path / "metrics.jsonl").read_text().splitlines() == [lines[0], lines[1], lines[2], lines[4]]
    assert (tmp_path / "log.txt").read_text() == "kept as it is\n"


def test_train_records_the_log_sizes_in_each_checkpoint(tmp_path):
    from monocd.data.synthetic import generate_dataset
    from monocd.engine.checkpoint import load_checkpoint
    from monocd.engine.config import load_config
    from monocd.engine.trainer import train

    root = tmp_path / "data"
    generate_dataset(root, frames=4, seed=3, size=(256, 96), val_fraction=0.25)
    cfg = load_config("configs/tiny_cpu.yaml", [f"data.root={root}", "data.synthetic=false"])
    out = tmp_path / "run"
    train(cfg, out, progress=False, log=lambda s: None, device="cpu", stop_at=1)
    ckpt = load_checkpoint(out / "last.pth")
    size = (out / "metrics.jsonl").stat().st_size
    assert ckpt[rundir.LOG_SIZES_KEY]["metrics.jsonl"] == size > 0
    # log.txt's one line ("trained 1 iterations ...") came after the checkpoint: the file did not exist then
    assert "log.txt" not in ckpt[rundir.LOG_SIZES_KEY]
    assert (out / "log.txt").read_text().startswith("trained 1 iterations")


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
