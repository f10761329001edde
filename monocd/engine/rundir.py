"""Run folders that belong to one job, and output paths checked before any work.

Three things a command that writes results needs, in one place:

- :func:`check_output`: the output path can be written, checked before the work starts (minutes of training or
  export otherwise end in a traceback): no regular file in the way, the folder really writable (a probe file is
  created and removed: ``os.access`` says yes to root on a read-only mount and to everyone on some network
  filesystems), and, where the command knows what it will write, enough free disk.
- :class:`RunFolder`: an exclusive lock of the output (``<folder>/.monocd.lock``, or ``.<name>.lock`` beside an
  output file), taken atomically with ``O_CREAT | O_EXCL`` and holding the owner's pid, host, start time and
  command. A second job into a locked folder stops at once, naming the folder and the owner; a lock whose pid
  is dead on this host (``kill -9``, a crash) is taken over with a message. A lock from another host cannot be
  judged from here: it stops the job, and the message says which file to delete if that job is gone.
  A **failed start** leaves nothing behind: when the job raises a :class:`MonocdError` (bad input: a missing
  data root, a checkpoint of another network, ...) before it calls :meth:`RunFolder.started`, everything it
  created in the folder (and the folder itself, when the job made it) is removed; files that were there before
  are left. Other exceptions (a crash, Ctrl-C) and failures after the start leave the folder as it is, to be
  looked at or resumed.
- :func:`log_sizes` / :func:`rewind_logs`: a checkpoint records the sizes of ``metrics.jsonl`` and ``log.txt``
  when it is written; ``train --resume`` cuts both back to them, so that what a killed job logged after its
  last checkpoint (and logs again when resumed) appears once. Taking over a dead job's lock also removes the
  temporary files of the atomic saves the kill cut short (:func:`remove_partial_saves`).

This module imports no torch and no other engine module (the tests run it under a plain interpreter as another
user, where a folder's permissions really apply).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from monocd.errors import MonocdError

#: The lock file of a run folder.
LOCK_NAME = ".monocd.lock"
#: Name prefix of the probe files :func:`check_output` creates and removes.
PROBE_PREFIX = ".monocd-probe-"
#: The run logs a checkpoint records the sizes of (and ``--resume`` cuts back).
RUN_LOGS = ("metrics.jsonl", "log.txt")
#: The checkpoint entry holding :func:`log_sizes`.
LOG_SIZES_KEY = "log_sizes"


def _warn(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------------------------
# output paths
# --------------------------------------------------------------------------------------------------------------


def _nearest_existing(path: Path) -> Path:
    """``path`` itself when it exists, else its nearest existing parent."""
    for p in (path, *path.parents):
        if p.exists():
            return p
    return Path("/")


def _probe(folder: Path) -> None:
    """Create, write and remove a file in ``folder``; raises the ``OSError`` of whichever step fails."""
    name = folder / f"{PROBE_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
    fd = os.open(name, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    try:
        os.write(fd, b"x")
    finally:
        os.close(fd)
        os.unlink(name)


def _free_bytes(folder: Path) -> int:
    return shutil.disk_usage(folder).free


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def check_output(path: str | Path, *, flag: str, kind: str = "dir", need_bytes: int | None = None,
                 what: str = "the output") -> Path:
    """``path`` as a :class:`Path` once it can be created as a folder (``kind='dir'``) or written as a file
    (``kind='file'``); otherwise a :class:`MonocdError` naming ``flag`` and the path.

    Checked: no regular file where the folder (or a parent) should be, no folder where the file should be; the
    folder that will receive the output (the nearest existing one) takes a new file (a probe file is created
    and removed, since permission bits do not tell: root ignores them, read-only mounts and quotas do not show
    in them); with ``need_bytes``, at least that much free disk there (``what`` names it in the message).
    """
    p = Path(path)
    if kind == "dir" and p.exists() and not p.is_dir():
        raise MonocdError(f"{flag} {p}: exists and is a regular file, expected a folder")
    if kind == "file" and p.is_dir():
        raise MonocdError(f"{flag} {p}: is a folder, expected a file name")
    start = p.absolute() if kind == "dir" else p.absolute().parent
    for parent in (start, *start.parents):
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise MonocdError(f"{flag} {p}: {parent} is a regular file, so nothing can be written under it")
        break
    folder = _nearest_existing(start)
    try:
        _probe(folder)
    except OSError as err:
        raise MonocdError(f"{flag} {p}: cannot write in the folder {folder} ({err.strerror or err}); "
                          "choose another output path or fix its permissions") from None
    if need_bytes is not None:
        require_free_space(p, need_bytes, flag=flag, what=what)
    return p


def require_free_space(path: str | Path, need_bytes: int, *, flag: str, what: str) -> None:
    """A :class:`MonocdError` when the filesystem of ``path`` has less than ``need_bytes`` free."""
    folder = _nearest_existing(Path(path).absolute())
    free = _free_bytes(folder)
    if free < need_bytes:
        raise MonocdError(f"{flag} {path}: {what} need about {_size(need_bytes)}, but the disk of {folder} has "
                          f"{_size(free)} free")


def weight_bytes(module: Any) -> int:
    """Bytes of a network's state (parameters and buffers) as ``torch.save`` stores it (an ONNX file's weights
    are the same values)."""
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


def checkpoint_bytes(module: Any) -> int:
    """Estimated size of a training checkpoint of ``module``: its state plus Adam's two moments per trained
    floating-point parameter (the optimizer state dominates the rest)."""
    moments = sum(2 * p.numel() * p.element_size() for p in module.parameters()
                  if p.requires_grad and p.is_floating_point())
    return weight_bytes(module) + moments


def checkpoint_space(out_dir: str | Path, one_checkpoint: int, names: tuple[str, ...] = ("last.pth", "best.pth")
                     ) -> int:
    """Free bytes a training run needs in ``out_dir``: every file of ``names`` plus the temporary copy an atomic
    save writes beside the old file, less what the files there now already take (they are replaced)."""
    there = sum((Path(out_dir) / n).stat().st_size for n in names if (Path(out_dir) / n).is_file())
    return max(0, (len(names) + 1) * one_checkpoint - there)


# --------------------------------------------------------------------------------------------------------------
# locks
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LockOwner:
    """What a lock file holds: who took it and when."""

    pid: int
    host: str
    started: str  # UTC, ISO 8601 with microseconds: with pid and host it names one job
    job: str
    proc_start: str | None = None  # the process's start in clock ticks since boot (/proc): catches pid reuse

    def describe(self) -> str:
        return f"pid {self.pid} on host {self.host} ({self.job}, started {self.started})"

    @staticmethod
    def mine(job: str) -> LockOwner:
        now = time.time()
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now % 1 * 1e6):06d}Z"
        return LockOwner(pid=os.getpid(), host=socket.gethostname(), started=stamp, job=job,
                         proc_start=_proc_start(os.getpid()))


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first), or None without /proc."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()


def _proc_start(pid: int) -> str | None:
    fields = _proc_stat(pid)
    return fields[19] if fields and len(fields) > 19 else None  # field 22 of proc(5): starttime


def owner_alive(owner: LockOwner) -> bool:
    """Whether the lock's owner may still run. Only a process of this host can be judged dead: its pid is gone,
    a zombie, or now another process (a different start time)."""
    if owner.host != socket.gethostname():
        return True
    try:
        os.kill(owner.pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    fields = _proc_stat(owner.pid)
    if fields is not None:
        if fields[0] in ("Z", "X"):  # zombie, dead
            return False
        if owner.proc_start is not None and len(fields) > 19 and fields[19] != owner.proc_start:
            return False
    return True


def read_lock(lock: Path, *, wait_s: float = 1.0) -> LockOwner | None:
    """The owner recorded in ``lock``; None when there is no lock file. A file another job has just created
    may still be empty: it is read again for up to ``wait_s`` before it counts as unreadable (an error)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            text = lock.read_text()
        except FileNotFoundError:
            return None
        try:
            d = json.loads(text)
            return LockOwner(pid=int(d["pid"]), host=str(d["host"]), started=str(d["started"]), job=str(d["job"]),
                             proc_start=d.get("proc_start"))
        except (ValueError, KeyError, TypeError):
            if time.monotonic() > deadline:
                raise MonocdError(f"{lock}: the lock file is unreadable ({text[:60]!r}); if no monocd job is "
                                  "writing into this folder, delete the file and start again") from None
            time.sleep(0.05)


def _create_lock(lock: Path, owner: LockOwner) -> bool:
    """Atomically create ``lock`` holding ``owner``; False when it exists."""
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(asdict(owner)) + "\n")
        f.flush()
        os.fsync(f.fileno())
    return True


def _take_over(lock: Path, stale: LockOwner) -> bool:
    """Remove the stale lock ``stale``; False when the file no longer holds it (another job took it over
    first, in which case that job's lock is put back)."""
    aside = lock.with_name(f"{lock.name}.stale-{os.getpid()}-{secrets.token_hex(3)}")
    try:
        os.rename(lock, aside)  # atomic: of two jobs taking over, one gets FileNotFoundError
    except FileNotFoundError:
        return False
    try:
        moved = read_lock(aside, wait_s=0.0)
    except MonocdError:
        moved = None
    if moved != stale:
        try:
            os.link(aside, lock)  # not the stale lock: a live job's, give it back unless a third job holds one
        except FileExistsError:
            pass
        os.unlink(aside)
        return False
    os.unlink(aside)
    return True


def acquire_lock(lock: Path, *, job: str, target: Path, log: Callable[[str], None] = _warn
                 ) -> tuple[LockOwner, LockOwner | None]:
    """Take ``lock`` for this process (see the module docstring); returns the owner written into it and the
    dead job whose lock was taken over (None when the lock was free)."""
    owner = LockOwner.mine(job)
    stale: LockOwner | None = None
    for _ in range(5):
        if _create_lock(lock, owner):
            return owner, stale
        held = read_lock(lock)
        if held is None:
            continue  # released in between
        if owner_alive(held):
            where = "" if held.host == owner.host else \
                f"; it runs on another host, so if it is gone, delete {lock} and start again"
            raise MonocdError(f"{target} is in use by another monocd job: {held.describe()}{where}. "
                              "Wait for it to end, or write into another folder")
        if _take_over(lock, held):
            stale = held
            log(f"monocd: {target} was locked by {held.describe()}, which is no longer running; "
                "taking the lock over")
    raise MonocdError(f"{target}: could not take the lock {lock} (other jobs keep taking it)")


def release_lock(lock: Path, owner: LockOwner) -> None:
    """Remove ``lock`` if it still holds ``owner`` (a lock taken over meanwhile is left alone)."""
    try:
        if read_lock(lock, wait_s=0.0) == owner:
            lock.unlink()
    except (MonocdError, OSError):
        pass


#: The run folders this process holds, by resolved path (see :func:`mark_started`).
_HELD: dict[Path, RunFolder] = {}


class RunFolder:
    """``with RunFolder(out, job="train") as run:``: the output checked, locked for this job, and on a failed
    start cleaned of what the job created (module docstring).

    ``kind='dir'``: ``path`` is the run folder (created when missing; the lock is ``path/.monocd.lock``).
    ``kind='file'``: ``path`` is one output file (the lock is ``.<name>.lock`` beside it; a failed start removes
    the file when it was not there before). ``need_bytes`` / ``what``: the free-disk check of
    :func:`check_output`. ``log``: where the take-over of a stale lock is reported (stderr).
    """

    def __init__(self, path: str | Path, *, job: str, flag: str = "--out", kind: str = "dir",
                 need_bytes: int | None = None, what: str = "the output", log: Callable[[str], None] = _warn) -> None:
        self.path = Path(path)
        self.job, self.flag, self.kind, self.need_bytes, self.what, self.log = job, flag, kind, need_bytes, what, log
        self.folder = self.path if kind == "dir" else self.path.parent
        self.lock = self.folder / (LOCK_NAME if kind == "dir" else f".{self.path.name}.lock")
        self.owner: LockOwner | None = None
        self.is_started = False
        self._made: list[Path] = []  # folders this job created, deepest first
        self._before: set[str] = set()

    def __enter__(self) -> RunFolder:
        check_output(self.path, flag=self.flag, kind=self.kind, need_bytes=self.need_bytes, what=self.what)
        missing = [p for p in (self.folder.absolute(), *self.folder.absolute().parents) if not p.exists()]
        self.folder.mkdir(parents=True, exist_ok=True)
        self._made = missing
        self.owner, dead = acquire_lock(self.lock, job=self.job, target=self.path, log=self.log)
        if dead is not None and self.kind == "dir":
            remove_partial_saves(self.folder)
        self._before = set(os.listdir(self.folder)) if self.kind == "dir" else \
            ({self.path.name} if self.path.exists() else set())
        if self.kind == "dir":
            _HELD[self.folder.resolve()] = self
        return self

    def started(self) -> None:
        """From here on a failure leaves the folder's contents (they are the job's results or its diagnosis)."""
        self.is_started = True

    def __exit__(self, exc_type, exc, tb) -> bool:
        if _HELD.get(self.folder.resolve()) is self:
            del _HELD[self.folder.resolve()]
        clean = isinstance(exc, MonocdError) and not self.is_started
        try:
            if clean:
                self._remove_created()
        finally:
            if self.owner is not None:
                release_lock(self.lock, self.owner)
        if clean:
            for folder in self._made:  # deepest first, and only when empty: what another process put there stays
                try:
                    folder.rmdir()
                except OSError:
                    break
        return False

    def _remove_created(self) -> None:
        """Remove the entries of the folder that were not there when the job took it (the lock aside)."""
        if not self.folder.is_dir():
            return
        names = set(os.listdir(self.folder)) - self._before - {self.lock.name}
        if self.kind == "file":
            names &= {self.path.name}
        for name in names:
            p = self.folder / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)


def remove_partial_saves(folder: Path) -> list[str]:
    """Remove the temporary files of atomic saves (:func:`monocd.io.atomic_save`: ``.<name>.<random>.tmp``)
    that a killed job left in ``folder``; returns their names. Called only after taking over that job's lock,
    when nothing else writes there."""
    names = sorted(p.name for p in folder.glob(".*.tmp") if p.is_file() and p.name.count(".") >= 3)
    for name in names:
        (folder / name).unlink(missing_ok=True)
    return names


def mark_started(folder: str | Path) -> None:
    """:meth:`RunFolder.started` for the run folder ``folder`` when this process holds it (a no-op otherwise:
    the trainer calls this without knowing whether a command locked its folder)."""
    run = _HELD.get(Path(folder).resolve())
    if run is not None:
        run.started()


# --------------------------------------------------------------------------------------------------------------
# logs of a resumed run
# --------------------------------------------------------------------------------------------------------------


def log_sizes(out_dir: str | Path) -> dict[str, int]:
    """The byte sizes of the run logs in ``out_dir`` now (a checkpoint stores them under ``LOG_SIZES_KEY``)."""
    return {name: (Path(out_dir) / name).stat().st_size for name in RUN_LOGS if (Path(out_dir) / name).is_file()}


def rewind_logs(out_dir: str | Path, ckpt: Mapping[str, Any], *, log: Callable[[str], None] | None = None
                ) -> dict[str, int]:
    """Cut ``metrics.jsonl`` and ``log.txt`` of ``out_dir`` back to what they held when ``ckpt`` was written;
    returns the number of lines dropped per file.

    The checkpoint's :func:`log_sizes` say where; a log missing from them did not exist then and is emptied. A
    checkpoint written before the sizes were recorded: ``metrics.jsonl`` keeps the lines whose ``iteration`` is
    at most the checkpoint's, ``log.txt`` is left as it is. ``log``: told what was dropped, if anything.
    """
    out_dir = Path(out_dir)
    sizes = ckpt.get(LOG_SIZES_KEY)
    dropped: dict[str, int] = {}
    for name in RUN_LOGS:
        path = out_dir / name
        if not path.is_file():
            continue
        data = path.read_bytes()
        if isinstance(sizes, Mapping):
            keep = int(sizes.get(name, 0))
            if len(data) <= keep:
                continue
            tail = data[keep:]
            dropped[name] = tail.count(b"\n") + (not tail.endswith(b"\n"))
            os.truncate(path, keep)
        elif name == "metrics.jsonl" and "iteration" in ckpt:
            kept, n = [], 0
            for line in data.splitlines(keepends=True):
                complete = line.endswith(b"\n")  # a line cut by the kill is not
                try:
                    record = json.loads(line) if complete else None
                except ValueError:
                    record = None
                it = record.get("iteration") if isinstance(record, dict) else None
                if not complete or (isinstance(it, (int, float)) and it > ckpt["iteration"]):
                    n += 1
                else:
                    kept.append(line)
            if n:
                dropped[name] = n
                path.write_bytes(b"".join(kept))
    if log is not None and dropped:
        log(f"dropped what was logged after the checkpoint (iteration {ckpt.get('iteration', '?')}): "
            + ", ".join(f"{n} line(s) of {name}" for name, n in dropped.items()))
    return dropped
