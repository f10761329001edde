"""The released weights run on a user's image: ``convert-official`` stores the config, ``predict`` takes it;
a checkpoint without a config needs ``--config``."""

from __future__ import annotations

import json

import torch

from monocd.cli import main
from monocd.engine import build
from monocd.engine.checkpoint import atomic_save
from monocd.engine.config import load_config
from tests.conftest import KITTI_FIXTURE
from tests.models.test_convert import official_state

IMAGE = KITTI_FIXTURE / "training" / "image_2" / "000001.png"
CALIB = KITTI_FIXTURE / "training" / "calib" / "000001.txt"


def trained_like(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Random released weights at the scale of an initialised network (conv weights ~ 1 / sqrt(fan-in),
    offsets small), so that the activations stay finite through the 90 layers."""
    out = {}
    for k, v in state.items():
        if v.is_floating_point() and v.dim() == 4:
            v = v / v[0].numel() ** 0.5 * (0.01 if "conv_offset_mask" in k else 1.0)
        out[k] = v
    return out


def test_converted_release_predicts_on_an_image(tmp_path, capsys):
    src, dst = tmp_path / "model_moderate_best_soft.pth", tmp_path / "converted.pth"
    torch.save({"model": trained_like(official_state(seed=4))}, src)
    assert main(["convert-official", str(src), str(dst)]) == 0
    ckpt = torch.load(dst, weights_only=True)
    released = load_config("configs/monocd_released.yaml")
    cfg = ckpt["config"]
    assert cfg["model"]["horizon_profile"] == "released" and cfg["data"]["horizon_source"] == "planes"
    assert cfg["data"]["canvas"] == list(released.data.canvas) and cfg["model"]["pretrained"] is False
    # the stored config runs as it is; a smaller canvas (an override) keeps the CPU test short
    rc = main(["predict", "--ckpt", str(dst), "--images", str(IMAGE), "--calib", str(CALIB), "--out",
               str(tmp_path / "out"), "--set", "data.canvas=[320,128]", "--set", "decode.score_threshold=0.0",
               "--set", "decode.max_detections=4"])
    assert rc == 0, capsys.readouterr().err
    rec = json.loads((tmp_path / "out" / "000001.json").read_text())
    assert rec["fit"] == "resized x0.2576"  # 1242 x 375 into 320 x 128: min(320/1242, 128/375) = 0.25765
    assert 1 <= len(rec["objects"]) <= 4 and len(rec["objects"][0]["branch_depths"]) == 7
    assert all(v == v for o in rec["objects"] for v in o["location"])  # finite, not NaN
    assert (tmp_path / "out" / "000001.txt").read_text().count("\n") == len(rec["objects"])


def test_checkpoint_without_config_needs_config(tmp_path, capsys):
    cfg = load_config("configs/tiny_cpu.yaml")
    torch.manual_seed(0)
    atomic_save({"model": build.build_model(cfg).state_dict()}, tmp_path / "bare.pth")
    args = ["predict", "--ckpt", str(tmp_path / "bare.pth"), "--images", str(IMAGE), "--calib", str(CALIB),
            "--out", str(tmp_path / "out")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the checkpoint has no config (was it written by `monocd train`?)" in err and "--config" in err
    assert main(args + ["--config", "configs/tiny_cpu.yaml"]) == 0
    assert (tmp_path / "out" / "000001.json").is_file()
    # a config whose network differs from the weights is a clear error, not a traceback
    assert main(args + ["--config", "configs/tiny_cpu.yaml", "--set", "model.head_conv=8"]) == 2
    assert "do not fit the network of the config" in capsys.readouterr().err


def test_convert_refuses_a_config_of_another_host(tmp_path, capsys):
    src, dst = tmp_path / "model_moderate_best_soft.pth", tmp_path / "converted.pth"
    torch.save({"model": official_state(seed=5)}, src)
    assert main(["convert-official", str(src), str(dst), "--config", "configs/monodle_cd_kitti.yaml"]) == 2
    err = capsys.readouterr().err
    assert "weights are those of the MonoFlex host" in err and "model.host='monodle'" in err, err
    assert not dst.exists()
