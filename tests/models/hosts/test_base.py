"""The host base class's own logic (monocd.models.hosts.base) on a toy host, no network: the refusals and
their exact messages (one wording for every host), the options and weights it resolves, and the defaults of
its optional hooks. The template methods themselves are checked through every real host in
``test_contract.py`` and against hand computations in the MonoFlex, MonoDLE, MonoCon and SMOKE files."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from monocd.errors import MonocdError
from monocd.geometry import Calibration
from monocd.models.heads import ComplementaryBranch
from monocd.models.hosts.base import DecodeOptions, Host, LossOptions


@dataclass(frozen=True)
class ToyOptions:
    width: int = 3
    deep: bool = False


@dataclass(frozen=True)
class ToyWeights:
    hm: float = 1.0


class Toy(Host):
    name = "toy"
    num_comp_depths = 2
    Options = ToyOptions
    LossWeights = ToyWeights
    comp_forms = ("eq14", "eq15")


class FusingToy(Toy):
    name = "fusing"
    fuses_complementary_stems = True


def branch(num_depths: int, own_stems: bool, profile: str = "paper") -> ComplementaryBranch:
    return ComplementaryBranch(8, 8, profile, own_stems=own_stems, num_depths=num_depths)


def test_check_branch_accepts_the_carried_depths_or_the_horizon_only_control():
    Toy.check_branch(None)
    Toy.check_branch(branch(2, own_stems=True))
    Toy.check_branch(branch(0, own_stems=True))  # the horizon-only control
    FusingToy.check_branch(branch(2, own_stems=False))


def test_check_branch_refuses_another_depth_count_with_its_message():
    with pytest.raises(MonocdError) as err:
        Toy.check_branch(branch(3, own_stems=True))
    assert str(err.value) == ("the toy host carries 2 complementary depths (or 0 for the horizon-only control); "
                              "the branch has 3")


def test_check_branch_refuses_stems_computed_in_the_wrong_place():
    with pytest.raises(MonocdError) as err:
        Toy.check_branch(branch(2, own_stems=False))
    assert str(err.value) == "the toy host computes the complementary stems in the branch (own_stems=True)"
    with pytest.raises(MonocdError) as err:
        FusingToy.check_branch(branch(2, own_stems=True))
    assert str(err.value) == "the fusing host computes the complementary stems in its own fused stem"
    # the paper profile's horizon-only branch has no 3x3 stem at all: nothing to place
    FusingToy.check_branch(branch(0, own_stems=True))
    Toy.check_branch(branch(0, own_stems=False))


def test_options_of_resolves_defaults_mappings_and_instances():
    assert Toy.options_of(None) == ToyOptions()
    assert Toy.options_of({}) == ToyOptions()
    assert Toy.options_of({"width": 5}) == ToyOptions(width=5, deep=False)
    given = ToyOptions(deep=True)
    assert Toy.options_of(given) is given


def test_options_of_names_the_unknown_option_and_the_known_ones():
    with pytest.raises(MonocdError) as err:
        Toy.options_of({"wdth": 5, "deep": True, "colour": 1})
    assert str(err.value) == "the toy host has no option colour, wdth; its options: width, deep"
    with pytest.raises(MonocdError) as err:
        Host.options_of({"x": 1})
    assert str(err.value) == "the  host has no option x; its options: none"
    with pytest.raises(MonocdError) as err:
        Toy.options_of(ToyWeights())
    assert str(err.value) == "the toy host's options are a ToyOptions, got ToyWeights"


def test_weights_of_resolves_defaults_and_refuses_another_hosts_weights():
    assert Toy.weights_of(None) == ToyWeights()
    mine = ToyWeights(hm=2.5)
    assert Toy.weights_of(mine) is mine
    with pytest.raises(MonocdError) as err:
        Toy.weights_of(ToyOptions())
    assert str(err.value) == "the toy host's loss weights are a ToyWeights, got ToyOptions"


@pytest.mark.parametrize("options", [DecodeOptions(released_semantics=True), LossOptions(y_glo_doubled_center=True)])
def test_check_options_refuses_the_release_switches_without_a_released_variant(options):
    with pytest.raises(MonocdError) as err:
        Toy.check_options(options)
    which = "decode.released_semantics" if isinstance(options, DecodeOptions) else "released_bugs.y_glo_doubled_center"
    assert str(err.value) == (f"{which} reproduce the MonoCD release, whose host is MonoFlex; the toy host has no "
                              "released MonoCD variant: set it to false")

    class Released(Toy):
        released_variant = True

    Released.check_options(options)


def test_check_options_refuses_a_form_the_segments_do_not_define_only_with_the_branch():
    Toy.check_options(DecodeOptions(complementary=True, comp_form="eq15"))
    Toy.check_options(LossOptions(complementary=False, comp_form="z_glo"))  # no complementary depth: no form
    with pytest.raises(MonocdError) as err:
        Toy.check_options(LossOptions(complementary=True, comp_form="z_glo"))
    assert str(err.value) == "model.comp_form='z_glo': the toy host's segments define only 'eq14', 'eq15'"


def test_default_hooks():
    batch = {"center": torch.tensor([[[3, 1], [0, 2]]])}  # (x, y) out px
    assert Toy.object_index(batch, 10).tolist() == [[13, 20]]
    assert Toy.loss_index(batch, {}, 10).tolist() == [[13, 20]]
    assert Toy.prepare_targets({}, batch, LossOptions()) == {}
    host = Toy()
    assert not host.supports_sparse_heads and Toy.tied_rows and Toy.dense_keys == ()
    for call in (lambda: host.dense_maps(torch.zeros(1)), lambda: host.maps_at(torch.zeros(1), torch.zeros(1))):
        with pytest.raises(MonocdError) as err:
            call()
        assert str(err.value) == "the toy host has no sparse heads (dense_maps / maps_at): export it with --dense-heads"
    with pytest.raises(NotImplementedError):
        _ = host.heatmap_conv
    # the release's confidence: heat * (1 - clamp(sigma, 0.01, 1))
    heat, sigma = torch.tensor([0.8, 0.8, 0.8, 0.5]), torch.tensor([0.001, 0.25, 3.0, 0.5])
    assert Toy.confidence(heat, sigma).tolist() == pytest.approx([0.8 * 0.99, 0.8 * 0.75, 0.0, 0.25])


def test_with_branch_adds_the_branch_maps_only_when_one_is_attached():
    features = torch.randn(1, 8, 4, 6)
    host = Toy()
    host.complementary = None
    assert host.with_branch({"heatmap": features[:, :1]}, features).keys() == {"heatmap"}
    host.complementary = branch(2, own_stems=True).eval()
    out = host.with_branch({"heatmap": features[:, :1]}, features)
    assert out.keys() == {"heatmap", "horizon", "comp_log_sigma"} and out["comp_log_sigma"].shape == (1, 2, 4, 6)


def test_keyword_forms_build_the_typed_options_and_refuse_unknown_names():
    with pytest.raises(TypeError, match="max_detection"):
        Toy.decode_kw({}, P2=torch.zeros(1, 3, 4), pad=torch.zeros(1, 2), image_size=torch.ones(1, 2),
                      max_detection=3)
    with pytest.raises(TypeError, match="weight"):
        Toy.losses_kw({}, {}, weight=ToyWeights())


class Boxless(Toy):
    """A toy host without a 2D-box head: its detections' 2D boxes are the base class's projected 3D boxes."""

    name = "boxless"
    num_comp_depths = 1

    @classmethod
    def peak_objects(cls, ctx):
        from monocd.models.complementary import HostObjects
        from monocd.models.hosts.base import PeakObjects

        B, K = ctx.pix.shape
        ones = torch.ones(B, K)
        objects = HostObjects(depths=torch.full((B, K, 1), 8.0), log_sigmas=torch.zeros(B, K, 1), height=1.5 * ones,
                              seg_v=torch.zeros(B, K, 1, 2), groups=((0,),), ground_uv=torch.zeros(B, K, 2),
                              seg_valid=torch.ones(B, K, 1, dtype=torch.bool))
        # the projected 3D centre: near the left edge and the bottom of a 100 x 60 image
        center = torch.tensor([[[2.0, 55.0], [50.0, 30.0]]])[:, :K]
        return PeakObjects(objects=objects, own_valid=torch.ones(B, K, 1, dtype=torch.bool), center_uv=center,
                           dims=torch.tensor([1.5, 1.6, 3.9]).expand(B, K, 3), alpha=torch.zeros(B, K),
                           keypoints=torch.zeros(B, K, 0, 2))


def test_decode_projects_the_3d_box_of_a_host_without_a_2d_head_and_clips_it_to_the_image():
    """The 2D box is the min / max of the 8 projected corners (P2 applied by hand here), clipped to
    [0, W - 1] x [0, H - 1]: the box at the left / bottom edge is cut there, the central one is not."""
    import math

    import numpy as np

    from monocd.geometry import box_corners

    P2 = torch.tensor([[[60.0, 0.0, 50.0, 2.0], [0.0, 60.0, 30.0, 0.5], [0.0, 0.0, 1.0, 0.01]]])
    heat = torch.full((1, 1, 15, 25), -9.0)
    heat[0, 0, 3, 5], heat[0, 0, 8, 12] = 2.0, 1.0  # two peaks (out px), K = 2
    det = Boxless.decode({"heatmap": heat}, P2=P2, pad=torch.zeros(1, 2), image_size=torch.tensor([[100, 60]]),
                         options=DecodeOptions(max_detections=2, score_threshold=0.0, y_source="fixed"))
    W, H = 100, 60
    for k, (u, v) in enumerate([(2.0, 55.0), (50.0, 30.0)]):
        # the 3D centre at depth 8 by hand (P2 with its translation column), moved down by h / 2
        z = 8.0
        x = ((u * z - P2[0, 0, 2].item() * z - P2[0, 0, 3].item() + u * P2[0, 2, 3].item()) / P2[0, 0, 0].item())
        y = ((v * z - P2[0, 1, 2].item() * z - P2[0, 1, 3].item() + v * P2[0, 2, 3].item()) / P2[0, 1, 1].item())
        loc = torch.tensor([x, y + 0.75, z])
        assert det["location"][0, k].tolist() == pytest.approx(loc.tolist(), rel=1e-4, abs=1e-4)
        ry = math.atan2(x, z)  # alpha 0
        corners = box_corners(loc[None].double(), torch.tensor([[1.5, 1.6, 3.9]]).double(),
                              torch.tensor([ry]).double())[0].numpy()  # [8, 3]
        hom = np.c_[corners, np.ones(8)] @ P2[0].double().numpy().T
        uv = hom[:, :2] / hom[:, 2:]
        expect = [max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), W - 1), min(uv[:, 1].max(), H - 1)]
        assert det["box2d"][0, k].tolist() == pytest.approx(expect, rel=1e-4, abs=1e-3)
    assert det["box2d"][0, 0, 0].item() == 0.0 and det["box2d"][0, 0, 3].item() == H - 1  # cut at the left, bottom
    assert 0 < det["box2d"][0, 1, 0].item() and det["box2d"][0, 1, 2].item() < W - 1  # the central box is whole


def test_decode_thresholds_the_confidence_of_a_host_that_asks_for_it():
    """``threshold_on_score``: ``valid`` is ``confidence >= score_threshold``; otherwise the heatmap score. The
    toy's merged sigma is e^0 = 1, so its confidence heat (1 - clamp(1, 0.01, 1)) is 0 at both peaks."""

    class OnScore(Boxless):
        name = "on_score"
        threshold_on_score = True

    heat = torch.full((1, 1, 15, 25), -9.0)
    heat[0, 0, 3, 5], heat[0, 0, 8, 12] = 2.0, 1.0
    kw = dict(P2=torch.tensor([[[60.0, 0.0, 50.0, 0.0], [0.0, 60.0, 30.0, 0.0], [0.0, 0.0, 1.0, 0.0]]]),
              pad=torch.zeros(1, 2), image_size=torch.tensor([[100, 60]]),
              options=DecodeOptions(max_detections=2, score_threshold=0.2, y_source="fixed"))
    on_heat, on_score = Boxless.decode({"heatmap": heat}, **kw), OnScore.decode({"heatmap": heat}, **kw)
    expect_heat = [1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(-1.0))]
    for det in (on_heat, on_score):
        assert det["heat"][0].tolist() == pytest.approx(expect_heat, rel=1e-5)
        assert det["sigma"][0].tolist() == pytest.approx([1.0, 1.0]) and det["score"][0].tolist() == [0.0, 0.0]
    assert on_heat["valid"][0].tolist() == [True, True]  # heat 0.88, 0.73 >= 0.2
    assert on_score["valid"][0].tolist() == [False, False]  # confidence 0 < 0.2


def test_decode_with_the_branch_refuses_a_host_whose_peak_objects_leave_seg_valid_unset():
    import dataclasses

    class SegLess(Boxless):
        name = "segless"

        @classmethod
        def peak_objects(cls, ctx):
            det = super().peak_objects(ctx)
            return dataclasses.replace(det, objects=dataclasses.replace(det.objects, seg_valid=None))

    heat = torch.full((1, 1, 15, 25), -9.0)
    heat[0, 0, 3, 5] = 2.0
    outputs = {"heatmap": heat, "comp_log_sigma": torch.zeros(1, 1, 15, 25)}
    kw = dict(P2=torch.tensor([[[60.0, 0.0, 50.0, 0.0], [0.0, 60.0, 30.0, 0.0], [0.0, 0.0, 1.0, 0.0]]]),
              pad=torch.zeros(1, 2), image_size=torch.tensor([[100, 60]]))
    with pytest.raises(AssertionError) as err:
        SegLess.decode(outputs, options=DecodeOptions(max_detections=1, y_source="fixed", complementary=True), **kw)
    assert str(err.value) == "a host's peak_objects sets seg_valid"
    SegLess.decode(outputs, options=DecodeOptions(max_detections=1, y_source="fixed"), **kw)  # no branch: not read


# -- the loss template on a toy host ---------------------------------------------------------------------------
@dataclass(frozen=True)
class GroundWeights:
    y: float = 1.0


class Ground(Host):
    """A toy host for the loss template: a direct depth read at the centre, one complementary depth (one
    segment) trained only at the slots the batch flags ``trained`` (as MonoDLE's ``mask_3d``), and three own
    terms that read the base's complementary terms: the training ``y_glo`` summed over the used slots
    (weighted), the complementary log sigmas summed over every slot (as MonoFlex's soft depth reads them), and
    a heatmap term that does not depend on the objects. ``own_losses`` returns them in another order than
    :attr:`loss_names`."""

    name = "ground"
    num_comp_depths = 1
    LossWeights = GroundWeights
    loss_names = ("sigma_term", "y_term", "heat_term")

    @classmethod
    def target_objects(cls, ctx):
        from monocd.models.complementary import HostObjects
        from monocd.models.hosts.base import TargetObjects

        B, M = ctx.mask.shape
        depth = ctx.read("depth")  # [B, M, 1]
        seg_v = torch.tensor([20.0, 14.0]).expand(B, M, 1, 2)  # (bottom, top) img px
        objects = HostObjects(depths=depth, log_sigmas=torch.zeros_like(depth), height=torch.full((B, M), 1.5),
                              seg_v=seg_v, groups=((0,),), ground_uv=ctx.gt("ground_uv"))
        trained = ctx.mask & ctx.gt("trained", torch.bool)
        return TargetObjects(objects=objects, ground_uv=ctx.gt("ground_uv"), comp_valid=trained[..., None],
                             comp_invalid=torch.zeros_like(trained)[..., None])

    @classmethod
    def own_losses(cls, ctx, targets, comp):
        from monocd.models.terms import masked_sum

        w = cls.weights_of(ctx.options.host_weights)
        terms = {"heat_term": torch.sigmoid(ctx.outputs["heatmap"]).mean()}
        if comp is not None:
            terms["y_term"] = w.y * masked_sum(comp.y_glo, ctx.mask)
            terms["sigma_term"] = comp.log_sigmas.sum()
        return terms


def ground_scene(center_dtype=torch.int64, mask=(True, True, False)):
    """One image 32 x 24 at down ratio 2 (output 16 x 12), P2 with f = 100, (cx, cy) = (16, 10). The
    predicted horizon heatmap peaks on output row 5 in every column: the line v = 2 * 5 = 10 img px = cy,
    the horizon of the flat road, so ``y_glo`` is the camera height 1.65 at any ground point below it. Slots:
    0 used and trained, 1 used (not trained), 2 empty; centres (x, y) out px (3, 6), (8, 7), (0, 0), i.e.
    flat pixels 99, 120, 0."""
    horizon = torch.full((1, 1, 12, 16), -5.0)
    horizon[0, 0, 5] = 5.0
    outputs = {"heatmap": torch.zeros(1, 1, 12, 16), "horizon": horizon,
               "depth": torch.full((1, 1, 12, 16), 10.0),
               "comp_log_sigma": torch.full((1, 1, 12, 16), 0.3, requires_grad=True)}
    batch = {"center": torch.tensor([[[3, 6], [8, 7], [0, 0]]], dtype=center_dtype),
             "mask": torch.tensor([mask]), "trained": torch.tensor([[True, False, False]]),
             "ground_uv": torch.tensor([[[6.0, 14.0], [17.0, 20.0], [0.0, 0.0]]]),
             "depth": torch.tensor([[10.0, 12.0, 0.0]]),
             "P2": torch.tensor([[[100.0, 0.0, 16.0, 0.0], [0.0, 100.0, 10.0, 0.0], [0.0, 0.0, 1.0, 0.0]]]),
             "pad": torch.zeros(1, 2), "image_size": torch.tensor([[32, 24]]),
             "horizon_heatmap": torch.zeros(1, 1, 12, 16)}
    return outputs, batch


GROUND_OPTIONS = dict(complementary=True, down_ratio=2, y_source="horizon")


def test_losses_read_y_glo_on_the_fitted_horizon_at_the_losses_down_ratio_and_order_the_terms():
    outputs, batch = ground_scene()
    terms = Ground.losses(outputs, batch, LossOptions(**GROUND_OPTIONS))
    assert list(terms) == ["sigma_term", "y_term", "heat_term", "compensated_depth_loss", "horizon_hm_loss"]
    assert terms["y_term"].item() == pytest.approx(2 * 1.65, rel=1e-5)  # the flat road's y at slots 0 and 1
    assert terms["sigma_term"].item() == pytest.approx(3 * 0.3, rel=1e-5)
    assert terms["heat_term"].item() == pytest.approx(0.5)


def test_losses_train_the_complementary_sigmas_only_at_the_groups_the_host_trains():
    """``comp.log_sigmas`` are detached outside ``comp_valid | comp_invalid``: the toy's sigma term (every
    slot) reaches the sigma map only at slot 0 (pixel 99), not at the used but untrained slot 1 (pixel 120)."""
    outputs, batch = ground_scene()
    terms = Ground.losses(outputs, batch, LossOptions(**GROUND_OPTIONS))
    sum(terms.values()).backward()
    grad = outputs["comp_log_sigma"].grad.reshape(-1)
    assert grad.nonzero().flatten().tolist() == [99]
    assert grad[120].item() == 0.0


def test_losses_kw_passes_the_hosts_weights():
    outputs, batch = ground_scene()
    terms = Ground.losses_kw(outputs, batch, weights=GroundWeights(y=2.0), **GROUND_OPTIONS)
    assert terms["y_term"].item() == pytest.approx(2.0 * 2 * 1.65, rel=1e-5)
    assert Ground.losses_kw(outputs, batch, **GROUND_OPTIONS)["y_term"].item() == pytest.approx(2 * 1.65, rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.int32, torch.int16])
def test_losses_read_the_objects_at_a_narrower_integer_loss_index_as_at_int64(dtype):
    """The template casts the host's loss index to int64 (``torch.gather`` refuses an int16 index)."""
    outputs, batch = ground_scene()
    expect = Ground.losses(outputs, batch, LossOptions(**GROUND_OPTIONS))
    outputs, batch = ground_scene(center_dtype=dtype)
    got = Ground.losses(outputs, batch, LossOptions(**GROUND_OPTIONS))
    assert {k: v.item() for k, v in got.items()} == pytest.approx({k: v.item() for k, v in expect.items()})


def test_losses_empty_batch_guard_follows_the_option_over_the_hosts_default():
    class Guarded(Ground):
        name = "guarded"
        zero_if_empty = True

    outputs, batch = ground_scene(mask=(False, False, False))
    for host, option, zeroed in ((Ground, True, True), (Ground, None, False), (Guarded, None, True),
                                 (Guarded, False, False)):
        terms = host.losses(outputs, batch, LossOptions(**GROUND_OPTIONS, zero_if_empty=option))
        assert (terms["heat_term"].item() == 0.0) == zeroed, (host.name, option)
        assert (terms["horizon_hm_loss"].item() == 0.0) == zeroed, (host.name, option)
        if not zeroed:
            assert terms["heat_term"].item() == pytest.approx(0.5)


def test_loss_context_read_detaches_the_entries_outside_the_given_mask():
    """``read(key, mask)``: the map at the objects' pixels; only the entries inside ``mask`` (``[B, M]`` or
    ``[B, M, ch]``; default the slot mask) carry gradient to the map."""
    from monocd.models.hosts.base import LossContext

    feat = torch.arange(24, dtype=torch.float32).reshape(1, 2, 3, 4).requires_grad_()
    ctx = LossContext(outputs={"heatmap": torch.zeros(1, 1, 3, 4), "x": feat}, batch={}, options=LossOptions(),
                      targets={}, index=torch.tensor([[5, 7, 0]]), mask=torch.tensor([[True, True, False]]))

    def grad_of(mask):
        feat.grad = None
        got = ctx.read("x", mask)
        assert got.tolist() == [[[5.0, 17.0], [7.0, 19.0], [0.0, 12.0]]]
        got.sum().backward()
        return {(c, p) for c, p in (feat.grad.reshape(2, -1) != 0).nonzero().tolist()}

    assert grad_of(None) == {(0, 5), (1, 5), (0, 7), (1, 7)}  # the slot mask
    assert grad_of(torch.tensor([[True, False, False]])) == {(0, 5), (1, 5)}
    assert grad_of(torch.tensor([[[False, True], [True, False], [False, False]]])) == {(1, 5), (0, 7)}


def test_loss_context_reads_per_object_outputs_only_at_the_losses_own_pixels():
    """Per-object outputs ``[B, M, ch]`` (``Host.forward_at``) are read as they are when their ``at_index`` is the
    loss's index (clamped to the map); at other pixels ``read`` refuses, naming the key and ``at_index``."""
    from monocd.errors import MonocdError
    from monocd.models.hosts.base import LossContext

    per = torch.arange(6, dtype=torch.float32).reshape(1, 3, 2)
    index, mask = torch.tensor([[5, 7, 0]]), torch.tensor([[True, True, False]])

    def ctx(at):
        return LossContext(outputs={"heatmap": torch.zeros(1, 1, 3, 4), "x": per, "at_index": at}, batch={},
                           options=LossOptions(), targets={}, index=index, mask=mask)

    assert torch.equal(ctx(index.clone()).read("x"), per)
    with pytest.raises(MonocdError, match=r"^outputs\['x'\] is computed at other pixels \(at_index\) than the "
                       r"loss's objects$"):
        ctx(torch.tensor([[5, 7, 1]])).read("x")

def boxless_scene(dtype=torch.float32):
    heat = torch.full((1, 1, 15, 25), -9.0)
    heat[0, 0, 3, 5], heat[0, 0, 8, 12] = 2.0, 1.0
    camera = dict(P2=torch.tensor([[[60.0, 0.0, 50.0, 2.0], [0.0, 60.0, 30.0, 0.5], [0.0, 0.0, 1.0, 0.01]]], dtype=dtype),
                  pad=torch.zeros(1, 2, dtype=dtype), image_size=torch.tensor([[100, 60]], dtype=dtype))
    return {"heatmap": heat}, camera


def test_decode_without_a_plane_gives_a_nan_float32_y_glo_also_under_a_float64_default_dtype():
    outputs, camera = boxless_scene()
    old = torch.get_default_dtype()
    try:
        for default in (torch.float32, torch.float64):
            torch.set_default_dtype(default)
            det = Boxless.decode(outputs, **camera, options=DecodeOptions(max_detections=2, y_source="horizon"))
            assert det["y_glo"].shape == (1, 2) and det["y_glo"].dtype == torch.float32
            assert torch.isnan(det["y_glo"]).all()
    finally:
        torch.set_default_dtype(old)


def test_decode_projected_2d_boxes_stay_float32_for_float64_camera_inputs():
    """The clip limits (W - 1, H - 1) = (99, 59) come from ``image_size`` of any dtype; the box stays float32
    with the same values as for float32 inputs (the left / bottom cut included)."""
    outputs, camera = boxless_scene()
    options = DecodeOptions(max_detections=2, score_threshold=0.0, y_source="fixed")
    expect = Boxless.decode(outputs, **camera, options=options)["box2d"]
    outputs, camera = boxless_scene(torch.float64)
    got = Boxless.decode(outputs, **camera, options=options)["box2d"]
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expect)
    assert got[0, 0, 0].item() == 0.0 and got[0, 0, 3].item() == 59.0


def test_forward_at_of_a_host_without_sparse_heads_refuses_with_the_config_switch_to_turn_off():
    with pytest.raises(MonocdError) as err:
        Toy().forward_at(torch.zeros(1, 8, 4, 6), torch.zeros(1, 2, dtype=torch.int64))
    assert str(err.value) == ("the toy host has no per-object training heads (forward_at): set "
                              "solver.sparse_heads: false")


def test_default_box_segments_are_the_projected_3d_box_centre_row_twice_per_camera():
    # two cameras [2, 3, 4] broadcast over three boxes each: leading shape [2, 3]
    P2 = torch.tensor([[[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 180.0, -0.3], [0.0, 0.0, 1.0, 0.005]],
                       [[720.0, 0.0, 610.0, 0.0], [0.0, 710.0, 170.0, 2.0], [0.0, 0.0, 1.0, 0.02]]],
                      dtype=torch.float64)
    location = torch.tensor([[[1.0, 1.6, 10.0], [-3.0, 1.2, 20.0], [4.0, 2.0, 35.0]],
                             [[0.5, 1.7, 8.0], [2.0, 1.0, 15.0], [-6.0, 1.5, 40.0]]], dtype=torch.float64)
    dims = torch.tensor([[[1.5, 1.6, 3.9], [2.0, 1.8, 4.5], [1.2, 0.6, 0.8]],
                         [[1.6, 1.7, 4.2], [3.0, 2.5, 10.0], [1.8, 0.7, 1.0]]], dtype=torch.float64)
    ry = torch.full((2, 3), 0.7, dtype=torch.float64)
    seg = Toy.box_segments(location, dims, ry, Calibration(P2[:, None]))
    assert seg.shape == (2, 3, 1, 2)
    # the centre: (x, y - h/2, z); its row v = (fy * yc + cy * z + P[1, 3]) / (z + P[2, 3])
    expected = [[(700 * (1.6 - 0.75) + 180 * 10 - 0.3) / 10.005, (700 * (1.2 - 1.0) + 180 * 20 - 0.3) / 20.005,
                 (700 * (2.0 - 0.6) + 180 * 35 - 0.3) / 35.005],
                [(710 * (1.7 - 0.8) + 170 * 8 + 2.0) / 8.02, (710 * (1.0 - 1.5) + 170 * 15 + 2.0) / 15.02,
                 (710 * (1.5 - 0.9) + 170 * 40 + 2.0) / 40.02]]
    for i in range(2):
        for j in range(3):
            assert seg[i, j, 0].tolist() == pytest.approx([expected[i][j]] * 2, rel=1e-12)


@dataclass(frozen=True)
class RecordingOptions:
    width: int = 3


class Recording(Toy):
    Options = RecordingOptions

    @classmethod
    def host_objects(cls, outputs, *, index, classes, pad, P2, image_size, options):
        return dict(outputs=outputs, index=index, classes=classes, pad=pad, P2=P2, image_size=image_size,
                    options=options)


def test_host_objects_kw_passes_the_classes_camera_and_typed_options_through():
    outputs, index, cls_index = {"heatmap": torch.zeros(1, 3, 2, 2)}, torch.tensor([[0, 3]]), torch.tensor([[2, 1]])
    pad, P2, size = torch.tensor([[4.0, 2.0]]), torch.eye(3, 4)[None], torch.tensor([[8.0, 8.0]])
    got = Recording.host_objects_kw(outputs, index=index, pad=pad, cls_index=cls_index, P2=P2, image_size=size,
                                    max_detections=7, width=5)
    assert got["outputs"] is outputs and got["index"] is index and got["classes"] is cls_index
    assert got["pad"] is pad and got["P2"] is P2 and got["image_size"] is size
    assert got["options"] == DecodeOptions(max_detections=7, host_options=RecordingOptions(width=5))
    bare = Recording.host_objects_kw(outputs, index=index, pad=pad)
    assert bare["classes"] is None and bare["P2"] is None and bare["image_size"] is None
    assert bare["options"] == DecodeOptions()
