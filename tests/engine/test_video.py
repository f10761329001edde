"""``monocd predict --video`` / ``--frames`` end to end on tiny clips, and their error cases."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest

from monocd.cli import main
from monocd.engine import video
from monocd.engine.pictures import picture_scale
from monocd.errors import MonocdError
from tests.conftest import KITTI_FIXTURE
from tests.engine.test_commands import write_checkpoint

INTRINSICS = "144.3,144.3,121.9,35.1"  # KITTI's P2 scaled to 248 x 76


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "random.pth"
    write_checkpoint(path, "decode.score_threshold=0.0", "decode.max_detections=5")
    return path


def clip_frames(n: int = 4, size: tuple[int, int] = (248, 76)) -> list[np.ndarray]:
    """``n`` BGR frames: the real KITTI frame shrunk to ``size``, shifted a little each frame."""
    img = cv2.resize(cv2.imread(str(KITTI_FIXTURE / "training" / "image_2" / "000001.png")), size)
    return [np.roll(img, 3 * i, axis=1) for i in range(n)]


def expected_picture_size(w: int, h: int) -> tuple[int, int]:
    """Front view scaled by ``picture_scale`` + gap 4 + a square BEV as tall as it, rounded up to even sides."""
    s = picture_scale(w, h)
    fw, fh = round(w * s), round(h * s)
    return fw + 4 + fh + (fw + 4 + fh) % 2, fh + fh % 2


def test_video_end_to_end(ckpt, tmp_path, capsys):
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (248, 76))
    for frame in clip_frames():
        writer.write(frame)
    writer.release()
    rc = main(["predict", "--ckpt", str(ckpt), "--video", str(path), "--intrinsics", INTRINSICS,
               "--out", str(tmp_path / "out")])
    assert rc == 0
    lines = (tmp_path / "out" / "predictions.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    assert [r["frame"] for r in recs] == [0, 1, 2, 3]
    assert [r["time_s"] for r in recs] == pytest.approx([0.0, 0.2, 0.4, 0.6])
    for r in recs:
        assert r["image_size"] == [248, 76] and r["fit"] == "padded" and r["name"] == f"clip.mp4#{r['frame']}"
        assert 1 <= len(r["objects"]) <= 5 and len(r["objects"][0]["branch_depths"]) == 7
        for o in r["objects"]:
            assert 0 <= o["box2d"][0] <= o["box2d"][2] <= 247 and 0 <= o["box2d"][1] <= o["box2d"][3] <= 75
    cap = cv2.VideoCapture(str(tmp_path / "out" / "annotated.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 4 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    assert size == expected_picture_size(248, 76) == (1305 + 4 + 400 + 1, 400)  # 248 * 400 / 76 = 1305.3
    cap.release()
    captured = capsys.readouterr()
    assert "predict clip.mp4: 4/4 (100%) frames" in captured.err  # line progress: stderr is not a terminal
    assert "4 frames" in captured.out


def test_frames_folder_in_name_order_and_no_video(ckpt, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for name, frame in zip(("b.png", "a.png", "c.jpg"), clip_frames(3)):
        cv2.imwrite(str(folder / name), frame)
    (folder / "notes.txt").write_text("not a frame")
    rc = main(["predict", "--ckpt", str(ckpt), "--frames", str(folder), "--intrinsics", INTRINSICS,
               "--out", str(tmp_path / "out"), "--no-video", "--fps", "2"])
    assert rc == 0
    recs = [json.loads(x) for x in (tmp_path / "out" / "predictions.jsonl").read_text().splitlines()]
    assert [(r["frame"], r["name"], r["time_s"]) for r in recs] == [(0, "a.png", 0.0), (1, "b.png", 0.5),
                                                                   (2, "c.jpg", 1.0)]
    assert not (tmp_path / "out" / "annotated.mp4").exists()


def test_corrupt_frame_in_a_folder_names_file_and_index(ckpt, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    frames = clip_frames(3)
    cv2.imwrite(str(folder / "000.png"), frames[0])
    (folder / "001.png").write_bytes(b"\x89PNG broken")
    cv2.imwrite(str(folder / "002.png"), frames[2])
    rc = main(["predict", "--ckpt", str(ckpt), "--frames", str(folder), "--intrinsics", INTRINSICS,
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "frame 1 of" in err and "001.png" in err and "cannot read the image" in err
    # the frame before the broken one was written
    assert len((tmp_path / "out" / "predictions.jsonl").read_text().splitlines()) == 1


def test_frame_of_another_size_is_an_error(ckpt, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), clip_frames(1)[0])
    cv2.imwrite(str(folder / "1.png"), clip_frames(1, size=(200, 60))[0])
    rc = main(["predict", "--ckpt", str(ckpt), "--frames", str(folder), "--intrinsics", INTRINSICS,
               "--out", str(tmp_path / "out")])
    assert rc == 2 and "frame 1 (1.png) is 200x60, the clip's first frame 248x76" in capsys.readouterr().err


def test_unreadable_or_missing_video(ckpt, tmp_path, capsys):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 10)
    for path, match in ((bad, "bad.mp4: cannot open the video"), (tmp_path / "no.mp4", "no.mp4: video file not found")):
        rc = main(["predict", "--ckpt", str(ckpt), "--video", str(path), "--intrinsics", INTRINSICS,
                   "--out", str(tmp_path / "out")])
        assert rc == 2 and match in capsys.readouterr().err


class FakeCapture:
    """A capture that announces 5 frames and fails to decode the third."""

    def __init__(self, path):
        self.i = 0

    def isOpened(self):
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_COUNT: 5.0, cv2.CAP_PROP_FPS: 25.0}.get(prop, 0.0)

    def read(self):
        self.i += 1
        return (True, np.zeros((8, 8, 3), np.uint8)) if self.i <= 2 else (False, None)

    def release(self):
        pass


def test_a_frame_that_cannot_be_decoded_names_its_index(tmp_path, monkeypatch):
    path = tmp_path / "clip.avi"
    path.write_bytes(b"x")
    monkeypatch.setattr(video.cv2, "VideoCapture", FakeCapture)
    frames = video.VideoFrames(path)
    assert len(frames) == 5 and frames.fps == 25.0
    got = []
    with pytest.raises(MonocdError, match=r"clip.avi: frame 2 cannot be decoded \(the file announces 5 frames\)"):
        for f in frames:
            got.append(f.index)
    assert got == [0, 1]


def test_line_progress_when_not_a_terminal():
    out = io.StringIO()
    bar = video.progress_bar(3, "clip", out)
    assert isinstance(bar, video.LineProgress)
    with bar:
        for _ in range(3):
            bar.update(1)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("clip: 1/3 (33%) frames") and lines[-1].startswith("clip: 3/3 (100%) frames")
    assert len(lines) == 2  # the first frame and the end (within 5 s); no carriage returns
    assert "\r" not in out.getvalue()


def test_principal_point_warning(ckpt, tmp_path, capsys):
    P2 = np.array([[100.0, 0, 50, 0], [0, 100.0, 25, 0], [0, 0, 1, 0]])
    assert video.principal_point_warning(P2, (100, 50), "x") is None
    text = video.principal_point_warning(P2, (40, 50), "x.png")
    assert "x.png" in text and "(50, 25) lies outside the 40x50 image" in text
    img = tmp_path / "mine.png"
    cv2.imwrite(str(img), clip_frames(1)[0])
    # cx, cy of the 1242 x 375 original given for the 248 x 75 image
    rc = main(["predict", "--ckpt", str(ckpt), "--images", str(img), "--intrinsics", "721.5,721.5,609.6,172.9",
               "--out", str(tmp_path / "out")])
    assert rc == 0 and "(609.6, 172.9) lies outside the 248x76 image" in capsys.readouterr().err
