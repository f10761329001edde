"""Output paths checked before any work starts: a command that would fail to write after minutes of work
(a folder asked under a regular file, a file asked where a folder is) says so at once, naming the flag."""

from __future__ import annotations

import os
from pathlib import Path

from monocd.errors import MonocdError


def check_output(path: str | Path, *, flag: str, kind: str = "dir") -> Path:
    """``path`` as a :class:`Path` once it can be created as a folder (``kind='dir'``) or written as a file
    (``kind='file'``): no regular file in the way, the nearest existing parent a writable folder."""
    p = Path(path)
    if kind == "dir" and p.exists() and not p.is_dir():
        raise MonocdError(f"{flag} {p}: exists and is a regular file, expected a folder")
    if kind == "file" and p.is_dir():
        raise MonocdError(f"{flag} {p}: is a folder, expected a file name")
    for parent in p.absolute().parents:
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise MonocdError(f"{flag} {p}: {parent} is a regular file, so nothing can be written under it")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise MonocdError(f"{flag} {p}: the folder {parent} is not writable")
        break
    return p
