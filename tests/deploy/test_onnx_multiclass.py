"""Three-class ONNX round trips (monocd.deploy.export, monocd.deploy.onnx_runner) for every host.

Every other export test uses one class, where the heatmap's class offset ``cls * Ho * Wo`` in
:func:`dense_outputs` is always 0: a graph whose Pedestrian and Cyclist peaks were scattered into the Car
channel decoded exactly as before. Here the networks have three classes and peaks of every class among
their detections, and the decoded detections of the exported graph equal the torch path's field by
field. Tiny networks (``test_resnet`` backbone, plain neck, head width 8, 128 x 64 canvas) keep it fast.
"""

from __future__ import annotations

import pytest
import torch

from monocd.deploy.export import export_onnx
from monocd.deploy.onnx_runner import OnnxNetwork, decode_onnx_outputs, dense_outputs
from monocd.engine import build
from monocd.engine.config import load_config
from monocd.models.hosts import HOSTS
from monocd.models.peaks import extract_peaks, valid_region_mask
from tests.deploy.test_export import CANVAS, TINY, conditioned_network, frame_inputs, net_inputs

CLASSES = ("Car", "Pedestrian", "Cyclist")
K = 12
OVERRIDES = ("model.backbone=test_resnet", "model.head_conv=8", "model.neck=plain",
             f"data.canvas=[{CANVAS[0]},{CANVAS[1]}]", "data.classes=[Car,Pedestrian,Cyclist]",
             f"decode.max_detections={K}", "decode.score_threshold=0.3", "decode.uncertainty_as_confidence=false")
#: the logit of each class's strongest peak on the test frame, forced through the heatmap bias: Cyclist
#: highest, then Car, then Pedestrian, 0.1 apart: every other peak lies below its own class maximum, so the
#: three are among the first of the top-K (not in class order)
PEAK_LOGITS = (2.0, 1.9, 2.1)


def test_dense_outputs_puts_each_peak_in_its_class_channel():
    """``dense_outputs`` by hand on a 2 x 3 map: a peak (class c, pixel p) sets heatmap[c].flat[p] to the
    logit of its score, every other entry is -30; per-peak values go to their pixel in every class."""
    Ho, Wo = 2, 3
    outputs = {"indices": torch.tensor([[4, 1, 4]]), "classes": torch.tensor([[0, 2, 1]]),
               "scores": torch.tensor([[0.9, 0.6, 0.3]]),
               "offset_3d": torch.tensor([[[1.0, 2.0], [3.0, 4.0], [1.0, 2.0]]])}
    maps = dense_outputs(outputs, peak_keys=("offset_3d",), map_size=(Ho, Wo), num_classes=3)
    heat = maps["heatmap"]
    assert heat.shape == (1, 3, Ho, Wo)
    expect = torch.full((3, Ho * Wo), -30.0)
    expect[0, 4] = torch.logit(torch.tensor(0.9, dtype=torch.float64)).float()
    expect[2, 1] = torch.logit(torch.tensor(0.6, dtype=torch.float64)).float()
    expect[1, 4] = torch.logit(torch.tensor(0.3, dtype=torch.float64)).float()
    torch.testing.assert_close(heat[0].reshape(3, -1), expect, rtol=0, atol=1e-6)
    off = maps["offset_3d"][0].reshape(2, -1)
    assert off[:, 4].tolist() == [1.0, 2.0] and off[:, 1].tolist() == [3.0, 4.0]
    assert off[:, [0, 2, 3, 5]].abs().sum() == 0


@pytest.fixture(scope="module", params=sorted(HOSTS))
def three_class_export(request, tmp_path_factory):
    host = request.param
    cfg = load_config(TINY, [*OVERRIDES, f"model.host={host}"])
    model = conditioned_network(cfg)
    x = frame_inputs()
    with torch.no_grad():
        logits = model(*net_inputs(x))["heatmap"][0]  # [3, Ho, Wo]
        Ho, Wo = logits.shape[-2:]
        region = valid_region_mask(pad=x["pad"].float(), image_size=x["image_size"], down_ratio=4,
                                   out_size=(Wo, Ho))[0]
        best = logits.masked_fill(~region, -1e9).flatten(1).max(1).values  # [3]
        model.heads.heatmap_conv.bias.add_(torch.tensor(PEAK_LOGITS) - best)
    path = tmp_path_factory.mktemp("onnx3") / f"{host}.onnx"
    export_onnx(model, path, canvas=CANVAS, max_detections=K, verify=False)
    return host, cfg, model, OnnxNetwork(path, providers=["CPUExecutionProvider"])


def test_three_class_export_decodes_every_class_like_torch(three_class_export):
    """For each host: the graph's peaks are the torch heatmap's top-K over all three classes, every class
    has valid detections, and decoding the graph's outputs gives the torch path's detections (classes,
    scores, boxes, everything) exactly or to float32 rounding."""
    host, cfg, model, net = three_class_export
    x = frame_inputs()
    got = net(*x.values())
    with torch.no_grad():
        ref = model(*net_inputs(x))
    assert ref["heatmap"].shape[1] == 3
    Ho, Wo = ref["heatmap"].shape[-2:]
    region = valid_region_mask(pad=x["pad"].float(), image_size=x["image_size"], down_ratio=4, out_size=(Wo, Ho))
    heat, cls, pix = extract_peaks(ref["heatmap"], K, region)
    assert torch.equal(got["classes"], cls) and torch.equal(got["indices"], pix)
    options = build.decode_options(cfg)
    cam = {"P2": torch.tensor([[[60.0, 0, 64, 0], [0, 60.0, 30, 0], [0, 0, 1, 0]]]),
           "pad": x["pad"], "image_size": x["image_size"]}
    decode = build.host_decode(cfg)
    det_t = decode(ref, **cam, options=options)
    det_o = decode_onnx_outputs(got, decode_fn=decode, peak_keys=net.peak_keys, map_size=net.map_size,
                                options=options, **cam)
    valid = det_t["valid"][0]
    assert set(det_t["cls"][0][valid].tolist()) == {0, 1, 2}, host  # peaks of every class are detected
    # each class's strongest peak, as the torch heatmap has it
    for c in range(3):
        best = ref["heatmap"][0, c].flatten().masked_fill(~region[0].flatten(), -1e9).argmax()
        at = (det_o["cls"][0] == c) & (pix[0] == best)
        assert at.any() and det_o["valid"][0][at].all(), (host, c)
    for key, value in det_t.items():
        if value.dtype in (torch.bool, torch.int64):
            assert torch.equal(det_o[key], value), (host, key)
        else:
            torch.testing.assert_close(det_o[key], value, rtol=1e-4, atol=1e-4, equal_nan=True, msg=f"{host} {key}")


def test_dense_outputs_of_a_batch_keeps_shapes_and_passes_whole_maps():
    """Two images: each image's peaks land in its own maps ``[B, ch, Ho, Wo]`` (kills ``dense_outputs`` 39,
    an expand over a batch of 1, and 51 / 52, reshapes without Ho or Wo); a whole map ``<key>_map`` is
    passed through as ``<key>`` (90, 91)."""
    Ho, Wo = 2, 3
    horizon = torch.arange(2 * Ho * Wo, dtype=torch.float32).reshape(2, 1, Ho, Wo)
    outputs = {"indices": torch.tensor([[4, 1], [0, 5]]), "classes": torch.tensor([[0, 2], [1, 1]]),
               "scores": torch.tensor([[0.9, 0.6], [0.5, 0.4]]),
               "offset_3d": torch.tensor([[[1.0, 2.0], [3.0, 4.0]], [[5.0, 6.0], [7.0, 8.0]]]),
               "horizon_map": horizon}
    maps = dense_outputs(outputs, peak_keys=("offset_3d",), map_size=(Ho, Wo), num_classes=3)
    assert maps["offset_3d"].shape == (2, 2, Ho, Wo) and maps["heatmap"].shape == (2, 3, Ho, Wo)
    off = maps["offset_3d"].reshape(2, 2, -1)
    assert off[0, :, 4].tolist() == [1.0, 2.0] and off[0, :, 1].tolist() == [3.0, 4.0]
    assert off[1, :, 0].tolist() == [5.0, 6.0] and off[1, :, 5].tolist() == [7.0, 8.0]
    assert off[0, :, [0, 2, 3, 5]].abs().sum() == 0 and off[1, :, [1, 2, 3, 4]].abs().sum() == 0
    heat = maps["heatmap"].reshape(2, 3, -1)
    assert float(heat[1, 1, 0]) == pytest.approx(0.0, abs=1e-6) and (heat[1, 0] == -30).all()
    assert maps["horizon"] is horizon and set(maps) == {"offset_3d", "heatmap", "horizon"}
