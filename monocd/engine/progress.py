"""Progress bars and run logs that also work piped to a file.

On a terminal :func:`progress_bar` is a tqdm bar of the terminal's width (100 columns when the terminal
reports none, where tqdm's ``dynamic_ncols`` drew nothing). Piped to a file it is a fixed 100-column bar
refreshed at most every ``PIPE_INTERVAL_S`` seconds, each refresh on its own line (no carriage returns), so
``tail -f`` and log files show it. :class:`RunLog` prints a message (flushed) and appends it to the run
folder's ``log.txt``; with a bar running it clears the bar first so the two do not share a line.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import IO

#: Seconds between two refreshes of a bar written to a file or a pipe.
PIPE_INTERVAL_S = 10.0
PIPE_COLUMNS = 100


class _LineStream:
    """A stream that turns tqdm's carriage-return refreshes into whole lines."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        for part in text.replace("\r", "\n").split("\n"):
            if part.strip():
                self.stream.write(part.rstrip() + "\n")
        self.stream.flush()
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", initial: int = 0,
                 stream: IO[str] | None = None):
    """A tqdm bar on ``stream`` (default stderr) that is readable on a terminal and in a file."""
    from tqdm import tqdm

    stream = stream or sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        cols = shutil.get_terminal_size((PIPE_COLUMNS, 24)).columns
        kw = dict(ncols=cols if cols >= 40 else PIPE_COLUMNS, mininterval=0.5, file=stream)
    else:
        kw = dict(ncols=PIPE_COLUMNS, mininterval=PIPE_INTERVAL_S, file=_LineStream(stream), ascii=True)
    return tqdm(iterable, total=total, desc=desc, initial=initial, **kw)


def say(message: str) -> None:
    """``print`` flushed at once (so piped output keeps its order with the bars on stderr)."""
    print(message, flush=True)


class RunLog:
    """A log function: prints (or calls ``echo``) and appends the message to ``path`` (created with its folder).

    ``bar``: a running progress bar to clear before the message and redraw after it.
    """

    def __init__(self, path: str | Path | None, echo=say) -> None:
        self.path = Path(path) if path is not None else None
        self.echo = echo
        self.bar = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, message: str) -> None:
        if self.bar is not None:
            self.bar.clear()
        self.echo(message)
        if self.bar is not None:
            self.bar.refresh()
        if self.path is not None:
            with self.path.open("a") as f:
                f.write(message + "\n")

    def to_file(self, message: str) -> None:
        """Append to ``log.txt`` only (e.g. long tables already summarised on screen)."""
        if self.path is not None:
            with self.path.open("a") as f:
                f.write(message + "\n")
