"""``solver.init_weights``: fine-tuning MonoCD from a checkpoint of the smaller MonoFlex baseline
(:func:`monocd.engine.checkpoint.warm_start_weights`, :func:`monocd.engine.trainer.warm_start`)."""

import re

import pytest
import torch

from monocd.engine import build
from monocd.engine.checkpoint import load_checkpoint, warm_start_weights
from monocd.engine.config import load_config
from monocd.engine.trainer import train
from monocd.errors import MonocdError

BASE, CD = "configs/bench/monoflex.yaml", "configs/bench/monocd.yaml"
TINY_NET = ["model.head_conv=8", "model.pretrained=false"]
STEM = "heads.stems"
STEM_KEYS = [f"{STEM}.conv.weight", f"{STEM}.bn.weight", f"{STEM}.bn.bias", f"{STEM}.bn.running_mean",
             f"{STEM}.bn.running_var"]  # per output channel: copied block by block


def _model(config):
    torch.manual_seed(1)
    return build.build_model(load_config(config, TINY_NET))


def _random_state(model, seed=0):
    torch.manual_seed(seed)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    for v in state.values():
        if v.is_floating_point():
            v.normal_()
        else:
            v.fill_(7)  # num_batches_tracked: differs from a fresh network's 0
    return state


def _copy(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def nets():
    base, cd = _model(BASE), _model(CD)
    assert base.heads.stems.names + ("comp_log_sigma",) == cd.heads.stems.names  # what the tests rely on
    return base, cd, _random_state(base)


def _expected_fresh(cd_state, base_state):
    return sorted({k for k in cd_state if k not in base_state} | {f"{k}[comp_log_sigma]" for k in STEM_KEYS})


def _assert_warm_started(cd_state, before, base_state, src_names, stems):
    w = stems.width
    for k, v in base_state.items():
        if tuple(v.shape) == tuple(cd_state[k].shape):
            assert torch.equal(cd_state[k], v), k
        else:
            assert k in STEM_KEYS, k
    for k in STEM_KEYS:
        assert cd_state[k].shape[0] == len(stems.names) * w
        for i, name in enumerate(src_names):
            assert torch.equal(cd_state[k][stems.index(name)], base_state[k][i * w:(i + 1) * w]), (k, name)
        comp = stems.index("comp_log_sigma")
        assert torch.equal(cd_state[k][comp], before[k][comp]), k
        assert not torch.equal(cd_state[k][comp], base_state[k][-w:]), k  # not shifted / copied from elsewhere
    comp_keys = [k for k in cd_state if k.startswith("heads.complementary.")]
    assert comp_keys and all(k not in base_state for k in comp_keys)
    for k in comp_keys:
        assert torch.equal(cd_state[k], before[k]), k


def test_baseline_weights_into_monocd(nets):
    base, _, base_state = nets
    cd = _model(CD)
    before = _copy(cd)
    fresh = warm_start_weights(cd, {"model": base_state}, "x.pth",
                               source_stems={STEM: base.heads.stems.names})
    after = cd.state_dict()
    _assert_warm_started(after, before, base_state, base.heads.stems.names, cd.heads.stems)
    assert fresh == _expected_fresh(after, base_state)
    assert len(fresh) == 16 + 5  # the horizon head and comp_out (16 tensors), the 5 stem tensors' new block
    # everything the checkpoint had is taken: only the listed tensors / blocks still equal their initialisation
    assert all(torch.equal(after[k], before[k]) for k in fresh if "[" not in k)


def test_stem_blocks_are_matched_by_name_not_position(nets):
    # a checkpoint whose stem lists the branches in another order (reversed): the blocks follow the names
    base, _, base_state = nets
    names = base.heads.stems.names
    w = base.heads.stems.width
    rev = tuple(reversed(names))
    permuted = dict(base_state)
    for k in STEM_KEYS:
        permuted[k] = torch.cat([base_state[k][names.index(n) * w:(names.index(n) + 1) * w] for n in rev])
    assert not torch.equal(permuted[STEM_KEYS[0]], base_state[STEM_KEYS[0]])
    cd = _model(CD)
    before = _copy(cd)
    fresh = warm_start_weights(cd, permuted, "x.pth", source_stems={STEM: rev})  # a bare state dict
    _assert_warm_started(cd.state_dict(), before, base_state, names, cd.heads.stems)
    assert fresh == _expected_fresh(cd.state_dict(), base_state)


def test_same_network_copies_everything(nets):
    _, cd, _ = nets
    src = _random_state(cd, seed=3)
    target = _model(CD)
    assert warm_start_weights(target, {"model": src}, "x.pth") == []
    for k, v in target.state_dict().items():
        assert torch.equal(v, src[k]), k


def _assert_refused(cd, ckpt, key, **kw):
    before = _copy(cd)
    with pytest.raises(MonocdError, match=re.escape(key)) as err:
        warm_start_weights(cd, ckpt, "some/base.pth", **kw)
    assert "some/base.pth" in str(err.value) and "cannot start from these weights" in str(err.value)
    for k, v in cd.state_dict().items():  # nothing loaded on a refusal
        assert torch.equal(v, before[k]), k
    return str(err.value)


def test_extra_key_is_refused(nets):
    base, _, base_state = nets
    msg = _assert_refused(_model(CD), {"model": {**base_state, "heads.extra.weight": torch.zeros(3)}},
                          "heads.extra.weight", source_stems={STEM: base.heads.stems.names})
    assert "not in this network: heads.extra.weight" in msg


def test_wrong_shape_outside_the_stems_is_refused(nets):
    base, _, base_state = nets
    key = next(k for k, v in base_state.items() if k.startswith("backbone.") and v.dim() == 4)
    bad = {**base_state, key: torch.zeros(1, *base_state[key].shape[1:])}
    msg = _assert_refused(_model(CD), {"model": bad}, key, source_stems={STEM: base.heads.stems.names})
    assert f"{key} {tuple(bad[key].shape)} in the checkpoint vs {tuple(base_state[key].shape)} here" in msg


def test_differently_sized_stem_needs_source_stems(nets):
    base, _, base_state = nets
    for kw in ({}, {"source_stems": {}}, {"source_stems": {"other.stems": base.heads.stems.names}}):
        msg = _assert_refused(_model(CD), {"model": base_state}, f"{STEM}.conv.weight", **kw)
        assert "(72, 64, 3, 3) in the checkpoint vs (80, 64, 3, 3) here" in msg


def test_source_stems_that_do_not_fit_are_refused(nets):
    base, _, base_state = nets
    names = base.heads.stems.names
    # a branch name this network lacks
    msg = _assert_refused(_model(CD), {"model": base_state}, f"{STEM}.conv.weight",
                          source_stems={STEM: ("nope",) + names[1:]})
    assert "'nope' is not a branch of this network" in msg
    # fewer names than the checkpoint's blocks
    _assert_refused(_model(CD), {"model": base_state}, f"{STEM}.conv.weight", source_stems={STEM: names[:-1]})


# --- through the trainer ---------------------------------------------------------------------------------------


def _train_cfg(config, root, *extra):
    return load_config(config, [f"data.root={root}", "data.synthetic_frames=8", "data.synthetic_size=[256,96]",
                                "data.canvas=[256,96]", "data.synthetic_profile=kitti", "solver.batch_size=2",
                                "data.num_workers=0", *TINY_NET, *extra])


def _quiet(cfg, out, **kw):
    return train(cfg, out, progress=False, log=lambda s: None, device="cpu", **kw)


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("warm")
    root = tmp / "data"
    res = _quiet(_train_cfg(BASE, root), tmp / "base", stop_at=2)
    assert res.iterations == 2
    return root, tmp / "base" / "last.pth"


def test_trainer_starts_from_the_baseline(baseline_run, tmp_path):
    root, ckpt_path = baseline_run
    base_ckpt = load_checkpoint(ckpt_path)
    base_state = base_ckpt["model"]
    out = tmp_path / "cd"
    res = _quiet(_train_cfg(CD, root, f"solver.init_weights={ckpt_path}", "seed=5"), out, stop_at=0)
    assert res.iterations == 0
    state = res.model.state_dict()
    backbone = [k for k in base_state if k.startswith("backbone.")]
    assert backbone
    for k in backbone:
        assert torch.equal(state[k], base_state[k]), k
    # the stem blocks by branch name, in the order of the network the checkpoint's config builds
    src_names = build.build_model(_train_cfg(BASE, root)).heads.stems.names
    stems = res.model.heads.stems
    for k in STEM_KEYS:
        for i, name in enumerate(src_names):
            w = stems.width
            assert torch.equal(state[k][stems.index(name)], base_state[k][i * w:(i + 1) * w]), (k, name)
    # a fresh MonoCD network of the same seed does not have these weights: the equality above is the warm start
    torch.manual_seed(5)
    fresh_net = build.build_model(_train_cfg(CD, root, "seed=5"))
    assert not all(torch.equal(fresh_net.state_dict()[k], base_state[k]) for k in backbone)
    expected = _expected_fresh(state, base_state)
    text = (out / "log.txt").read_text()
    assert f"started from the weights of {ckpt_path}; {len(expected)} tensors of this network are not in it" in text
    assert ", ".join(expected) in text
    # a saved run: one iteration more, the checkpoint the run writes holds the warm-started network
    res = _quiet(_train_cfg(CD, root, f"solver.init_weights={ckpt_path}", "seed=5"), tmp_path / "cd1", stop_at=1)
    assert res.iterations == 1
    saved = load_checkpoint(tmp_path / "cd1" / "last.pth")
    assert saved["iteration"] == 1 and set(saved["model"]) == set(state)
    assert saved["config"]["solver"]["init_weights"] == str(ckpt_path)


def test_resume_ignores_init_weights(baseline_run, tmp_path):
    root, ckpt_path = baseline_run
    base_state = load_checkpoint(ckpt_path)["model"]
    out = tmp_path / "cd"
    cfg = _train_cfg(CD, root, "seed=5")
    _quiet(cfg, out, stop_at=1)
    own = load_checkpoint(out / "last.pth")["model"]
    cfg = _train_cfg(CD, root, "seed=5", f"solver.init_weights={ckpt_path}")
    res = _quiet(cfg, out, stop_at=1, resume=True)  # already at iteration 1: loads, trains nothing
    assert res.iterations == 1
    state = res.model.state_dict()
    assert state.keys() == own.keys()
    for k, v in own.items():
        assert torch.equal(state[k], v), k
    assert any(not torch.equal(state[k], base_state[k]) for k in base_state if k.startswith("backbone."))
    text = (out / "log.txt").read_text()
    assert "started from the weights of" not in text
    assert f"resumed from {out / 'last.pth'} at iteration 1" in text


DLE = "configs/bench/monodle.yaml"


def test_init_only_copies_the_named_modules_of_another_host(nets):
    """MonoFlex weights -> a MonoDLE network: only the backbone and neck (same modules in every host) are
    copied; the heads keep this network's fresh initialisation; without ``only`` the MonoFlex heads do not fit."""
    base, _, base_state = nets
    dle = _model(DLE)
    before = _copy(dle)
    ckpt = {"model": base_state}
    with pytest.raises(MonocdError, match="not in this network"):
        warm_start_weights(_model(DLE), ckpt, "flex.pth")
    fresh = warm_start_weights(dle, ckpt, "flex.pth", only=("backbone", "neck"))
    state = dle.state_dict()
    copied = [k for k in base_state if k.startswith(("backbone.", "neck."))]
    assert len(copied) == 240
    for k in copied:
        assert torch.equal(state[k], base_state[k]), k
    heads = [k for k in state if k.startswith("heads.")]
    assert heads and fresh == sorted(heads)
    for k in heads:
        assert torch.equal(state[k], before[k]), k


def test_init_only_names_a_prefix_the_checkpoint_lacks(nets):
    _, _, base_state = nets
    with pytest.raises(MonocdError, match=re.escape("flex.pth: solver.init_only names backbon, which the checkpoint "
                                                    "has no tensors under (its top-level modules: backbone, heads, neck)")):
        warm_start_weights(_model(DLE), {"model": base_state}, "flex.pth", only=("backbon", "neck"))
    # a prefix matches whole module names only ("neck" is not "ne")
    with pytest.raises(MonocdError, match="names ne,"):
        warm_start_weights(_model(DLE), {"model": base_state}, "flex.pth", only=("ne",))
