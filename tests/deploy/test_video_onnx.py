"""``monocd predict --onnx ... --video`` / ``--viz``: the onnxruntime backend through the clip and picture
paths gives the records and pictures of ``--ckpt`` (the sparse-heads export of a conditioned network)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from monocd.cli import main
from monocd.engine.checkpoint import atomic_save
from monocd.engine.config import config_to_dict, load_config
from tests.deploy.test_export import CALIB, COMMON, IMAGES, PROFILES, TINY, conditioned_network
from tests.engine.test_video import clip_frames

INTRINSICS = "60.0,60.0,59.0,27.0"  # a camera for the 118 x 54 clip


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("video_onnx")
    cfg = load_config(TINY, list(COMMON + PROFILES["released"]))
    ckpt = root / "released.pth"
    atomic_save({"model": conditioned_network(cfg).state_dict(), "config": config_to_dict(cfg)}, ckpt)
    onnx_path = root / "released.onnx"
    assert main(["export", "--ckpt", str(ckpt), "--out", str(onnx_path)]) == 0
    return ckpt, onnx_path


def test_video_through_onnx_gives_the_records_of_the_checkpoint(models, tmp_path):
    ckpt, onnx_path = models
    clip = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (118, 54))
    for frame in clip_frames(3, size=(118, 54)):
        writer.write(frame)
    writer.release()
    common = ["--video", str(clip), "--intrinsics", INTRINSICS]
    assert main(["predict", "--ckpt", str(ckpt), *common, "--out", str(tmp_path / "torch")]) == 0
    assert main(["predict", "--onnx", str(onnx_path), *common, "--out", str(tmp_path / "onnx"),
                 "--device", "cpu"]) == 0
    recs = {}
    for run in ("torch", "onnx"):
        recs[run] = [json.loads(line) for line in (tmp_path / run / "predictions.jsonl").read_text().splitlines()]
        cap = cv2.VideoCapture(str(tmp_path / run / "annotated.mp4"))
        assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 3
        cap.release()
    assert [r["frame"] for r in recs["onnx"]] == [0, 1, 2]
    n = 0
    for a, b in zip(recs["torch"], recs["onnx"], strict=True):
        assert a["fit"] == b["fit"] and len(a["objects"]) == len(b["objects"])
        n += len(a["objects"])
        for oa, ob in zip(a["objects"], b["objects"]):
            assert oa["class"] == ob["class"]
            np.testing.assert_allclose(oa["location"], ob["location"], rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(oa["branch_depths"], ob["branch_depths"], rtol=1e-4, atol=1e-4)
    assert n > 0


def test_pictures_through_onnx(models, tmp_path):
    ckpt, onnx_path = models
    common = ["--images", str(IMAGES / "000001.png"), "--calib", str(CALIB), "--viz"]
    assert main(["predict", "--ckpt", str(ckpt), *common, "--out", str(tmp_path / "torch")]) == 0
    assert main(["predict", "--onnx", str(onnx_path), *common, "--out", str(tmp_path / "onnx"), "--device", "cpu"]) == 0
    lines = {run: (tmp_path / run / "000001.txt").read_text().splitlines() for run in ("torch", "onnx")}
    assert len(lines["torch"]) == len(lines["onnx"]) > 0  # boxes to draw
    pictures = {run: sorted(p.name for p in (tmp_path / run).rglob("*.png")) for run in ("torch", "onnx")}
    assert pictures["torch"] == pictures["onnx"] and pictures["onnx"]
    for name in pictures["onnx"]:
        a = cv2.imread(str(next((tmp_path / "torch").rglob(name))))
        b = cv2.imread(str(next((tmp_path / "onnx").rglob(name))))
        assert a.shape == b.shape
        # the same boxes drawn: at most a few anti-aliased pixels differ where a coordinate rounds the other way
        assert (np.abs(a.astype(int) - b.astype(int)).max(-1) > 40).mean() < 1e-3
