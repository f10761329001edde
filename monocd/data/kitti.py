"""KITTI 3D-object file formats: ``label_2`` lines, ``calib`` files, ``planes`` files and ImageSets splits.

Everything here is plain numpy / Python; geometry on these values lives in :mod:`monocd.geometry`.

Label line (15 fields, a 16th ``score`` for results)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]

``(x, y, z)`` is the bottom-face centre in the rectified camera-2 frame (x right, y down, z forward),
``(h, w, l)`` the box size in metres and ``ry`` the yaw about the camera y axis. Every malformed line raises
:class:`~monocd.errors.FileFormatError` naming the file, the 1-based line and what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monocd.errors import FileFormatError

#: Every object type a KITTI label file may contain.
KITTI_TYPES: tuple[str, ...] = (
    "Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare",
)

_LABEL_FIELDS = ("type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2",
                 "h", "w", "l", "x", "y", "z", "ry")


@dataclass
class KittiObject:
    """One line of a KITTI label (or result) file."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    box2d: tuple[float, float, float, float]  # x1, y1, x2, y2 in image pixels
    dims: tuple[float, float, float]  # h, w, l in metres
    location: tuple[float, float, float]  # bottom-face centre x, y, z in metres (camera frame)
    ry: float
    score: float | None = None

    def to_line(self, with_score: bool | None = None) -> str:
        """The label line (no newline). ``with_score`` defaults to whether a score is set."""
        with_score = self.score is not None if with_score is None else with_score
        parts = [self.type, f"{self.truncated:.2f}", str(int(self.occluded))]
        parts += [f"{v:.2f}" for v in [self.alpha, *self.box2d, *self.dims, *self.location, self.ry]]
        if with_score:
            if self.score is None:
                raise ValueError(f"object {self.type} has no score to write")
            parts.append(f"{self.score:.4f}")
        return " ".join(parts)


def _float(token: str, name: str, path: str | Path, line: int) -> float:
    try:
        value = float(token)
    except ValueError:
        raise FileFormatError(path, line, f"field '{name}' must be a number, got {token!r}") from None
    if not math.isfinite(value):
        raise FileFormatError(path, line, f"field '{name}' must be finite, got {token!r}")
    return value


def parse_label_line(
    text: str,
    path: str | Path = "<string>",
    line: int = 1,
    *,
    require_score: bool = False,
    known_types: Sequence[str] | None = KITTI_TYPES,
) -> KittiObject:
    """Parse one label line.

    Args:
        text: the line, without or with its newline.
        path, line: where it came from, for error messages.
        require_score: results files must carry the 16th ``score`` field.
        known_types: allowed object types; an unknown type is an error. ``None`` accepts any type
            (for datasets with their own class names).
    """
    tokens = text.split()
    if len(tokens) not in (15, 16):
        raise FileFormatError(
            path, line,
            f"expected 15 fields ({' '.join(_LABEL_FIELDS)}) or 16 with a score, got {len(tokens)}",
        )
    if require_score and len(tokens) != 16:
        raise FileFormatError(path, line, "expected a 16th field 'score' (a result file), got 15 fields")
    obj_type = tokens[0]
    if known_types is not None and obj_type not in known_types:
        raise FileFormatError(
            path, line, f"unknown object type {obj_type!r}; expected one of {', '.join(known_types)}"
        )
    v = [_float(t, n, path, line) for t, n in zip(tokens[1:15], _LABEL_FIELDS[1:])]
    if v[1] != int(v[1]):
        raise FileFormatError(path, line, f"field 'occluded' must be an integer, got {tokens[2]!r}")
    score = _float(tokens[15], "score", path, line) if len(tokens) == 16 else None
    return KittiObject(
        type=obj_type, truncated=v[0], occluded=int(v[1]), alpha=v[2],
        box2d=(v[3], v[4], v[5], v[6]), dims=(v[7], v[8], v[9]), location=(v[10], v[11], v[12]),
        ry=v[13], score=score,
    )


def read_label(
    path: str | Path, *, require_score: bool = False, known_types: Sequence[str] | None = KITTI_TYPES
) -> list[KittiObject]:
    """Read a ``label_2`` (or result) file; blank lines are allowed, anything else must parse."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileFormatError(path, None, "label file not found") from None
    return [
        parse_label_line(raw, path, i, require_score=require_score, known_types=known_types)
        for i, raw in enumerate(text.splitlines(), start=1)
        if raw.strip()
    ]


def write_label(path: str | Path, objects: Iterable[KittiObject], *, with_score: bool | None = None) -> None:
    """Write objects as a label / result file (an empty file for no objects)."""
    lines = [obj.to_line(with_score) for obj in objects]
    Path(path).write_text("".join(line + "\n" for line in lines))


@dataclass
class LabelArrays:
    """The objects of one frame as numpy arrays, ``N`` objects (``types`` is a list of strings)."""

    types: list[str]
    truncated: np.ndarray  # [N] float64
    occluded: np.ndarray  # [N] int64
    alpha: np.ndarray  # [N]
    box2d: np.ndarray  # [N, 4] x1 y1 x2 y2
    dims: np.ndarray  # [N, 3] h w l
    location: np.ndarray  # [N, 3] bottom centre x y z
    ry: np.ndarray  # [N]
    score: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N]; ones when the file has none

    def __len__(self) -> int:
        return len(self.types)


def objects_to_arrays(objects: Sequence[KittiObject]) -> LabelArrays:
    """Stack objects into :class:`LabelArrays` (a missing score becomes 1.0)."""
    n = len(objects)
    return LabelArrays(
        types=[o.type for o in objects],
        truncated=np.array([o.truncated for o in objects], dtype=np.float64).reshape(n),
        occluded=np.array([o.occluded for o in objects], dtype=np.int64).reshape(n),
        alpha=np.array([o.alpha for o in objects], dtype=np.float64).reshape(n),
        box2d=np.array([o.box2d for o in objects], dtype=np.float64).reshape(n, 4),
        dims=np.array([o.dims for o in objects], dtype=np.float64).reshape(n, 3),
        location=np.array([o.location for o in objects], dtype=np.float64).reshape(n, 3),
        ry=np.array([o.ry for o in objects], dtype=np.float64).reshape(n),
        score=np.array([1.0 if o.score is None else o.score for o in objects], dtype=np.float64).reshape(n),
    )


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI ``calib`` file: ``KEY: v1 v2 ...`` lines.

    Returns every matrix by key (``P0``-``P3`` as [3, 4], ``R0_rect`` [3, 3], ``Tr_*`` [3, 4]); ``P2`` is
    required. Values of other keys are kept flat when their count is not a known shape.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileFormatError(path, None, "calibration file not found") from None
    shapes = {12: (3, 4), 9: (3, 3)}
    out: dict[str, np.ndarray] = {}
    for i, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        if ":" not in raw:
            raise FileFormatError(path, i, f"expected 'KEY: numbers', got {raw.strip()[:60]!r}")
        key, rest = raw.split(":", 1)
        key = key.strip()
        vals = np.array([_float(t, key, path, i) for t in rest.split()], dtype=np.float64)
        if key.startswith("P") and key[1:].isdigit() and vals.size != 12:
            raise FileFormatError(path, i, f"{key} must have 12 numbers (a 3x4 matrix), got {vals.size}")
        out[key] = vals.reshape(shapes[vals.size]) if vals.size in shapes else vals
    if "P2" not in out:
        raise FileFormatError(path, None, "no 'P2:' line (the left colour camera's 3x4 projection matrix)")
    p2 = out["P2"]
    if abs(p2[0, 0]) < 1e-9 or abs(p2[1, 1]) < 1e-9 or abs(p2[2, 2]) < 1e-9:
        raise FileFormatError(path, None, f"P2 is degenerate (fx, fy, P2[2,2] = {p2[0,0]}, {p2[1,1]}, {p2[2,2]})")
    return out


def read_p2(path: str | Path) -> np.ndarray:
    """The [3, 4] ``P2`` matrix of a calib file."""
    return read_calib(path)["P2"]


def write_calib(path: str | Path, p2: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> None:
    """Write a calib file with P0..P3 (P0, P1, P3 copies of P2 unless given), R0_rect and Tr_velo_to_cam."""
    p2 = np.asarray(p2, dtype=np.float64).reshape(3, 4)
    mats: dict[str, np.ndarray] = {"P0": p2, "P1": p2, "P2": p2, "P3": p2, "R0_rect": np.eye(3),
                                   "Tr_velo_to_cam": np.eye(3, 4), "Tr_imu_to_velo": np.eye(3, 4)}
    mats.update(extra or {})
    mats["P2"] = p2
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()) for k, m in mats.items()]
    Path(path).write_text("\n".join(lines) + "\n")


def read_plane(path: str | Path) -> np.ndarray:
    """Read a road-plane file (``# Matrix`` / ``WIDTH 4`` / ``HEIGHT 1`` / ``a b c d``).

    Returns ``(a, b, c, d)`` float64 with a unit normal pointing up (b < 0), as the released code does:
    a vector with b > 0 is negated, then the whole 4-vector is divided by ``|(a, b, c)|``.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise FileFormatError(path, None, "plane file not found") from None
    if len(lines) < 4:
        raise FileFormatError(path, None, f"expected 4 lines (3 header lines, then 'a b c d'), got {len(lines)}")
    tokens = lines[3].split()
    if len(tokens) != 4:
        raise FileFormatError(path, 4, f"expected 4 numbers 'a b c d', got {len(tokens)} fields")
    plane = np.array([_float(t, n, path, 4) for t, n in zip(tokens, "abcd")], dtype=np.float64)
    norm = float(np.linalg.norm(plane[:3]))
    if norm < 1e-9:
        raise FileFormatError(path, 4, "the plane normal (a, b, c) is zero")
    if plane[1] > 0:
        plane = -plane
    return plane / norm


def write_plane(path: str | Path, plane: Sequence[float]) -> None:
    """Write a road-plane file in the widely used 4-line format."""
    a, b, c, d = (float(v) for v in plane)
    Path(path).write_text(f"# Matrix\nWIDTH 4\nHEIGHT 1\n{a:.6e} {b:.6e} {c:.6e} {d:.6e}\n")


def read_split(path: str | Path, *, allow_empty: bool = False) -> list[str]:
    """Read an ImageSets split file: one frame id per line (e.g. ``000123``).

    A file with no frame id is an error (every command would otherwise score or train on nothing) unless
    ``allow_empty``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileFormatError(path, None, "split file not found") from None
    ids = []
    for i, raw in enumerate(text.splitlines(), start=1):
        token = raw.strip()
        if not token:
            continue
        if len(token.split()) != 1:
            raise FileFormatError(path, i, f"expected one frame id per line, got {token!r}")
        ids.append(token)
    if not ids and not allow_empty:
        raise FileFormatError(path, None, "the split file lists no frame ids (expected one id per line)")
    return ids


def write_split(path: str | Path, ids: Iterable[str]) -> None:
    Path(path).write_text("".join(f"{i}\n" for i in ids))
