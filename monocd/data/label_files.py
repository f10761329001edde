"""Many KITTI label / result files parsed at once, vectorised, with the values and errors of :func:`read_label`.

Scoring KITTI val reads 2 x 3769 files, about 76,600 lines: parsed line by line in Python
(:func:`~monocd.data.kitti.parse_label_line`, 15 ``float`` calls each) that took five times as long as the
scoring itself. :func:`read_label_files` reads every file's bytes, joins them and does the rest with numpy
over the whole byte buffer: token boundaries from the whitespace mask, each token's line from the newline
positions, and the numbers from their digits (:func:`_decimals`).

The per-line parser stays the reference. The fast path decides nothing that it is not sure of: any file
with something it does not recognise (a line of the wrong length, a token that is not a plain decimal
and that ``float`` refuses or reads as inf / nan, an occlusion that is not an integer, an unknown type, a
control or non-ASCII byte) is parsed again by :func:`~monocd.data.kitti.parse_label_line`, line by line,
which yields exactly today's objects and error messages (file, line, field, what was expected). Tokens that
``float`` accepts but that are not plain decimals (``1e-3``, ``1_0``, more than 15 digits) are converted by
``float`` itself, one by one.

Why the numbers are exact: a plain decimal ``[+-]digits[.digits]`` of at most 15 digits is an integer
mantissa ``m < 2**53`` over ``10**k`` with ``k <= 15``; both are exact doubles, so ``m / 10**k`` is the
correctly rounded value, which is what ``float`` returns (the classic fast path of decimal-to-binary
conversion).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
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


@dataclass
class LabelFiles:
    """Label files parsed together, ``F`` files in the order asked for.

    ``frames[i]`` holds the objects of the lines of file ``i`` that parsed (all of them in a good file),
    ``lines[i]`` their 1-based line numbers, ``errors[i]`` one error per malformed line in line order (or
    the single "label file not found" of a missing file; ``found[i]`` is then ``False``). ``known_types`` and
    ``require_score`` are the options the files were parsed with.
    """

    paths: list[str | Path]
    frames: list[LabelArrays]
    lines: list[np.ndarray]  # [F] of [N_i] int64
    errors: list[list[FileFormatError]]
    found: list[bool]
    known_types: tuple[str, ...] | None
    require_score: bool
    _table: tuple[LabelArrays, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def first_error(self, *, narrow_types: Sequence[str] | None = None, missing_ok: bool = False
                    ) -> FileFormatError | None:
        """The error :func:`~monocd.data.kitti.read_label` raises first, reading the files in order
        (``missing_ok``: skipping missing files).

        ``narrow_types`` narrows the types accepted at parse time (the evaluator checks the ground truth
        with any type allowed, then scores it with the KITTI types); the file with the first offending line
        is then read again by the per-line reader, so that the error is exactly its message.
        """
        narrow = None if narrow_types is None else frozenset(narrow_types)
        for i, path in enumerate(self.paths):
            if not self.found[i]:
                if missing_ok:
                    continue
                return self.errors[i][0]
            if narrow is not None and not narrow.issuperset(self.frames[i].types):
                # the first offending line is an unknown type or the first error found at parse time
                try:
                    read_label(path, require_score=self.require_score, known_types=tuple(narrow_types))
                except FileFormatError as err:
                    return err
            if self.errors[i]:
                return self.errors[i][0]
        return None

    def table(self) -> tuple[LabelArrays, np.ndarray, np.ndarray]:
        """Every object of every file in one :class:`LabelArrays` ([N]), its file index [N] and line [N]."""
        if self._table is None:
            counts = [len(a) for a in self.frames]
            n = sum(counts)
            table = LabelArrays(
                types=[t for a in self.frames for t in a.types],
                **{name: np.concatenate([getattr(a, name) for a in self.frames]) if self.frames
                   else getattr(objects_to_arrays([]), name)
                   for name in ("truncated", "occluded", "alpha", "box2d", "dims", "location", "ry", "score")})
            lines = np.concatenate(self.lines) if self.lines else np.zeros(0, dtype=np.int64)
            self._table = table, np.repeat(np.arange(len(self.frames)), counts), lines.reshape(n)
        return self._table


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
        return LabelFiles(paths=[], frames=[], lines=[], errors=[], found=[], known_types=types,
                          require_score=require_score)
    raw: list[bytes] = [b""] * len(paths)
    found = [True] * len(paths)
    for i, path in enumerate(paths):
        try:
            with open(path, "rb") as f:
                data = f.read()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            found[i] = False
            continue
        if b"\r" in data:  # text-mode reading (universal newlines), as read_text does
            data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        raw[i] = data
    frames, lines, exact, table = _parse_fast(raw, require_score=require_score, known_types=types)
    errors: list[list[FileFormatError]] = [[] for _ in paths]
    for i in np.flatnonzero(~np.asarray(found, dtype=bool)):
        errors[i] = [FileFormatError(paths[i], None, _NOT_FOUND)]
        frames[i], lines[i] = objects_to_arrays([]), np.zeros(0, dtype=np.int64)
    for i in exact:
        if found[i]:
            frames[i], lines[i], errors[i] = _parse_exact(paths[i], require_score=require_score, known_types=types)
    return LabelFiles(paths=paths, frames=frames, lines=lines, errors=errors, found=found, known_types=types,
                      require_score=require_score, _table=None if exact else table)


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
                ) -> tuple[list[LabelArrays], list[np.ndarray], set[int], tuple]:
    """Every file's objects and lines, the set of files the per-line parser must redo, and all objects in
    one table (as :meth:`LabelFiles.table`).

    The files are joined with a newline between them (a line never spans two files), after a few spaces of
    padding so that right-aligned windows of the number parser never start before the buffer.
    """
    n_files = len(raw)
    pad = b" " * _MAX_WIDTH
    big = pad + b"\n".join(raw) + b"\n"
    b = np.frombuffer(big, dtype=np.uint8)  # [L]
    size = np.fromiter((len(r) + 1 for r in raw), dtype=np.int64, count=n_files)  # each with its separator
    file_start = len(pad) + np.cumsum(size) - size  # [F]
    lines_per_file = np.fromiter((r.count(b"\n") + 1 for r in raw), dtype=np.int64, count=n_files)
    exact: set[int] = set()

    # bytes whose meaning text-mode parsing would change (control characters str.split / splitlines treat
    # as whitespace or line breaks, non-ASCII text): the per-line parser decides about those files
    odd = np.flatnonzero(((b < 32) & (b != 9) & (b != 10)) | (b >= 128))
    exact.update(_file_of(odd, file_start).tolist())

    # tokens: maximal runs of bytes above the space; line of each token from the newlines before it
    edge = np.diff((b <= 32).view(np.int8), prepend=np.int8(1), append=np.int8(1))
    start = np.flatnonzero(edge == -1)  # [T]
    end = np.flatnonzero(edge == 1)  # [T] exclusive
    newline = np.flatnonzero(b == 10)  # [n_lines]; line g ends at newline[g]
    token_line = np.searchsorted(newline, start)  # [T] global line index
    per_line = np.bincount(token_line, minlength=len(newline))  # [n_lines] tokens per line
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
    exact.update(np.unique(row_file[bad_row]).tolist())

    # numbers: every token that is not a line's first
    value = _numbers(big, b, start, end, token_line)  # [T], nan where float refuses the token
    cols = first[:, None] + np.arange(1, 15)  # [N, 14]
    np.minimum(cols, len(start) - 1, out=cols)  # rows of bad length (already sent to the exact parser)
    fields = value[cols]  # [N, 14]
    has_score = count == 16
    score = np.where(has_score, value[np.minimum(first + 15, len(start) - 1)], 1.0)  # [N]
    occluded = fields[:, 1]
    bad_row = ~np.isfinite(fields).all(axis=1) | (has_score & ~np.isfinite(score))
    bad_row |= (occluded != np.trunc(occluded)) | (np.abs(occluded) >= 2.0**63)
    exact.update(np.unique(row_file[bad_row]).tolist())

    # types: the first token of each line, decoded once per distinct spelling
    type_names = _type_tokens(big, start[first], end[first])
    if known_types is not None:
        known = frozenset(known_types)
        unknown = np.fromiter((t not in known for t in type_names), dtype=bool, count=len(type_names))
        exact.update(np.unique(row_file[unknown]).tolist())

    # split per file
    n_rows = np.bincount(row_file, minlength=n_files)  # [F]
    bounds = np.cumsum(n_rows).tolist()
    truncated = np.ascontiguousarray(fields[:, 0])
    occ = np.where(bad_row, 0.0, occluded).astype(np.int64)  # bad rows: redone by the exact parser
    alpha = np.ascontiguousarray(fields[:, 2])
    box2d = np.ascontiguousarray(fields[:, 3:7])
    dims = np.ascontiguousarray(fields[:, 7:10])
    location = np.ascontiguousarray(fields[:, 10:13])
    ry = np.ascontiguousarray(fields[:, 13])
    frames: list[LabelArrays] = []
    lines: list[np.ndarray] = []
    lo = 0
    for hi in bounds:
        frames.append(LabelArrays(types=type_names[lo:hi], truncated=truncated[lo:hi], occluded=occ[lo:hi],
                                  alpha=alpha[lo:hi], box2d=box2d[lo:hi], dims=dims[lo:hi],
                                  location=location[lo:hi], ry=ry[lo:hi], score=score[lo:hi]))
        lines.append(row_line[lo:hi])
        lo = hi
    table = LabelArrays(types=type_names, truncated=truncated, occluded=occ, alpha=alpha, box2d=box2d,
                        dims=dims, location=location, ry=ry, score=score)
    return frames, lines, exact, (table, row_file, row_line)


def _type_tokens(big: bytes, start: np.ndarray, end: np.ndarray) -> list[str]:
    """The tokens ``big[start:end]`` as strings ([N] each)."""
    return [big[s:e].decode("ascii", "replace") for s, e in zip(start.tolist(), end.tolist())]


def _numbers(big: bytes, b: np.ndarray, start: np.ndarray, end: np.ndarray, token_line: np.ndarray
             ) -> np.ndarray:
    """``float`` of every token but each line's first ([T] float64; nan where ``float`` raises or the
    first token of a line).

    Plain decimals of at most :data:`_MAX_DIGITS` digits are read in vectorised passes over right-aligned
    byte columns (see the module docstring for why the result is exact); every other token goes through
    ``float``.
    """
    n = len(start)
    value = np.full(n, np.nan)
    numeric = np.ones(n, dtype=bool)
    numeric[:1] = False
    numeric[1:] = token_line[1:] == token_line[:-1]  # the first token of a line is its type
    idx = np.flatnonzero(numeric)  # [M]
    s, e = start[idx], end[idx]
    length = e - s  # [M]
    fits = length <= _MAX_WIDTH
    width = int(length[fits].max()) if fits.any() else 0
    ln = np.minimum(length, 255).astype(np.uint8)
    m = len(idx)
    mantissa = np.zeros(m)  # the digits read as an integer, the point as a 0 digit (exact: < 2**53)
    n_digits = np.zeros(m, dtype=np.uint8)  # digits and points
    n_points = np.zeros(m, dtype=np.uint8)
    point_at = np.zeros(m, dtype=np.uint8)  # digits right of the point
    negative = np.zeros(m, dtype=bool)
    bad = ~fits
    last = e - 1
    for j in range(width):  # column j: the j-th byte from the token's end
        c = b.take(last - j)  # [M] (the padding keeps the index inside the buffer)
        cls = _CLASS.take(c)
        inside = ln > j
        lead = ln == j + 1
        digit = (cls == 0) & inside
        point = (cls == 1) & inside
        mantissa += ((c - np.uint8(48)) * digit) * _POW10[j]
        n_digits += digit | point
        n_points += point
        np.putmask(point_at, point, np.uint8(j))
        negative |= lead & (cls == 2)
        bad |= inside & ((cls == 4) | ((cls >= 2) & ~lead))
    bad |= (n_points > 1) | (n_digits == n_points) | (n_digits > _MAX_DIGITS)
    # drop the point's 0 digit: mantissa = (digits left of it) * 10**k + (the k digits right of it); fmod
    # is exact and so are the sums and the division by 10 of a multiple of 10 (integers below 2**53)
    has_point = n_points == 1
    k = point_at.astype(np.intp)
    low = np.fmod(mantissa, _POW10[k])
    high = (mantissa - np.fmod(mantissa, _POW10[k + 1])) / 10.0
    parsed = np.where(has_point, (high + low) / _POW10[k], mantissa)
    parsed = np.where(negative, -parsed, parsed)
    for i in np.flatnonzero(bad).tolist():  # not plain decimals: float decides
        try:
            parsed[i] = float(big[s[i]:e[i]].decode("ascii", "replace"))
        except ValueError:
            parsed[i] = np.nan
    value[idx] = parsed
    return value
