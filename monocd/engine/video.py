"""Predictions on a clip: a video file or a folder of frames, one camera for the whole clip.

``monocd predict --video in.mp4`` / ``--frames DIR`` run :class:`~monocd.engine.predictor.Predictor` on every
frame in order and write, in the output folder:

- ``predictions.jsonl``: one JSON object per frame and line (the record of :func:`prediction_record`, plus the
  frame index, its name and its time), written as the clip is read, so a long run can be followed;
- ``annotated.mp4``: the picture of :func:`monocd.engine.pictures.prediction_picture` (front view + bird's-eye
  view) of every frame (``mp4v``; the clip's frame rate, or ``--fps``).

A frame that cannot be decoded, or one whose size differs from the first frame's (one intrinsics per clip),
stops the run with an error naming the file and the frame index; what was written before stays.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import cv2
import numpy as np

from monocd.errors import MonocdError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
JSONL_NAME = "predictions.jsonl"
VIDEO_NAME = "annotated.mp4"
DEFAULT_FPS = 10.0


@dataclass
class Frame:
    index: int  # 0-based position in the clip
    name: str  # file name (frames folder) or "<video name>#<index>"
    image: np.ndarray  # [H, W, 3] uint8 RGB


class VideoFrames:
    """The frames of a video file (anything OpenCV's ``VideoCapture`` opens), in order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MonocdError(f"{self.path}: video file not found")
        cap = cv2.VideoCapture(str(self.path))
        opened = cap.isOpened()
        count, fps = cap.get(cv2.CAP_PROP_FRAME_COUNT), cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if not opened:
            raise MonocdError(f"{self.path}: cannot open the video (not a video file, or a codec OpenCV's FFmpeg "
                              "lacks; converting it to H.264 MP4 or extracting frames for --frames helps)")
        self.count = int(count) if count and count > 0 else None  # the container's announcement
        self.fps = float(fps) if fps and 0 < fps < 1000 else None

    def __len__(self) -> int:
        return self.count or 0

    def __iter__(self) -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    if i == 0:
                        raise MonocdError(f"{self.path}: frame 0 cannot be decoded (no frame of the video is readable)")
                    if self.count is not None and i < self.count:
                        raise MonocdError(f"{self.path}: frame {i} cannot be decoded (the file announces "
                                          f"{self.count} frames): the video is corrupt or truncated")
                    return
                if bgr.ndim != 3 or bgr.shape[2] != 3:
                    raise MonocdError(f"{self.path}: frame {i} has shape {bgr.shape}, expected [H, W, 3] colour")
                yield Frame(i, f"{self.path.name}#{i}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                i += 1
        finally:
            cap.release()


class FolderFrames:
    """The image files of a folder (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``) sorted by name: one clip."""

    def __init__(self, folder: str | Path) -> None:
        self.path = Path(folder)
        if not self.path.is_dir():
            raise MonocdError(f"{self.path}: frames folder not found")
        self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise MonocdError(f"{self.path}: no image files ({', '.join(IMAGE_SUFFIXES)}) in the frames folder")
        self.fps = None

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        from monocd.data.dataset import read_image

        for i, path in enumerate(self.files):
            try:
                image = read_image(path)
            except MonocdError as err:
                raise MonocdError(f"frame {i} of {self.path}: {err}") from None
            yield Frame(i, path.name, image)


# ---------------------------------------------------------------------------------------------------------
class LineProgress:
    """Progress as plain lines, for logs and pipes: at the first frame, every ``every_s`` seconds, at the end."""

    def __init__(self, total: int | None, desc: str, file: IO[str], every_s: float = 5.0) -> None:
        self.total, self.desc, self.file, self.every_s = total or None, desc, file, every_s
        self.n, self.t0, self.last = 0, time.perf_counter(), -float("inf")

    def _line(self) -> None:
        elapsed = time.perf_counter() - self.t0
        rate = self.n / elapsed if elapsed > 0 else 0.0
        of = f"/{self.total} ({100 * self.n / self.total:.0f}%)" if self.total else ""
        print(f"{self.desc}: {self.n}{of} frames, {rate:.2f} frames/s, {elapsed:.0f} s", file=self.file, flush=True)
        self.last = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n == n or time.perf_counter() - self.last >= self.every_s or self.n == self.total:
            self._line()

    def close(self) -> None:
        if self.last < 0 or self.n != self.total:
            self._line()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(total: int | None, desc: str, file: IO[str] | None = None):
    """A tqdm bar on a terminal; :class:`LineProgress` lines when ``file`` (default stderr) is not one."""
    file = file or sys.stderr
    if hasattr(file, "isatty") and file.isatty():
        from tqdm import tqdm

        return tqdm(total=total or None, desc=desc, file=file, unit="frame", dynamic_ncols=True)
    return LineProgress(total, desc, file)


# ---------------------------------------------------------------------------------------------------------
def principal_point_warning(P2: np.ndarray, image_size: tuple[int, int], source: str) -> str | None:
    """A warning text when the principal point ``(cx, cy)`` of ``P2`` lies outside the ``(W, H)`` image
    (intrinsics of another resolution, or fx,fy,cx,cy in the wrong order), else ``None``."""
    cx, cy = float(P2[0][2]), float(P2[1][2])
    W, H = image_size
    if 0 <= cx <= W - 1 and 0 <= cy <= H - 1:
        return None
    return (f"warning: {source}: the principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {W}x{H} image; "
            "are the intrinsics those of this image size (fx,fy,cx,cy in its pixels)?")


def prediction_record(pred, *, image: str, image_size: tuple[int, int]) -> dict:
    """The JSON record of one image's :class:`~monocd.engine.predictor.Prediction` (``<name>.json`` of
    ``monocd predict --images``, one line of ``predictions.jsonl``)."""
    return {
        "image": image, "image_size": list(image_size), "fit": pred.fit,
        "horizon": {"k": pred.horizon_line[0], "b": pred.horizon_line[1]},
        "ground_plane": list(pred.ground_plane),
        "objects": [{"class": o.type, "score": o.score, "box2d": list(o.box2d), "dims_hwl": list(o.dims),
                     "location": list(o.location), "ry": o.ry, "alpha": o.alpha,
                     "branch_depths": [float(v) for v in pred.branch_depths[i]]}
                    for i, o in enumerate(pred.objects)],
    }


def picture_of(predictor, image_rgb: np.ndarray, P2: np.ndarray, pred, *, title: str, branches: bool) -> np.ndarray:
    """BGR picture of one prediction (:func:`monocd.engine.pictures.prediction_picture`)."""
    from monocd.engine.inference import BRANCHES_BASELINE, BRANCHES_MONOCD
    from monocd.engine.pictures import prediction_picture

    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    plane = pred.ground_plane if all(v == v for v in pred.ground_plane) else None
    names = (BRANCHES_MONOCD if predictor.cfg.model.complementary else BRANCHES_BASELINE) if branches else ()
    return prediction_picture(bgr, P2, pred.objects, classes=predictor.cfg.data.classes, plane=plane, title=title,
                              branch_depths=pred.branch_depths, branch_names=names)


@dataclass
class ClipSummary:
    frames: int
    objects: int
    jsonl: Path
    video: Path | None
    seconds: float


def predict_clip(predictor, frames: VideoFrames | FolderFrames, P2: np.ndarray, out_dir: str | Path, *,
                 fps: float | None = None, video: bool = True, progress_file: IO[str] | None = None,
                 warn=None) -> ClipSummary:
    """Run ``predictor`` on every frame of ``frames`` with the one camera ``P2``; write ``predictions.jsonl``
    and (``video``) ``annotated.mp4`` into ``out_dir``. ``warn(text)`` receives warnings (default: stderr)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    warn = warn or (lambda text: print(text, file=sys.stderr))
    fps = fps or frames.fps or DEFAULT_FPS
    jsonl, video_path = out / JSONL_NAME, out / VIDEO_NAME
    writer, size, first, n_obj, n = None, None, None, 0, 0
    t0 = time.perf_counter()
    try:
        with jsonl.open("w") as f, progress_bar(len(frames), f"predict {frames.path.name}", progress_file) as bar:
            for frame in frames:
                h, w = frame.image.shape[:2]
                if first is None:
                    first = (w, h)
                    text = principal_point_warning(P2, first, str(frames.path))
                    if text:
                        warn(text)
                elif (w, h) != first:
                    raise MonocdError(f"{frames.path}: frame {frame.index} ({frame.name}) is {w}x{h}, the clip's "
                                      f"first frame {first[0]}x{first[1]}: one intrinsics need one image size")
                pred = predictor(frame.image, P2)
                rec = {"frame": frame.index, "name": frame.name, "time_s": frame.index / fps,
                       **prediction_record(pred, image=frame.name, image_size=(w, h))}
                f.write(json.dumps(rec) + "\n")
                f.flush()
                n_obj += len(pred.objects)
                if video:
                    pic = picture_of(predictor, frame.image, P2, pred, branches=False,
                                     title=f"{frame.name} ({pred.fit})")
                    # even sides: the usual 4:2:0 codecs drop an odd last row / column
                    pic = cv2.copyMakeBorder(pic, 0, pic.shape[0] % 2, 0, pic.shape[1] % 2, cv2.BORDER_CONSTANT,
                                             value=(255, 255, 255))
                    if writer is None:
                        size = (pic.shape[1], pic.shape[0])
                        writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
                        if not writer.isOpened():
                            raise MonocdError(f"{video_path}: OpenCV cannot write an mp4v video here")
                    if (pic.shape[1], pic.shape[0]) != size:  # not expected: the picture size follows the image's
                        pic = cv2.resize(pic, size, interpolation=cv2.INTER_AREA)
                    writer.write(pic)
                n += 1
                bar.update(1)
    finally:
        if writer is not None:
            writer.release()
    return ClipSummary(frames=n, objects=n_obj, jsonl=jsonl, video=video_path if video else None,
                       seconds=time.perf_counter() - t0)
