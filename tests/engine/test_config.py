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


# ---------------------------------------------------------------------------------------------------------
# value ranges (config.RANGES): each key just outside its range fails naming the key, its boundary passes
def _nested(key: str, value) -> dict:
    """``"data.filters.max_depth", 5`` -> ``{"data": {"filters": {"max_depth": 5}}}``."""
    out: dict = {}
    node = out
    *parents, last = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = value
    return out


def _with(key: str, value) -> dict:
    """A config dict setting ``key`` to ``value`` (every element of a tuple key), plus what the cross-field
    rules then need (min_depth below a small max_depth; the synthetic switch left off)."""
    import math

    default = _lookup(Config(), key)
    if isinstance(default, tuple) or default is None and key == "data.synthetic_tilt_deg":
        n = 1 if default is None or len(default) == 0 else len(default)
        value = [value] * (2 if key == "data.synthetic_tilt_deg" else n)
    data = _nested(key, value)
    if key == "data.filters.max_depth" or key == "data.filters.min_depth":
        data["data"]["filters"]["min_depth" if key.endswith("max_depth") else "max_depth"] = (
            0.0 if key.endswith("max_depth") else math.inf)
    return data


def _lookup(cfg, key: str):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _is_int(key: str) -> bool:
    default = _lookup(Config(), key)
    if isinstance(default, tuple):
        default = default[0] if default else 1  # decay_epochs: a tuple of ints
    if default is None:  # data.synthetic_tilt_deg: degrees
        return False
    return isinstance(default, int) and not isinstance(default, bool)


def _outside_and_boundary(key: str, bounds) -> list[tuple[object, object]]:
    """(just outside, on the boundary) pairs for each finite end of ``bounds``; an open end's "boundary" is
    the nearest allowed value (the next integer, or the next float)."""
    import math

    pairs = []
    for bound, open_, step in ((bounds.lo, bounds.lo_open, -1), (bounds.hi, bounds.hi_open, 1)):
        if bound is None:
            continue
        if _is_int(key):
            bad, good = (bound, bound - step) if open_ else (bound + step, bound)
            pairs.append((int(bad), int(good)))
        else:
            inward = math.nextafter(bound, -step * math.inf)
            outward = math.nextafter(bound, step * math.inf)
            pairs.append((float(bound), inward) if open_ else (outward, float(bound)))
    return pairs


def _range_cases():
    from monocd.engine.config import RANGES

    for key, bounds in RANGES.items():
        for bad, good in _outside_and_boundary(key, bounds):
            yield pytest.param(key, bad, good, id=f"{key}={bad!r}")


@pytest.mark.parametrize("key, bad, good", list(_range_cases()))
def test_every_ranged_key_refuses_just_outside_and_takes_its_boundary(key, bad, good):
    from monocd.engine.config import RANGES, config_from_dict

    cfg = config_from_dict(_with(key, good), "test.yaml")
    got = _lookup(cfg, key)
    assert (got[0] if isinstance(got, tuple) else got) == good
    with pytest.raises(ConfigError) as err:
        config_from_dict(_with(key, bad), "test.yaml")
    msg = str(err.value)
    assert msg.startswith(key) and "(in test.yaml)" in msg, msg
    assert repr(bad) in msg and RANGES[key].describe() in msg, msg


@pytest.mark.parametrize(("host", "key"), [("monoflex", "corner"), ("monoflex", "horizon_hm"), ("monodle", "heading"),
                                           ("monocon", "wh")])
def test_every_loss_weight_of_the_host_is_range_checked(host, key):
    from monocd.engine.config import load_config

    with pytest.raises(ConfigError, match=rf"loss\.{key} \(in .*\): -0.5 is out of range: expected >= 0"):
        load_config(None, [f"model.host={host}", f"loss.{key}=-0.5"])
    assert load_config(None, [f"model.host={host}", f"loss.{key}=0"]).loss == {key: 0.0}
    with pytest.raises(ConfigError, match=rf"unknown config key loss\.bogus .*the {host} host's loss weights"):
        load_config(None, [f"model.host={host}", "loss.bogus=1"])


def test_range_table_covers_every_numeric_field():
    """Each int / float field of every settings dataclass is in RANGES, unless it is listed here as taking
    every value of its type (none is today); a new numeric field has to be decided."""
    import typing

    from monocd.engine.config import RANGES

    unranged = set()

    def walk(cls, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            tp = typing.get_type_hints(cls)[f.name]
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(tp):
                walk(tp, key + ".")
                continue
            leaves = {a for a in typing.get_args(tp) if a is not type(None)} | {tp}
            flat = set()
            for leaf in leaves:
                flat |= {leaf, *typing.get_args(leaf)}
            if key == "loss":  # the host's weights, a mapping: each checked >= 0 (the test above)
                continue
            if flat & {int, float} and key not in RANGES:
                unranged.add(key)

    walk(Config, "")
    assert unranged == set(), unranged


@pytest.mark.parametrize("override, match", [
    ("data.canvas=[400,128]", r"data.canvas\[0\] .*400 is out of range: expected >= 32 and a multiple of 32"),
    ("data.filters.max_depth=1", "data.filters.max_depth .*must exceed data.filters.min_depth"),
    ("solver.onecycle_momentum=[0.95,0.85]", "solver.onecycle_momentum .*low <= high"),
    ("data.classes=[]", "data.classes .*at least one class"),
    ("solver.lr=.nan", "solver.lr .*nan is out of range: expected > 0"),
    ("data.filters.max_truncation=null", None),  # an optional key switched off is not range-checked
])
def test_cross_field_rules_multiples_and_nan(override, match):
    if match is None:
        assert load_config(None, [override]).data.filters.max_truncation is None
        return
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_synthetic_data_needs_frames():
    with pytest.raises(ConfigError, match="data.synthetic_frames .*at least 1 frame"):
        load_config(None, ["data.synthetic=true", "data.synthetic_frames=0"])


@pytest.mark.parametrize("override, key, shown", [
    ("solver.batch_size=0", "solver.batch_size", "0 is out of range: expected >= 1"),
    ("solver.lr=-1", "solver.lr", "-1.0 is out of range: expected > 0"),
])
def test_cli_refuses_out_of_range_values_without_a_traceback(tmp_path, capsys, override, key, shown):
    """Through the command line (before: a ZeroDivisionError / a torch ValueError traceback)."""
    from monocd.cli import main

    code = main(["train", "configs/tiny_cpu.yaml", "--out", str(tmp_path / "run"), "--set", override])
    err = capsys.readouterr().err
    assert code != 0
    assert f"{key} (in configs/tiny_cpu.yaml with overrides {override})" in err and shown in err, err
    assert "Traceback" not in err
