"""Many KITTI label / result files parsed at once, vectorised, with the values and errors of :func:`read_label`.

Scoring KITTI val reads 2 x 3769 files, about 76,600 lines: parsed line by line in Python
(:func:`~monocd.data.kitti.parse_label_line`, 15 ``float`` calls each) that took five times as long as the
scoring itself. :func:`read_label_files` reads every file's bytes, joins them and does the rest with numpy
over the whole byte buffer: token boundaries from the whitespace mask, the tokens of each line from the
newline positions, and the numbers from their digits (:func:`_numbers`).

The per-line parser stays the reference. The fast path decides nothing that it is not sure of: any file
with something it does not recognise (a line of the wrong length, a token that is not a plain decimal
and that ``float`` refuses or reads as inf / nan, an occlusion that is not an integer, an unknown type, a
control or non-ASCII byte) is parsed again by :func:`~monocd.data.kitti.parse_label_line`, line by line,
which yields exactly today's objects and error messages (file, line, field, what was expected). Tokens that
``float`` accepts but that are not plain decimals (``1e-3``, ``1_0``, more than 15 digits) are converted by
``float`` itself, one by one.

Why the numbers are exact: a plain decimal ``[+-]digits[.digits]`` of at most 15 characters besides the
sign is an integer mantissa ``m < 10**15 < 2**53`` over ``10**k`` with ``k < 15``; both are exact doubles, so ``m / 10**k`` is the
correctly rounded value, which is what ``float`` returns (the classic fast path of decimal-to-binary
conversion).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from monocd.data.kitti import (
    KITTI_TYPES,
    KittiObject,
    LabelArrays,
    objects_to_arrays,
    parse_label_line,
    read_label,
)
from monocd.errors import FileFormatError

#: Longest token the vectorised number parser reads (longer ones go through ``float``).
_MAX_WIDTH = 16
#: Most digits (the decimal point counted as one) of a token the vectorised parser reads exactly.
_MAX_DIGITS = 15
_NOT_FOUND = "label file not found"
# byte classes of a numeric token: 0 digit, 1 '.', 2 '-', 3 '+', 4 anything else
_CLASS = np.full(256, 4, dtype=np.uint8)
_CLASS[ord("0"):ord("9") + 1] = 0
_CLASS[ord(".")], _CLASS[ord("-")], _CLASS[ord("+")] = 1, 2, 3
_POW10 = 10.0 ** np.arange(_MAX_WIDTH + 2)


class LabelFiles:
    """Label files parsed together, ``F`` files in the order asked for.

    ``frames[i]`` holds the objects of the lines of file ``i`` that parsed (all of them in a good file),
    ``lines[i]`` their 1-based line numbers, ``errors[i]`` one error per malformed line in line order (or
    the single "label file not found" of a missing file; ``found[i]`` is then ``False``). :meth:`table` has
    every object in one :class:`LabelArrays`, which is how the bulk parser makes them: the per-file views are
    only made when asked for. ``known_types`` and ``require_score`` are the options of the parse.
    """

    def __init__(self, paths: list[str | Path], errors: list[list[FileFormatError]], found: list[bool], *,
                 known_types: tuple[str, ...] | None, require_score: bool,
                 table: tuple[LabelArrays, np.ndarray, np.ndarray] | None = None,
                 frames: list[LabelArrays] | None = None, lines: list[np.ndarray] | None = None) -> None:
        self.paths, self.errors, self.found = paths, errors, found
        self.known_types, self.require_score = known_types, require_score
        self._table, self._frames, self._lines = table, frames, lines

    @property
    def frames(self) -> list[LabelArrays]:
        if self._frames is None:
            self._frames, self._lines = _split(*self.table(), len(self.paths))
        return self._frames

    @property
    def lines(self) -> list[np.ndarray]:  # [F] of [N_i] int64
        if self._lines is None:
            self._frames, self._lines = _split(*self.table(), len(self.paths))
        return self._lines

    def table(self) -> tuple[LabelArrays, np.ndarray, np.ndarray]:
        """Every object of every file in one :class:`LabelArrays` ([N]), its file index [N] and line [N]."""
        if self._table is None:
            frames, lines = self._frames, self._lines
            counts = [len(a) for a in frames]
            table = LabelArrays(
                types=[t for a in frames for t in a.types],
                **{name: np.concatenate([getattr(a, name) for a in frames]) if frames
                   else getattr(objects_to_arrays([]), name)
                   for name in ("truncated", "occluded", "alpha", "box2d", "dims", "location", "ry", "score")})
            line = np.concatenate(lines) if lines else np.zeros(0, dtype=np.int64)
            self._table = table, np.repeat(np.arange(len(frames)), counts), line.reshape(sum(counts))
        return self._table

    def first_error(self, *, narrow_types: Sequence[str] | None = None, missing_ok: bool = False
                    ) -> FileFormatError | None:
        """The error :func:`~monocd.data.kitti.read_label` raises first, reading the files in order
        (``missing_ok``: skipping missing files).

        ``narrow_types`` narrows the types accepted at parse time (the evaluator checks the ground truth
        with any type allowed, then scores it with the KITTI types); the file with the first offending line
        is then read again by the per-line reader, so that the error is exactly its message.
        """
        unknown: set[int] = set()
        if narrow_types is not None:
            table, file_of, _ = self.table()
            narrow = frozenset(narrow_types)
            if not narrow.issuperset(table.types):
                odd = np.fromiter((t not in narrow for t in table.types), dtype=bool, count=len(table))
                unknown = set(file_of[odd].tolist())
        if not unknown and all(self.found) and not any(self.errors):
            return None
        for i, path in enumerate(self.paths):
            if not self.found[i]:
                if missing_ok:
                    continue
                return self.errors[i][0]
            if i in unknown:  # the first offending line is an unknown type or the first error found at parse time
                try:
                    read_label(path, require_score=self.require_score, known_types=tuple(narrow_types))
                except FileFormatError as err:
                    return err
            if self.errors[i]:
                return self.errors[i][0]
        return None


def _split(table: LabelArrays, file_of: np.ndarray, line_of: np.ndarray, n_files: int
           ) -> tuple[list[LabelArrays], list[np.ndarray]]:
    """Per-file views of a table whose rows are sorted by file."""
    bounds = np.cumsum(np.bincount(file_of, minlength=n_files)).tolist()
    frames, lines = [], []
    lo = 0
    for hi in bounds:
        frames.append(LabelArrays(types=table.types[lo:hi], truncated=table.truncated[lo:hi],
                                  occluded=table.occluded[lo:hi], alpha=table.alpha[lo:hi],
                                  box2d=table.box2d[lo:hi], dims=table.dims[lo:hi],
                                  location=table.location[lo:hi], ry=table.ry[lo:hi], score=table.score[lo:hi]))
        lines.append(line_of[lo:hi])
        lo = hi
    return frames, lines


def read_label_files(
    paths: Sequence[str | Path], *, require_score: bool = False,
    known_types: Sequence[str] | None = KITTI_TYPES,
) -> LabelFiles:
    """Read and parse many ``label_2`` (or result) files at once; never raises on a bad file.

    The same options as :func:`~monocd.data.kitti.read_label`. Missing files and malformed lines are
    collected in :attr:`LabelFiles.errors`; :meth:`LabelFiles.first_error` is what ``read_label`` would raise.
    """
    paths = list(paths)  # kept as given (str or Path): making 7538 Path objects costs more than parsing
    types = None if known_types is None else tuple(known_types)
    if not paths:
        return LabelFiles([], [], [], known_types=types, require_score=require_score, frames=[], lines=[])
    raw: list[bytes] = [b""] * len(paths)
    found = [True] * len(paths)
    for i, path in enumerate(paths):
        try:
            data = _read_bytes(path)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            found[i] = False
            continue
        if b"\r" in data:  # text-mode reading (universal newlines), as read_text does
            data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        raw[i] = data
    table, exact = _parse_fast(raw, require_score=require_score, known_types=types)
    errors: list[list[FileFormatError]] = [[] if ok else [FileFormatError(p, None, _NOT_FOUND)]
                                           for p, ok in zip(paths, found)]
    if not exact:
        return LabelFiles(paths, errors, found, known_types=types, require_score=require_score, table=table)
    frames, lines = _split(*table, len(paths))
    for i in sorted(exact):
        if found[i]:
            frames[i], lines[i], errors[i] = _parse_exact(paths[i], require_score=require_score, known_types=types)
    return LabelFiles(paths, errors, found, known_types=types, require_score=require_score, frames=frames,
                      lines=lines)


def _read_bytes(path: str | Path) -> bytes:
    """The file's bytes with the fewest Python objects on the way (half the time of ``open(...).read()``)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        chunks = [os.read(fd, 1 << 16)]
        while len(chunks[-1]) == 1 << 16:
            chunks.append(os.read(fd, 1 << 16))
    finally:
        os.close(fd)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def _parse_exact(path: str | Path, *, require_score: bool, known_types: tuple[str, ...] | None
                 ) -> tuple[LabelArrays, np.ndarray, list[FileFormatError]]:
    """One file through the per-line parser: its good objects, their lines, one error per bad line."""
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as err:
        return objects_to_arrays([]), np.zeros(0, dtype=np.int64), [
            FileFormatError(path, None, f"not a text file ({err.reason} at byte {err.start})")]
    objects: list[KittiObject] = []
    lines: list[int] = []
    errors: list[FileFormatError] = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            objects.append(parse_label_line(line, path, n, require_score=require_score, known_types=known_types))
        except FileFormatError as err:
            errors.append(err)
            continue
        lines.append(n)
    return objects_to_arrays(objects), np.array(lines, dtype=np.int64), errors


def _file_of(positions: np.ndarray, file_start: np.ndarray) -> np.ndarray:
    """The file index of byte ``positions`` of the joined buffer (``file_start`` [F] sorted)."""
    return np.searchsorted(file_start, positions, side="right") - 1


def _parse_fast(raw: list[bytes], *, require_score: bool, known_types: tuple[str, ...] | None
                ) -> tuple[tuple[LabelArrays, np.ndarray, np.ndarray], set[int]]:
    """All objects in one table with their file and line (as :meth:`LabelFiles.table`), and the set of
    files the per-line parser must redo.

    The files are joined with a newline between them (a line never spans two files), after a few spaces of
    padding so that right-aligned windows of the number parser never start before the buffer.
    """
    n_files = len(raw)
    pad = b" " * _MAX_WIDTH
    big = pad + b"\n".join(raw) + b"\n"
    b = np.frombuffer(big, dtype=np.uint8)  # [L]
    size = np.array([len(r) + 1 for r in raw], dtype=np.int64)  # [F] each with its separator
    file_start = len(pad) + np.cumsum(size) - size  # [F]
    lines_per_file = np.array([r.count(b"\n") + 1 for r in raw], dtype=np.int64)  # [F]
    exact: set[int] = set()

    # bytes whose meaning text-mode parsing would change (control characters str.split / splitlines treat
    # as whitespace or line breaks, non-ASCII text): the per-line parser decides about those files
    odd = np.flatnonzero(((b < 32) & (b != 9) & (b != 10)) | (b >= 128))
    exact.update(_file_of(odd, file_start).tolist())

    # tokens: maximal runs of bytes above the space; tokens of each line from those before its newline
    edge = np.diff((b <= 32).view(np.int8), prepend=np.int8(1), append=np.int8(1))
    start = np.flatnonzero(edge == -1)  # [T]
    end = np.flatnonzero(edge == 1)  # [T] exclusive
    newline = np.flatnonzero(b == 10)  # [n_lines]; line g ends at newline[g]
    per_line = np.diff(np.searchsorted(start, newline), prepend=0)  # [n_lines] tokens per line
    line_file = np.repeat(np.arange(n_files), lines_per_file)  # [n_lines]
    first_line = np.cumsum(lines_per_file) - lines_per_file  # [F]
    rows = np.flatnonzero(per_line)  # [N] the non-blank lines = the objects
    count = per_line[rows]  # [N] tokens of each object line
    first = np.cumsum(per_line)[rows] - count  # [N] index of its first token (the type)
    row_file = line_file[rows]  # [N]
    row_line = rows - first_line[row_file] + 1  # [N] 1-based line in its file
    bad_row = (count < 15) | (count > 16)
    if require_score:
        bad_row |= count == 15
    if bad_row.any():
        exact.update(np.unique(row_file[bad_row]).tolist())

    # numbers: every token that is not a line's first
    value = np.append(_numbers(big, b, start, end, first), np.nan)  # [T + 1], nan where float refuses
    cols = first[:, None] + np.arange(1, 15)  # [N, 14]
    np.minimum(cols, len(value) - 1, out=cols)  # rows of bad length (already sent to the exact parser)
    fields = value[cols]  # [N, 14]
    has_score = count == 16
    score = np.where(has_score, value[np.minimum(first + 15, len(value) - 1)], 1.0)  # [N]
    occluded = fields[:, 1]
    bad_row = ~np.isfinite(fields).all(axis=1) | (has_score & ~np.isfinite(score))
    bad_row |= (occluded != np.trunc(occluded)) | (np.abs(occluded) >= 2.0**63)
    if bad_row.any():
        exact.update(np.unique(row_file[bad_row]).tolist())

    # types: the first token of each line, decoded once per distinct spelling
    type_names = _type_tokens(big, start[first], end[first])
    if known_types is not None:
        known = frozenset(known_types)
        if not known.issuperset(type_names):
            unknown = np.fromiter((t not in known for t in type_names), dtype=bool, count=len(type_names))
            exact.update(np.unique(row_file[unknown]).tolist())

    table = LabelArrays(
        types=type_names, truncated=np.ascontiguousarray(fields[:, 0]),
        occluded=np.where(bad_row, 0.0, occluded).astype(np.int64),  # bad rows: redone by the exact parser
        alpha=np.ascontiguousarray(fields[:, 2]), box2d=np.ascontiguousarray(fields[:, 3:7]),
        dims=np.ascontiguousarray(fields[:, 7:10]), location=np.ascontiguousarray(fields[:, 10:13]),
        ry=np.ascontiguousarray(fields[:, 13]), score=score)
    return (table, row_file, row_line), exact


def _type_tokens(big: bytes, start: np.ndarray, end: np.ndarray) -> list[str]:
    """The tokens ``big[start:end]`` as strings ([N] each); latin-1 keeps one character per byte (files with
    other than ASCII go to the exact parser anyway), and slicing one string beats a decode per token."""
    text = big.decode("latin-1")
    return [text[s:e] for s, e in zip(start.tolist(), end.tolist())]


def _numbers(big: bytes, b: np.ndarray, start: np.ndarray, end: np.ndarray, first: np.ndarray
             ) -> np.ndarray:
    """``float`` of every token but the lines' first ones (indices ``first``, nan there), [T] float64; nan
    where ``float`` raises.

    Plain decimals of at most :data:`_MAX_DIGITS` digits are read in vectorised passes over right-aligned
    byte columns (see the module docstring for why the result is exact); every other token goes through
    ``float``. The types are read as tokens of length 0 (cheaper than selecting the other tokens).
    """
    length = end - start  # [T]
    ln = np.minimum(length, 255).astype(np.uint8)
    ln[first] = 0
    width = min(int(ln.max()) if len(ln) else 0, _MAX_WIDTH)
    m = len(start)
    mantissa = np.zeros(m)  # the digits read as an integer (exact: below 2**53)
    n_digits = np.zeros(m, dtype=np.uint8)
    n_points = np.zeros(m, dtype=np.uint8)
    point_at = np.zeros(m, dtype=np.uint8)  # digits right of the point
    seen_point = np.zeros(m, dtype=bool)
    for j in range(width):  # column j: the j-th byte from the token's end
        c = b.take(end - (j + 1))  # [T] (the padding keeps the index inside the buffer)
        inside = ln > j
        value = c - np.uint8(48)  # wraps around below '0'
        digit = (value < 10) & inside
        point = (c == 46) & inside  # '.'
        weight = np.where(seen_point, _POW10[j - 1], _POW10[j]) if j else 1.0  # 10**(j - 1) left of the point
        mantissa += (value * digit) * weight
        n_digits += digit
        n_points += point
        np.putmask(point_at, point, np.uint8(j))
        seen_point |= point
    lead = b.take(start)  # [T] a sign may only be a token's first byte
    negative = lead == 45  # '-'
    signed = negative | (lead == 43)  # '+'
    # a plain decimal: nothing but digits, at most one point and a leading sign, at least one digit
    bad = (length > _MAX_WIDTH) | (n_digits + n_points + signed != ln) | (n_points > 1) | (n_digits == 0)
    bad |= n_digits + n_points > _MAX_DIGITS  # (implied by the width today; kept so exactness never rests on it)
    bad[first] = False  # the types
    parsed = mantissa / _POW10.take(point_at)  # correctly rounded: both exact, k <= 14
    np.negative(parsed, out=parsed, where=negative)
    parsed[first] = np.nan
    for i in np.flatnonzero(bad).tolist():  # not plain decimals: float decides
        try:
            parsed[i] = float(big[start[i]:end[i]].decode("ascii", "replace"))
        except ValueError:
            parsed[i] = np.nan
    return parsed
