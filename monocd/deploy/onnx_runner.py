"""An exported model (:mod:`monocd.deploy.export`) in onnxruntime, followed by the torch decoder.

:class:`OnnxNetwork` runs the graph (CPU, or CUDA when onnxruntime has that provider) and returns its named
outputs; :func:`decode_onnx_outputs` turns them into the decoder's detections with
:func:`monocd.models.decode.decode_at_peaks`, the same code that finishes :func:`~monocd.models.decode.decode`
on the torch path, so both give the same boxes. :class:`OnnxPredictor` is the :class:`~monocd.engine.predictor.Predictor`
(same pre-processing, same KITTI objects) with the network swapped for the ONNX model; the run
configuration comes from the model's metadata (``monocd export`` stores it there).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from monocd.engine.predictor import Predictor
from monocd.errors import MonocdError

#: onnxruntime graph optimisation levels by name (``ort.GraphOptimizationLevel``).
OPTIMIZATION_LEVELS: tuple[str, ...] = ("disable", "basic", "extended", "all")
CONFIG_KEY = "monocd.config"


def import_onnxruntime():
    try:
        import onnxruntime
    except ImportError as err:
        raise MonocdError("onnxruntime is not installed: pip install -e '.[deploy]' (or onnxruntime>=1.25)") from err
    return onnxruntime


def default_providers(device: str | None = None) -> list[str]:
    """``device`` None: CUDA when onnxruntime has it, then CPU; ``cpu``: CPU only; ``cuda``: CUDA (must exist)."""
    available = import_onnxruntime().get_available_providers()
    if device is None:
        return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device.startswith("cuda"):
        if "CUDAExecutionProvider" not in available:
            raise MonocdError(f"--device {device}: this onnxruntime has no CUDAExecutionProvider "
                              f"(available: {', '.join(available)}; install onnxruntime-gpu)")
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    raise MonocdError(f"--device must be cpu or cuda for an ONNX model, got {device!r}")


class OnnxNetwork:
    """``OnnxNetwork(path)(image, edge_indices, edge_len) -> {output name: tensor}`` on onnxruntime.

    ``threads`` sets onnxruntime's intra-op threads (inter-op 1); ``optimization`` one of
    :data:`OPTIMIZATION_LEVELS` (default ``all``).
    """

    def __init__(self, path: str | Path, *, providers: list[str] | None = None, threads: int | None = None,
                 optimization: str = "all") -> None:
        ort = import_onnxruntime()
        path = Path(path)
        if not path.is_file():
            raise MonocdError(f"ONNX model not found: {path}")
        if optimization not in OPTIMIZATION_LEVELS:
            raise MonocdError(f"optimization must be one of {OPTIMIZATION_LEVELS}, got {optimization!r}")
        opts = ort.SessionOptions()
        opts.graph_optimization_level = {
            "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[optimization]
        if threads:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=providers or default_providers())
        except Exception as err:  # onnxruntime raises its own exception types
            raise MonocdError(f"{path}: onnxruntime cannot load the model ({type(err).__name__}: {err})") from None
        self.path = path
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        if "monocd.peak_keys" not in self.metadata:
            raise MonocdError(f"{path}: not a model written by `monocd export` (no monocd.* metadata)")
        self.peak_keys: tuple[str, ...] = tuple(json.loads(self.metadata["monocd.peak_keys"]))
        self.canvas: tuple[int, int] = tuple(json.loads(self.metadata["monocd.canvas"]))  # (W, H)
        self.down_ratio = int(self.metadata["monocd.down_ratio"])
        self.input_names = tuple(i.name for i in self.session.get_inputs())
        self.output_names = tuple(o.name for o in self.session.get_outputs())

    @property
    def map_size(self) -> tuple[int, int]:
        """``(Ho, Wo)`` of the network's output maps."""
        return self.canvas[1] // self.down_ratio, self.canvas[0] // self.down_ratio

    def run_numpy(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run on numpy inputs (only those the graph has are fed); returns every output by name."""
        missing = [n for n in self.input_names if n not in feeds]
        if missing:
            raise MonocdError(f"{self.path}: missing inputs {missing}")
        results = self.session.run(None, {n: feeds[n] for n in self.input_names})
        return dict(zip(self.output_names, results))

    def __call__(self, image: Tensor, edge_indices: Tensor, edge_len: Tensor) -> dict[str, Tensor]:
        feeds = {"image": image.detach().cpu().float().numpy(),
                 "edge_indices": edge_indices.detach().cpu().long().numpy(),
                 "edge_len": edge_len.detach().cpu().long().numpy()}
        return {k: torch.from_numpy(v) for k, v in self.run_numpy(feeds).items()}

    def config(self):
        """The run configuration stored by ``monocd export`` (:class:`~monocd.engine.config.Config`)."""
        from monocd.engine.config import config_from_dict

        if CONFIG_KEY not in self.metadata:
            raise MonocdError(f"{self.path}: the model carries no run configuration ({CONFIG_KEY} metadata)")
        return config_from_dict(json.loads(self.metadata[CONFIG_KEY]), str(self.path))


def decode_onnx_outputs(outputs: dict[str, Tensor], *, peak_keys: tuple[str, ...], map_size: tuple[int, int],
                        **decode_kwargs) -> dict[str, Tensor]:
    """Detections from the outputs of an exported graph: :func:`~monocd.models.decode.decode_at_peaks` on
    ``scores`` / ``classes`` / ``indices``, the per-peak channels ``peak_keys`` and ``horizon_map``.
    ``decode_kwargs`` as for :func:`~monocd.models.decode.decode` (``max_detections`` is the graph's K and
    is ignored here)."""
    from monocd.models.decode import decode_at_peaks

    decode_kwargs.pop("max_detections", None)
    device = decode_kwargs["dim_mean"].device
    values = {k: outputs[k].to(device) for k in peak_keys}
    horizon = outputs.get("horizon_map")
    return decode_at_peaks(values, heat=outputs["scores"].to(device), cls=outputs["classes"].to(device),
                           pix=outputs["indices"].to(device), map_size=map_size,
                           horizon=None if horizon is None else horizon.to(device), **decode_kwargs)


class OnnxPredictor(Predictor):
    """:class:`~monocd.engine.predictor.Predictor` whose network is an :class:`OnnxNetwork` (the decode runs
    in torch on the CPU); the configuration is the one stored in the model."""

    def __init__(self, network: OnnxNetwork, camera_height: float | None = None) -> None:
        cfg = network.config()
        if tuple(cfg.data.canvas) != network.canvas:
            raise MonocdError(f"{network.path}: exported for a {network.canvas} canvas, its config says "
                              f"{tuple(cfg.data.canvas)}")
        super().__init__(cfg, torch.nn.Identity(), "cpu", camera_height)
        self.model = network

    def detect(self, image: Tensor, edge_indices: Tensor, edge_len: Tensor, **camera: Tensor) -> dict[str, Tensor]:
        outputs = self.model(image, edge_indices, edge_len)
        return decode_onnx_outputs(outputs, peak_keys=self.model.peak_keys, map_size=self.model.map_size,
                                   **camera, **self.kwargs)


def onnx_predictor(path: str | Path, device: str | None = None, camera_height: float | None = None,
                   threads: int | None = None):
    """A predictor (``pred = p(image_rgb, P2)``) for an exported model; ``device`` as :func:`default_providers`."""
    network = OnnxNetwork(path, providers=default_providers(device), threads=threads)
    return OnnxPredictor(network, camera_height)
