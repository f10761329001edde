import dataclasses

import pytest

from monocd.engine.config import Config, config_to_dict, load_config, save_config
from monocd.errors import ConfigError


def test_defaults_are_the_released_schedule():
    cfg = load_config()
    assert cfg.solver.lr == 3e-4 and cfg.solver.weight_decay == 1e-5 and cfg.solver.bias_lr_factor == 2.0
    assert cfg.solver.batch_size == 8 and cfg.solver.epochs == 100 and cfg.solver.decay_epochs == (80, 90)
    assert cfg.data.canvas == (1280, 384) and cfg.data.classes == ("Car",)


def test_overrides_are_typed(tmp_path):
    cfg = load_config(None, ["solver.lr=1e-4", "data.classes=[Car, Pedestrian]", "model.complementary=false",
                             "data.filters.max_depth=50"])
    assert cfg.solver.lr == 1e-4 and cfg.data.classes == ("Car", "Pedestrian")
    assert cfg.model.complementary is False and cfg.data.filters.max_depth == 50.0


@pytest.mark.parametrize("override, match", [
    ("solver.lrr=1", "unknown config key solver.lrr"),
    ("nothing.x=1", "unknown config key nothing"),
    ("solver.lr=fast", "solver.lr .*expected a number"),
    ("solver.epochs=1.5", "solver.epochs .*expected an integer"),
    ("model.neck=resnet", "model.neck .*expected one of 'dcn', 'plain'"),
    ("data.canvas=[1,2,3]", "data.canvas .*expected a list of 2"),
    ("solver.lr", "must look like key.sub=value"),
])
def test_bad_keys_and_values_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_yaml_base_and_round_trip(tmp_path):
    (tmp_path / "base.yaml").write_text("solver:\n  lr: 0.001\n  epochs: 3\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\nsolver:\n  epochs: 5\nseed: 3\n")
    cfg = load_config(tmp_path / "child.yaml")
    assert cfg.solver.lr == 0.001 and cfg.solver.epochs == 5 and cfg.seed == 3
    save_config(cfg, tmp_path / "saved.yaml")
    assert load_config(tmp_path / "saved.yaml") == cfg
    assert config_to_dict(cfg)["solver"]["decay_epochs"] == [80, 90]


def test_typo_in_file_names_file(tmp_path):
    (tmp_path / "bad.yaml").write_text("solver:\n  bacth_size: 4\n")
    with pytest.raises(ConfigError, match=r"solver.bacth_size \(in .*bad.yaml\)"):
        load_config(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().seed = 1  # type: ignore[misc]


def test_ablation_and_released_switches_reach_loss_and_decode():
    import torch

    from monocd.engine import build
    from monocd.engine.config import load_config
    from monocd.models.losses import LossWeights, compute_losses
    from tests.models.helpers import DIM_MEAN, SCENE_BOXES, make_scene, targets_to_outputs

    cfg = load_config("configs/monocd_released.yaml", ["model.y_source=fixed", "model.comp_form=eq15"])
    assert cfg.released_bugs.y_glo_doubled_center and cfg.released_bugs.comp_loss_sum
    opts = build.decode_options(cfg)
    assert opts.released_semantics and opts.y_source == "fixed" and opts.comp_form == "eq15"
    assert build.decode_options(load_config("configs/monocd_released.yaml", ["decode.y_source=plane"])).y_source == "plane"
    default = load_config("configs/monocd_kitti.yaml")
    assert not build.decode_options(default).released_semantics
    assert not default.released_bugs.y_glo_doubled_center and not default.released_bugs.comp_loss_sum
    scene = make_scene([SCENE_BOXES])
    scene["image"] = torch.zeros(1, 3, 8, 8)
    out = targets_to_outputs(scene, dim_mean=DIM_MEAN[:1])
    out = {k: v + 0.2 for k, v in out.items()}
    got = build.build_loss(cfg)(out, scene)
    want = compute_losses(out, scene, weights=LossWeights(), dim_mean=DIM_MEAN[:1], complementary=True,
                          y_source="fixed", comp_form="eq15", y_glo_doubled_center=True, comp_loss_sum=True)
    assert {k: float(v) for k, v in got.items()} == pytest.approx({k: float(v) for k, v in want.items()})
