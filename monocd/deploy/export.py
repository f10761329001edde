"""ONNX export of a detector network with its peak stage in the graph (``monocd export``).

The exported graph is :class:`PeakGraph`: the network (whatever :func:`monocd.engine.build.build_model`
returns: a module whose forward gives a dict of raw maps, ``docs/reference/interfaces.md`` "Network output"), then
the peak extraction of the decoder (:func:`monocd.models.decode.extract_peaks`: sigmoid, 3x3 max-pool
NMS, top-K over the class heatmap, searched only on the real image's cells), then every other raw map
read at the K peaks. With a host whose heads can compute their per-object outputs at given pixels
(``maps_at``: MonoFlex, hence MonoCD), the graph computes only the maps the peak search and the horizon fit
need over the whole image (``dense_maps``: the class heatmap and the horizon) and every other head at the K
peaks alone (``sparse_heads``, the default): the same outputs with about 80 fewer GFLOPs of head stems at
1280x384; ``raw_maps`` or ``sparse_heads=False`` computes every head densely. What is left to do on the host is per-detection arithmetic (the host's decoder read at
those pixels, :func:`monocd.deploy.onnx_runner.decode_onnx_outputs`, or its C++ equivalent described in
``docs/reference/interfaces.md`` "ONNX model") plus the horizon fit over the whole ``horizon_map``. The graph is
generic over hosts: every per-pixel map the network returns is read at the peaks.

Graph inputs: ``image [B, 3, H, W]`` float32, ``pad [B, 2]`` and ``image_size [B, 2]`` int64 (the image's
placement on the canvas: the peak search skips the padding), and, for edge fusion, ``edge_indices
[B, E, 2]`` int64 and ``edge_len [B]`` int64 (as the dataset / predictor compute them for each image;
E = 2 (Wo + Ho)). Edge fusion then is a fixed-size gather + scatter-add at those indices: no
data-dependent shapes.

Two routes for the deformable convolutions of the DCN neck (:data:`ROUTES`):

- ``native``: torchvision's ``deform_conv2d``, which the dynamo exporter (onnxscript >= 0.7.2) maps to the
  standard ONNX ``DeformConv`` (opset >= 19; onnxruntime implements it on CPU from 1.25);
- ``standard``: the ``grid_sample`` formulation of :mod:`monocd.models.dcn`, i.e. ``GridSample`` (opset
  16) + MatMul / Mul / ReduceSum: for runtimes without ``DeformConv`` (OpenVINO, older onnxruntime).

A network without deformable convolutions (``model.neck=plain``) gives the same graph on both routes.
onnx is imported lazily; the IR version is set to the lowest one that the opset needs (onnxruntime
rejects the newest IR in some releases).
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from monocd.data.targets import canvas_layout, edge_indices
from monocd.deploy import DEFAULT_OPSET, MIN_OPSET, ROUTES
from monocd.errors import MonocdError
from monocd.models.dcn import ModulatedDeformConv2d
from monocd.models.peaks import extract_peaks, gather_at, valid_region_mask

#: The deformable-convolution implementation each route traces.
ROUTE_DCN_IMPL: dict[str, str] = {"native": "torchvision", "standard": "grid_sample"}
INPUT_NAMES: tuple[str, ...] = ("image", "edge_indices", "edge_len", "pad", "image_size")
#: The peak stage's outputs, first in the graph: heat [B, K] float32, class [B, K] int64, pixel [B, K] int64.
PEAK_OUTPUTS: tuple[str, ...] = ("scores", "classes", "indices")
#: Raw maps the decoder needs whole (the horizon fit reads every column), exported as ``<key>_map``.
WHOLE_MAPS: tuple[str, ...] = ("horizon",)
MAP_SUFFIX = "_map"
#: Prefix of the keys this exporter writes into the model's ``metadata_props``.
META_PREFIX = "monocd."


class PeakGraph(nn.Module):
    """``network`` followed by the peak stage; returns the tuple named by :attr:`output_names`.

    Outputs, in order: ``scores``, ``classes``, ``indices`` (``[B, K]``, :func:`extract_peaks`); for each
    key of ``peak_keys`` the raw map read at the peaks, ``[B, K, ch]`` float32, named as the key; for each
    key of ``map_keys`` the whole raw map ``[B, ch, Ho, Wo]``, named ``<key>_map``.
    """

    def __init__(self, network: nn.Module, *, max_detections: int, peak_keys: tuple[str, ...],
                 map_keys: tuple[str, ...], takes_edges: bool = True, down_ratio: int = 4,
                 sparse_heads: bool = False) -> None:
        super().__init__()
        if sparse_heads and not supports_sparse_heads(network):
            raise MonocdError("export: sparse heads need a network whose heads have dense_maps / maps_at (MonoFlex)")
        if sparse_heads and not set(map_keys) <= set(network.heads.dense_keys):
            raise MonocdError(f"export: sparse heads compute only {network.heads.dense_keys} whole, not {map_keys}")
        self.sparse_heads = sparse_heads
        self.network = network
        self.max_detections = max_detections
        self.down_ratio = down_ratio
        self.peak_keys = tuple(peak_keys)
        self.map_keys = tuple(map_keys)
        self.takes_edges = takes_edges

    @property
    def output_names(self) -> tuple[str, ...]:
        return PEAK_OUTPUTS + self.peak_keys + tuple(k + MAP_SUFFIX for k in self.map_keys)

    def forward(
        self,
        image: Tensor,  # [B, 3, H, W]
        edge_indices: Tensor,  # [B, E, 2] int64 (x, y) out px
        edge_len: Tensor,  # [B] int64
        pad: Tensor,  # [B, 2] int64 (pad_x, pad_y)
        image_size: Tensor,  # [B, 2] int64 (W, H)
    ) -> tuple[Tensor, ...]:
        if self.sparse_heads:
            features = self.network.features(image)  # [B, 64, Ho, Wo]
            outputs = self.network.heads.dense_maps(features, edge_indices, edge_len)  # heatmap, horizon
        else:
            outputs = self.network(image, edge_indices, edge_len) if self.takes_edges else self.network(image)
        Ho, Wo = outputs["heatmap"].shape[-2:]
        region = valid_region_mask(pad=pad.float(), image_size=image_size, down_ratio=self.down_ratio,
                                   out_size=(Wo, Ho))  # [B, Ho, Wo]
        heat, cls, pix = extract_peaks(outputs["heatmap"], self.max_detections, region)  # [B, K] each
        if self.sparse_heads:
            at = self.network.heads.maps_at(features, pix, edge_indices, edge_len)  # key: [B, K, ch]
            gathered = [at[k].float() for k in self.peak_keys]
        else:
            gathered = [gather_at(outputs[k].float(), pix) for k in self.peak_keys]  # [B, K, ch] each
        return (heat, cls, pix, *gathered, *(outputs[k] for k in self.map_keys))


def supports_sparse_heads(network: nn.Module) -> bool:
    """Whether ``network`` is ``features`` -> a host whose heads compute their per-object outputs at given
    pixels (``Host.supports_sparse_heads``: ``dense_maps`` / ``maps_at``, the MonoFlex host)."""
    from monocd.models.hosts.base import Host

    heads = getattr(network, "heads", None)
    return hasattr(network, "features") and isinstance(heads, Host) and heads.supports_sparse_heads


def set_dcn_impl(network: nn.Module, impl: str) -> int:
    """Switch every deformable convolution of ``network`` to ``impl`` (any host); returns how many."""
    n = 0
    for module in network.modules():
        if isinstance(module, ModulatedDeformConv2d):
            module.impl = impl
            n += 1
    return n


def example_inputs(canvas: tuple[int, int], down_ratio: int, batch: int = 1, seed: int = 0,
                   image_size: tuple[int, int] | None = None) -> dict[str, Tensor]:
    """Inputs of the graph for a ``canvas`` (W, H): a seeded random image and the edge loop of an image
    of ``image_size`` (default: the canvas) centred on it, repeated over the batch."""
    Wc, Hc = canvas
    size = image_size or (Wc, Hc)
    pad, out_size = canvas_layout(size, canvas, down_ratio)
    edges, n = edge_indices(size, pad, down_ratio, out_size)
    g = torch.Generator().manual_seed(seed)
    return {
        "image": torch.randn(batch, 3, Hc, Wc, generator=g),
        "edge_indices": torch.from_numpy(edges)[None].repeat(batch, 1, 1),
        "edge_len": torch.full((batch,), n, dtype=torch.long),
        "pad": torch.tensor([pad], dtype=torch.long).repeat(batch, 1),
        "image_size": torch.tensor([size], dtype=torch.long).repeat(batch, 1),
    }


def _takes_edges(network: nn.Module) -> bool:
    params = inspect.signature(network.forward).parameters
    return "edge_indices" in params and "edge_len" in params


def peak_graph(network: nn.Module, *, canvas: tuple[int, int], down_ratio: int, max_detections: int,
               raw_maps: bool = False, sparse_heads: bool = True) -> PeakGraph:
    """The :class:`PeakGraph` of ``network`` (in eval mode) for this canvas; the output keys are read off
    one forward pass: every map except ``heatmap`` and those of :data:`WHOLE_MAPS` is read at the peaks;
    :data:`WHOLE_MAPS` (with ``raw_maps``: every map, the heatmap included) are exported whole.
    ``sparse_heads`` (when the heads support it and not ``raw_maps``): the per-object heads at the peaks only."""
    network.eval()
    takes_edges = _takes_edges(network)
    x = example_inputs(canvas, down_ratio)
    with torch.no_grad():
        out = network(x["image"], x["edge_indices"], x["edge_len"]) if takes_edges else network(x["image"])
    if not isinstance(out, dict) or "heatmap" not in out:
        raise MonocdError("export: the network must return a dict of raw maps with a 'heatmap' entry")
    Ho, Wo = out["heatmap"].shape[-2:]
    keys = [k for k, v in out.items() if isinstance(v, Tensor) and v.dim() == 4 and tuple(v.shape[-2:]) == (Ho, Wo)]
    peak_keys = tuple(k for k in keys if k != "heatmap" and k not in WHOLE_MAPS)
    map_keys = tuple(keys) if raw_maps else tuple(k for k in keys if k in WHOLE_MAPS)
    sparse = sparse_heads and not raw_maps and supports_sparse_heads(network)
    return PeakGraph(network, max_detections=max_detections, peak_keys=peak_keys, map_keys=map_keys,
                     takes_edges=takes_edges, down_ratio=down_ratio, sparse_heads=sparse).eval()


@dataclass
class ExportResult:
    """What :func:`export_onnx` wrote and how the runtime's outputs compared with torch's."""

    path: Path
    route: str
    opset: int
    ir_version: int
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    ops: tuple[str, ...]
    max_abs_diff: dict[str, float] = field(default_factory=dict)  # float outputs, onnxruntime vs torch
    int_mismatch: dict[str, int] = field(default_factory=dict)  # int outputs: entries that differ
    sparse_heads: bool = False  # the per-object heads computed at the K peaks only


def _min_ir_version(proto) -> int:
    import onnx.helper

    return int(onnx.helper.find_min_ir_version_for(list(proto.opset_import), ignore_unknown=True))


def to_fp16(proto):
    """Weights and activations in float16, graph inputs and outputs left float32. The peak stage (sigmoid,
    clamp, max-pool, top-K; fp16 cannot hold the 1 - 1e-4 clamp), the edge-fusion scatter and the
    deformable sampling stay float32. For GPUs; CPU runtimes mostly have no float16 kernels."""
    from onnxruntime.transformers import float16

    keep = list(float16.DEFAULT_OP_BLOCK_LIST) + [
        "Sigmoid", "Clip", "MaxPool", "Equal", "Where", "TopK", "GatherElements", "ScatterElements",
        "DeformConv", "GridSample", "Div", "Mod"]
    import onnx_ir

    half = float16.convert_float_to_float16(proto, keep_io_types=True, op_block_list=keep)
    del half.graph.value_info[:]  # partly stale after the conversion; optional, the checker re-infers them
    model = onnx_ir.from_proto(half)
    model.graph.sort()  # the converter appends its input casts at the end; the checker wants topological order
    return onnx_ir.to_proto(model)


def export_onnx(
    network: nn.Module,
    path: str | Path,
    *,
    canvas: tuple[int, int],
    down_ratio: int = 4,
    max_detections: int = 50,
    route: str = "native",
    opset: int = DEFAULT_OPSET,
    dynamic: bool = False,
    fp16: bool = False,
    raw_maps: bool = False,
    sparse_heads: bool = True,
    metadata: dict[str, str] | None = None,
    verify: bool = True,
) -> ExportResult:
    """Export ``network`` + peak stage to ``path`` and check it (``onnx.checker``, full check).

    ``network`` is not modified (a copy is traced). ``canvas`` (W, H) fixes the image size of the graph;
    ``dynamic`` makes the batch dimension symbolic (``B``). ``metadata`` is stored in the model's
    ``metadata_props`` beside the exporter's own ``monocd.*`` keys. ``verify`` runs the exported model in
    onnxruntime (CPU) on a seeded random input and records the largest difference from torch (float
    outputs) and the number of differing entries (integer outputs) in the result; the torch reference is
    the network's own dense forward read at the peaks (:class:`PeakGraph` with ``sparse_heads=False``), so
    a sparse-heads graph is checked against the dense computation.
    """
    import onnx

    if route not in ROUTES:
        raise MonocdError(f"export: route must be one of {ROUTES}, got {route!r}")
    if opset < MIN_OPSET[route]:
        raise MonocdError(f"export: the {route} route needs opset >= {MIN_OPSET[route]}, got {opset}")
    Wc, Hc = canvas
    if Wc % 32 or Hc % 32:
        raise MonocdError(f"export: the canvas {Wc}x{Hc} must be a multiple of 32 in both directions")
    net = copy.deepcopy(network).float().eval()
    set_dcn_impl(net, ROUTE_DCN_IMPL[route])
    graph = peak_graph(net, canvas=canvas, down_ratio=down_ratio, max_detections=max_detections,
                       raw_maps=raw_maps, sparse_heads=sparse_heads)
    x = example_inputs(canvas, down_ratio, batch=2 if dynamic else 1)
    dynamic_shapes = None
    if dynamic:
        batch = torch.export.Dim("B", min=1, max=1024)
        dynamic_shapes = {name: {0: batch} for name in INPUT_NAMES}
    log = io.StringIO()
    try:
        with contextlib.redirect_stdout(log), torch.no_grad():
            program = torch.onnx.export(
                graph, tuple(x.values()), dynamo=True, opset_version=opset, input_names=list(INPUT_NAMES),
                output_names=list(graph.output_names), dynamic_shapes=dynamic_shapes, external_data=False,
                verbose=False,
            )
    except Exception as err:  # the exporter raises many types; the message is what the user needs
        raise MonocdError(f"export ({route} route, opset {opset}) failed: {type(err).__name__}: {err}\n"
                          f"{log.getvalue()[-2000:]}") from err
    proto = program.model_proto
    if fp16:
        proto = to_fp16(proto)
    proto.ir_version = _min_ir_version(proto)
    meta = {
        "route": route, "opset": str(opset), "canvas": json.dumps([Wc, Hc]), "down_ratio": str(down_ratio),
        "max_detections": str(max_detections), "dynamic_batch": json.dumps(dynamic), "fp16": json.dumps(fp16),
        "peak_keys": json.dumps(graph.peak_keys), "map_keys": json.dumps(graph.map_keys),
        "sparse_heads": json.dumps(graph.sparse_heads),
    }
    meta = {META_PREFIX + k: v for k, v in meta.items()}
    meta.update(metadata or {})
    del proto.metadata_props[:]
    for key, value in meta.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto, full_check=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))
    result = ExportResult(
        path=path, route=route, opset=opset, ir_version=proto.ir_version,
        inputs=tuple(i.name for i in proto.graph.input), outputs=tuple(o.name for o in proto.graph.output),
        ops=tuple(sorted({n.op_type for n in proto.graph.node})),
    )
    result.sparse_heads = graph.sparse_heads
    if verify:
        dense = PeakGraph(graph.network, max_detections=max_detections, peak_keys=graph.peak_keys,
                          map_keys=graph.map_keys, takes_edges=graph.takes_edges, down_ratio=down_ratio).eval()
        _verify(dense, path, x, result)
    return result


def _verify(graph: PeakGraph, path: Path, x: dict[str, Tensor], result: ExportResult) -> None:
    from monocd.deploy.onnx_runner import OnnxNetwork

    runner = OnnxNetwork(path, providers=["CPUExecutionProvider"])
    got = runner.run_numpy({k: v.numpy() for k, v in x.items()})
    with torch.no_grad():
        ref = dict(zip(graph.output_names, graph(*x.values())))
    for name, r in ref.items():
        r = r.numpy()
        g = got[name]
        if np.issubdtype(r.dtype, np.integer):
            result.int_mismatch[name] = int((r != g).sum())
        else:
            result.max_abs_diff[name] = float(np.abs(r.astype(np.float64) - g.astype(np.float64)).max())
