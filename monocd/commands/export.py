"""``monocd export --ckpt CKPT [--config YAML] --out model.onnx [--route native|standard] [--opset N]
[--dynamic] [--fp16]``: the network with its peak stage as an ONNX model (:mod:`monocd.deploy.export`).

The model's inputs, outputs and the post-processing that turns them into boxes are documented in
``docs/reference/interfaces.md`` ("ONNX model"); the run configuration travels in the model's metadata, so
``monocd predict --onnx model.onnx`` needs nothing else.
"""

from __future__ import annotations

import argparse
import json

from monocd.errors import MonocdError


def register(sub) -> None:
    from monocd.deploy import DEFAULT_OPSET, ROUTES

    p = sub.add_parser(
        "export", help="export the network (with its peak stage) to ONNX",
        description="Export a checkpoint's network, followed by the peak extraction (sigmoid, 3x3 max-pool, "
                    "top-K) and the regression channels read at the peaks, as one ONNX model on the config's "
                    "canvas. Needs the deploy extra: pip install -e '.[deploy]'.")
    p.add_argument("--ckpt", required=True, help="checkpoint (monocd train, or a state dict with --config)")
    p.add_argument("--config", default=None,
                   help="YAML config of the network (default: the one stored in the checkpoint)")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--route", choices=ROUTES, default="native",
                   help="deformable convs as ONNX DeformConv (native, opset >= 19) or as GridSample + "
                        "standard ops (standard: runtimes without DeformConv)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (default {DEFAULT_OPSET})")
    p.add_argument("--dynamic", action="store_true", help="symbolic batch dimension (default: batch 1)")
    p.add_argument("--fp16", action="store_true",
                   help="float16 weights and activations (inputs/outputs stay float32; for GPU runtimes)")
    p.add_argument("--max-detections", type=int, default=None,
                   help="K peaks per image (default: the config's decode.max_detections)")
    p.add_argument("--raw-maps", action="store_true",
                   help="also output every raw map whole (<key>_map; computes every head densely)")
    p.add_argument("--dense-heads", action="store_true",
                   help="compute every head over the whole map (default for MonoFlex / MonoCD: the per-object "
                        "heads at the K peaks only, the same outputs with fewer FLOPs)")
    p.add_argument("--no-verify", action="store_true",
                   help="skip running the model in onnxruntime against torch after the export")
    p.set_defaults(func=run)


def load_network(ckpt_path: str, config: str | None):
    """``(cfg, network)``: the config (``config`` file, else the checkpoint's) and its network with the
    checkpoint's weights."""
    from monocd.engine import build
    from monocd.engine.checkpoint import load_checkpoint, model_state_from
    from monocd.engine.config import config_from_dict, load_config
    from monocd.engine.predictor import build_without_pretrained

    ckpt = load_checkpoint(ckpt_path)
    if config is not None:
        cfg = load_config(config)
    elif isinstance(ckpt.get("config"), dict):
        cfg = config_from_dict(ckpt["config"], ckpt_path)
    else:
        raise MonocdError(f"{ckpt_path}: the checkpoint has no config: pass --config YAML")
    network = build.build_model(build_without_pretrained(cfg))
    try:
        network.load_state_dict(model_state_from(ckpt, ckpt_path))
    except RuntimeError as err:
        raise MonocdError(f"{ckpt_path}: the weights do not fit the configured network: {err}") from None
    return cfg, network


def run(args: argparse.Namespace) -> int:
    """``--out`` is checked before the checkpoint is read, then locked (``.<name>.lock`` beside it) with a free
    disk check sized by the network's weights; a failed export removes the ``.onnx`` it started."""
    from monocd.deploy.export import export_onnx
    from monocd.engine.config import config_to_dict
    from monocd.engine.rundir import RunFolder, check_output, weight_bytes

    check_output(args.out, flag="--out", kind="file")
    cfg, network = load_network(args.ckpt, args.config)
    k = args.max_detections if args.max_detections is not None else cfg.decode.max_detections
    if k < 1:
        raise MonocdError(f"--max-detections must be >= 1, got {k}")
    size = weight_bytes(network) // (2 if args.fp16 else 1)  # the weights dominate an ONNX file
    with RunFolder(args.out, job="export", kind="file", need_bytes=size, what="the ONNX model's weights"):
        result = export_onnx(
            network, args.out, canvas=tuple(cfg.data.canvas), down_ratio=cfg.data.down_ratio, max_detections=k,
            route=args.route, opset=args.opset, dynamic=args.dynamic, fp16=args.fp16, raw_maps=args.raw_maps,
            sparse_heads=not args.dense_heads,
            metadata={"monocd.config": json.dumps(config_to_dict(cfg)), "monocd.checkpoint": str(args.ckpt)},
            verify=not args.no_verify,
        )
    print(f"wrote {result.path}: route {result.route}, opset {result.opset}, IR {result.ir_version}, "
          f"canvas {cfg.data.canvas[0]}x{cfg.data.canvas[1]}, K = {k}")
    print(f"  inputs:  {', '.join(result.inputs)}")
    print(f"  outputs: {', '.join(result.outputs)}")
    print(f"  ops:     {', '.join(result.ops)}")
    print(f"  heads:   {'per-object heads at the K peaks only' if result.sparse_heads else 'every head dense'}")
    if result.max_abs_diff:
        worst = max(result.max_abs_diff, key=result.max_abs_diff.get)
        print(f"  onnxruntime vs torch on a random input: largest difference {result.max_abs_diff[worst]:.2e} "
              f"({worst}); integer outputs differing: {sum(result.int_mismatch.values())}")
    return 0
