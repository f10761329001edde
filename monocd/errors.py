"""Error types shared by the whole package.

Every error caused by user input derives from :class:`MonocdError`; the command line prints those without a
traceback. Errors about a file name the file and, where there is one, the 1-based line number.
"""

from __future__ import annotations

from pathlib import Path


class MonocdError(Exception):
    """An error caused by user input (a file, a flag, a config value)."""


class FileFormatError(MonocdError, ValueError):
    """A file that does not follow its format: says which file, which line and what was expected."""

    def __init__(self, path: str | Path, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        self.message = message
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {message}")


class ConfigError(MonocdError, ValueError):
    """A config key or value that is wrong; names the dotted key."""
