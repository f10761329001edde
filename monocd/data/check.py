"""Check a KITTI-format split before anything uses it: every problem at once, each naming file, line, field.

:func:`check_split` reads every label, calib and planes file of the split's frames and each image's header
(its size, without decoding the pixels unless ``decode_images``) and returns a :class:`CheckReport` listing
every :class:`Problem`:

- missing files (image, calib, label; a planes file when ``require_planes`` or when ``planes/`` exists);
- malformed lines (the parsers of :mod:`monocd.data.kitti` say what was expected; one problem per line);
- physically impossible values: a non-positive dimension, a box at or behind the camera (``z <= 0``),
  truncation outside [0, 1], occlusion not in {0, 1, 2, 3} (``DontCare`` regions carry -1 / -1000
  placeholders there, so they are checked only for their 2D box), a 2D box with ``x2 <= x1`` or ``y2 <= y1``
  or outside the image (one pixel of slack for rounding);
- a planes file whose normal is not roughly vertical (more than 30 degrees from the camera's y axis) or
  whose camera height ``d`` is not positive;
- an image that is not a readable PNG / JPEG (header, or full decode with ``decode_images``).

``monocd check-data`` prints the report; ``train``, ``eval`` and ``analyze`` run the same check on their split
first (``data.check: false`` turns it off).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monocd.data.kitti import KITTI_TYPES, KittiObject, read_calib, read_plane, read_split
from monocd.data.label_files import LabelFiles, read_label_files
from monocd.errors import FileFormatError, MonocdError

#: Occlusion states of the KITTI label format.
OCCLUSION_STATES = (0, 1, 2, 3)
#: Largest angle (degrees) between a road plane's normal and the camera's up axis.
MAX_PLANE_TILT_DEG = 30.0
#: Pixels a 2D box may reach beyond the image border (rounding of hand-made labels).
BOX_SLACK_PX = 1.0


@dataclass(frozen=True)
class Problem:
    """One thing wrong: where (file, 1-based line or ``None``, field or ``None``) and what was expected."""

    path: str
    line: int | None
    field: str | None
    message: str

    def __str__(self) -> str:
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        return f"{where}: {self.field + ': ' if self.field else ''}{self.message}"


@dataclass
class CheckReport:
    split_file: str
    frames: int
    objects: int = 0
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        bad = len({p.path for p in self.problems})
        if self.ok:
            return f"{self.split_file}: {self.frames} frames, {self.objects} objects, no problems"
        return (f"{self.split_file}: {len(self.problems)} problem(s) in {bad} file(s) "
                f"({self.frames} frames, {self.objects} objects)")

    def format(self, limit: int | None = None) -> str:
        shown = self.problems if limit is None else self.problems[:limit]
        lines = [str(p) for p in shown]
        if limit is not None and len(self.problems) > limit:
            lines.append(f"... and {len(self.problems) - limit} more (monocd check-data lists them all)")
        return "\n".join([*lines, self.summary()])


def resolve_split(root: str | Path, split: str) -> tuple[Path, str]:
    """The split file of ``split`` (a name under ``ROOT/ImageSets`` or a path to a file) and the subset
    folder its frames live in (``testing`` for the split named ``test``, else ``training``)."""
    p = Path(split)
    if p.suffix == ".txt" or p.is_file() or len(p.parts) > 1:
        path = p
    else:
        path = Path(root) / "ImageSets" / f"{split}.txt"
    return path, "testing" if path.stem == "test" else "training"


def image_size(path: Path, decode: bool = False) -> tuple[int, int]:
    """``(W, H)`` of a PNG / JPEG from its header (PIL opens lazily); ``decode`` reads every pixel too."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            size = im.size
            if decode:
                im.load()
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        raise FileFormatError(path, None, f"not a readable image ({err})") from None
    return int(size[0]), int(size[1])


def object_problems(obj: KittiObject, size: tuple[int, int] | None) -> list[tuple[str, str]]:
    """``(field, message)`` for every physically impossible value of one parsed label object."""
    out: list[tuple[str, str]] = []
    x1, y1, x2, y2 = obj.box2d
    if x2 <= x1:
        out.append(("x2", f"2D box right edge x2={x2:g} must be greater than x1={x1:g}"))
    if y2 <= y1:
        out.append(("y2", f"2D box bottom edge y2={y2:g} must be greater than y1={y1:g}"))
    if size is not None:
        W, H = size
        for name, v, hi in (("x1", x1, W), ("y1", y1, H), ("x2", x2, W), ("y2", y2, H)):
            if not -BOX_SLACK_PX <= v <= hi + BOX_SLACK_PX:
                out.append((name, f"2D box {name}={v:g} lies outside the {W}x{H} image (expected 0..{hi})"))
    if obj.type == "DontCare":  # its 3D fields, truncation and occlusion are placeholders
        return out
    for name, v in zip("hwl", obj.dims):
        if v <= 0:
            out.append((name, f"dimension {name}={v:g} m must be positive"))
    if obj.location[2] <= 0:
        out.append(("z", f"box centre depth z={obj.location[2]:g} m: at or behind the camera (expected z > 0)"))
    if not 0.0 <= obj.truncated <= 1.0:
        out.append(("truncated", f"truncation {obj.truncated:g} must lie in [0, 1]"))
    if obj.occluded not in OCCLUSION_STATES:
        out.append(("occluded", f"occlusion {obj.occluded} must be one of 0, 1, 2, 3"))
    return out


def plane_problems(plane: np.ndarray) -> list[tuple[str, str]]:
    """A unit, upward plane (:func:`read_plane`'s output) that cannot be a road under the camera."""
    out = []
    tilt = math.degrees(math.acos(min(1.0, abs(float(plane[1])))))
    if tilt > MAX_PLANE_TILT_DEG:
        out.append(("a b c", f"normal ({plane[0]:.3f}, {plane[1]:.3f}, {plane[2]:.3f}) is {tilt:.0f} deg from "
                             f"vertical (expected a road plane, b close to -1, at most {MAX_PLANE_TILT_DEG:g} deg)"))
    if plane[3] <= 0:
        out.append(("d", f"camera height d={plane[3]:g} m must be positive (camera above the road)"))
    return out


def check_split(root: str | Path, split: str, *, decode_images: bool = False,
                known_types: Sequence[str] | None = KITTI_TYPES, require_planes: bool = False,
                image_dir: str = "image_2") -> CheckReport:
    """Every problem of the split's files (see the module docstring); raises only when the split file
    itself is missing or empty (then there is nothing else to check)."""
    root = Path(root)
    split_path, subset = resolve_split(root, split)
    ids = read_split(split_path)
    base = root / subset
    labelled = subset == "training"
    planes_dir = base / "planes"
    check_planes = require_planes or planes_dir.is_dir()
    report = CheckReport(split_file=str(split_path), frames=len(ids))
    frame_problems: list[list[Problem]] = []  # per frame: the report lists them frame by frame
    sizes: list[tuple[int, int] | None] = []

    def guarded(fn, *args):
        try:
            return fn(*args)
        except FileFormatError as err:
            add(Problem(err.path, err.line, None, err.message))
            return None

    seen: set[str] = set()
    for i, fid in enumerate(ids, start=1):
        frame_problems.append([])
        add = frame_problems[-1].append
        if fid in seen:
            add(Problem(str(split_path), i, None, f"frame id {fid!r} listed twice"))
        seen.add(fid)
        img = base / image_dir / f"{fid}.png"
        size = None
        if not img.is_file():
            add(Problem(str(img), None, None, "image file not found"))
        else:
            size = guarded(image_size, img, decode_images)
        guarded(read_calib, base / "calib" / f"{fid}.txt")
        if check_planes:
            plane_path = planes_dir / f"{fid}.txt"
            if plane_path.is_file() or require_planes:
                plane = guarded(read_plane, plane_path)
                for fld, msg in plane_problems(plane) if plane is not None else []:
                    add(Problem(str(plane_path), 4, fld, msg))
        sizes.append(size)
    if labelled:  # every label file parsed and checked at once
        labels = read_label_files([base / "label_2" / f"{fid}.txt" for fid in ids], known_types=known_types)
        per_file, report.objects = label_problems(labels, sizes)
        for probs, more in zip(frame_problems, per_file):
            probs.extend(more)
    report.problems = [p for probs in frame_problems for p in probs]
    return report


def label_problems(labels: LabelFiles, sizes: Sequence[tuple[int, int] | None] | None
                   ) -> tuple[list[list[Problem]], int]:
    """Per file, its problems in line order (malformed lines, impossible values), and the number of objects
    that are not ``DontCare``. ``sizes``: each file's image size for the 2D-box bounds (``None``: none).

    The values are screened for all objects at once; :func:`object_problems` words the few flagged ones.
    """
    table, file_of, line_of = labels.table()
    x1, y1, x2, y2 = table.box2d.T  # [N] each
    suspect = (x2 <= x1) | (y2 <= y1)  # [N]
    if sizes is not None and len(file_of):
        known = np.array([s is not None for s in sizes], dtype=bool)[file_of]  # [N]
        wh = np.array([s if s is not None else (0, 0) for s in sizes], dtype=np.float64).reshape(-1, 2)[file_of]
        for v, hi in ((x1, wh[:, 0]), (y1, wh[:, 1]), (x2, wh[:, 0]), (y2, wh[:, 1])):
            suspect |= known & ~((-BOX_SLACK_PX <= v) & (v <= hi + BOX_SLACK_PX))
    care = np.fromiter((t != "DontCare" for t in table.types), dtype=bool, count=len(table))  # [N]
    suspect |= care & ((table.dims <= 0).any(axis=1) | (table.location[:, 2] <= 0)
                       | ~((table.truncated >= 0.0) & (table.truncated <= 1.0))
                       | ~np.isin(table.occluded, OCCLUSION_STATES))
    per_file: list[list[tuple[int, Problem]]] = [[] for _ in labels.paths]
    for k in np.flatnonzero(suspect).tolist():
        f = int(file_of[k])
        obj = KittiObject(type=table.types[k], truncated=float(table.truncated[k]),
                          occluded=int(table.occluded[k]), alpha=float(table.alpha[k]),
                          box2d=tuple(table.box2d[k].tolist()), dims=tuple(table.dims[k].tolist()),
                          location=tuple(table.location[k].tolist()), ry=float(table.ry[k]))
        line = int(line_of[k])
        for fld, msg in object_problems(obj, sizes[f] if sizes is not None else None):
            per_file[f].append((line, Problem(str(labels.paths[f]), line, fld, msg)))
    for f, errors in enumerate(labels.errors):
        if errors:  # one problem per malformed line, among the others in line order
            per_file[f] = sorted(per_file[f] + [(e.line or 0, Problem(e.path, e.line, None, e.message))
                                                for e in errors], key=lambda lp: lp[0])
    return [[p for _, p in probs] for probs in per_file], int(care.sum())


def check_label_files(paths: Sequence[Path], *, sizes: Sequence[tuple[int, int] | None] | None = None,
                      known_types: Sequence[str] | None = KITTI_TYPES, labels: LabelFiles | None = None
                      ) -> CheckReport:
    """The label checks of :func:`check_split` on label files alone (``sizes``: each one's image size, for the
    2D-box bounds; ``None`` skips them). ``labels``: the files already parsed (:func:`read_label_files` with
    these ``known_types``), so that a caller that needs them anyway parses them once."""
    report = CheckReport(split_file=f"{len(paths)} label files", frames=len(paths))
    if labels is None:
        labels = read_label_files(paths, known_types=known_types)
    per_file, report.objects = label_problems(labels, sizes)
    report.problems = [p for probs in per_file for p in probs]
    return report


def require_clean_split(root: str | Path, split: str, *, what: str, **kwargs) -> CheckReport:
    """:func:`check_split`, raising :class:`MonocdError` with the first problems when there are any (the
    check ``train`` / ``eval`` / ``analyze`` run before their first step)."""
    report = check_split(root, split, **kwargs)
    if not report.ok:
        raise MonocdError(f"the {what} split has bad data (set data.check=false to skip this check):\n"
                          + report.format(limit=20))
    return report
