"""The GPU check: one command that times and checks the network on one GPU in under 8 minutes (DESIGN §7).

    python benchmarks/gpu_check.py [--device cuda] [--budget-s 420] [--json gpu_check.json]
    python benchmarks/gpu_check.py --tiny          # CPU, tiny sizes, seconds (what CI runs); auto without CUDA

Sections, in this order (each in its own try/except: an error is recorded in the JSON, the run goes on):

- ``latency``: the ``configs/monocd_kitti.yaml`` network (DLA-34, DCN neck, head width 256; random weights,
  offset convs given small random weights so the sampling is not the identity) on 1x3x384x1280 and
  8x3x384x1280 inputs, eval mode, fp32 / bf16 / fp16 autocast (and fp16 channels_last at batch 1);
  CUDA events around every iteration after a warm-up; median and p90 ms per batch, ms per frame,
  frames/s, and the largest difference of every output map against fp32 (relative to the map's scale).
- ``dcn``: the ``gather`` deformable convolution (``monocd/models/dcn.py``) against torchvision's
  ``deform_conv2d`` on the device at a neck-sized layer: outputs and the gradients of x, offsets, mask,
  weight and bias, TF32 off. Offsets are an integer plus a fraction in [0.05, 0.95], so no sampling
  position sits where bilinear interpolation's derivative jumps. Tolerances: output 1e-4, gradients 1e-3,
  each relative to the reference tensor's largest magnitude. Also forward + backward time of both.
- ``train``: a few training steps of the full model at 384x1280 (batch 8 of synthetic KITTI-like frames,
  the real losses, AdamW; fp32, bf16 and fp16 autocast with a GradScaler): median step time and
  images/s (the same batch on the device every step: compute, not data loading), peak memory, losses.
- ``onnxruntime``: when ``onnxruntime`` with the CUDA provider imports (``pip install onnxruntime-gpu``),
  the network exported by ``torch.onnx.export`` (dynamo, opset 19: native DeformConv) run there at batch
  1 (inputs copied from the host each call); otherwise a note says why it was skipped.
- ``compile`` (last: the least predictable in time): ``torch.compile`` (inductor; ``eager`` in tiny mode)
  of the eval network, fp16 autocast, batch 1 and 8, and ``mode='reduce-overhead'`` (CUDA graphs) at
  batch 1: compile time, latency, difference.

``--tiny`` (automatic without CUDA) runs every section on a CPU in seconds: ``configs/tiny_cpu.yaml``'s network
(resnet18, plain neck, head width 16) on a 128x64 canvas, 1 iteration per row, a small DCN layer,
``torch.compile`` with the ``eager`` backend, no fp16 training (emulated on CPUs). CI runs it, so the script
cannot rot; its figures mean nothing.

A time budget (``--budget-s``, default 360 s) is checked before every row: what does not fit is recorded
as skipped. A watchdog ends the process at ``--hard-limit-s`` (default budget + 60 s = 7 min) with the rows
so far, should one row overrun. Progress lines go to stderr; the JSON object (with ``benchmarks/machine.py``'s machine
description) to stdout, and to ``--json FILE`` after every row, so a run cut short still leaves its rows.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a bare checkout runs without an install
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine import machine_info  # noqa: E402  (benchmarks/machine.py)

DTYPES: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
GOAL_FP16_B1_MS = 5.0  # per 384x1280 frame (the paper: 36 ms on an RTX 2080Ti)

#: Sizes of the full run (one GPU) and of the tiny CPU run (CI).
SETTINGS = {
    "full": {"config": "configs/monocd_kitti.yaml", "overrides": [], "canvas": (1280, 384), "batches": (1, 8),
             "warmup": 10, "iters": 50, "train_batch": 8, "train_warmup": 2, "train_steps": 5,
             "image_size": (1242, 375), "dcn": (2, 64, 96, 320), "dcn_iters": 10, "compile_backend": "inductor",
             "compile_batches": (1, 8)},
    # the same code paths on a CPU in seconds: configs/tiny_cpu.yaml's network (resnet18, plain neck, head
    # width 16; the deformable conv is checked in its own section), a 128x64 canvas
    "tiny": {"config": "configs/tiny_cpu.yaml", "overrides": [], "canvas": (128, 64), "batches": (1, 2),
             "warmup": 1, "iters": 1, "train_batch": 2, "train_warmup": 0, "train_steps": 1,
             "image_size": (124, 60), "dcn": (1, 8, 12, 16), "dcn_iters": 2, "compile_backend": "eager",
             "compile_batches": (1,)},
}
DCN_TOL = {"output": 1e-4, "grad": 1e-3}


class Run:
    """Clock, budget, progress lines and the result object (written to ``--json`` after every row)."""

    def __init__(self, budget_s: float, json_path: str | None, result: dict) -> None:
        self.t0 = time.perf_counter()
        self.budget_s = budget_s
        self.json_path = json_path
        self.result = result

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return self.budget_s - self.elapsed()

    def log(self, text: str) -> None:
        print(f"[gpu_check {self.elapsed():6.1f} s] {text}", file=sys.stderr, flush=True)

    def save(self) -> None:
        self.result["elapsed_s"] = round(self.elapsed(), 2)
        if self.json_path:
            Path(self.json_path).write_text(json.dumps(self.result, indent=1))

    def row(self, section: dict, key: str, fn: Callable[[], dict], need_s: float = 0.0) -> dict:
        """``section[key] = fn()``, or the error it raised, or a skip note when the budget has < ``need_s`` left."""
        if self.left() < need_s:
            section[key] = {"skipped": f"time budget: {self.left():.0f} s left of {self.budget_s:.0f} s"}
            self.log(f"{key}: skipped (time budget)")
        else:
            try:
                section[key] = fn()
                self.log(f"{key}: {short(section[key]) or 'done'}")
            except Exception as err:  # noqa: BLE001 - recorded, the other rows still run
                section[key] = {"error": f"{type(err).__name__}: {str(err)[:400]}",
                                "where": traceback.format_exc(limit=-2)[-600:]}
                self.result.setdefault("errors", []).append(f"{key}: {type(err).__name__}: {str(err)[:200]}")
                self.log(f"{key}: ERROR {type(err).__name__}: {str(err)[:200]}")
        self.save()
        return section[key]


def short(row: dict) -> str:
    keys = ("ms_per_frame", "median_ms", "images_per_s", "passed", "compile_s", "skipped", "note")
    return ", ".join(f"{k} {row[k]:.3g}" if isinstance(row[k], float) else f"{k} {row[k]}" for k in keys if k in row)


# ---------------------------------------------------------------------------------------------------------
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], object], device: torch.device, warmup: int, iters: int) -> list[float]:
    """Milliseconds of each of ``iters`` calls after ``warmup`` calls: CUDA events on a GPU, else wall time."""
    for _ in range(warmup):
        fn()
    sync(device)
    if device.type == "cuda":
        events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(iters)]
        for start, end in events:
            start.record()
            fn()
            end.record()
        torch.cuda.synchronize(device)
        return [start.elapsed_time(end) for start, end in events]
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return times


def summary(times: list[float], batch: int) -> dict:
    med = statistics.median(times)
    p90 = sorted(times)[min(len(times) - 1, math.ceil(0.9 * len(times)) - 1)]
    return {"batch": batch, "iters": len(times), "median_ms": med, "p90_ms": p90, "min_ms": min(times),
            "ms_per_frame": med / batch, "frames_per_s": 1e3 * batch / med}


def autocast(device: torch.device, name: str):
    dtype = DTYPES[name]
    return nullcontext() if dtype is None else torch.autocast(device_type=device.type, dtype=dtype)


def map_differences(ref: dict[str, torch.Tensor], out: dict[str, torch.Tensor]) -> dict[str, float]:
    """Per output map: largest absolute difference divided by max(1, the reference map's largest magnitude)."""
    return {k: float((out[k].float() - ref[k].float()).abs().max() / max(1.0, float(ref[k].float().abs().max())))
            for k in ref}


def run_config(settings: dict, *extra: str):
    from monocd.engine.config import load_config

    W, H = settings["canvas"]
    return load_config(ROOT / settings["config"], ["model.pretrained=false", f"data.canvas=[{W},{H}]",
                                                   *settings["overrides"], *extra])


def network(settings: dict, device: torch.device) -> torch.nn.Module:
    """The network of the settings' config (random weights; small random offset convs)."""
    from monocd.engine import build

    cfg = run_config(settings)
    torch.manual_seed(0)
    model = build.build_model(cfg)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "offset_mask" in name:
                p.normal_(std=0.01)
    return model.to(device)


def net_inputs(settings: dict, batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(image [B, 3, H, W], edge_indices [B, E, 2], edge_len [B])`` of a KITTI-sized image on the canvas."""
    from monocd.data.targets import canvas_layout, edge_indices

    canvas, size = settings["canvas"], settings["image_size"]
    pad, out_size = canvas_layout(size, canvas, 4)
    edges, n = edge_indices(size, pad, 4, out_size)
    g = torch.Generator().manual_seed(1)
    image = torch.randn(batch, 3, canvas[1], canvas[0], generator=g)
    return (image.to(device), torch.from_numpy(edges)[None].expand(batch, -1, -1).contiguous().to(device),
            torch.full((batch,), n, dtype=torch.long, device=device))


# ---------------------------------------------------------------------------------------------------------
def latency_section(run: Run, settings: dict, device: torch.device, model: torch.nn.Module) -> dict:
    out: dict = {}
    model.eval()
    for b in settings["batches"]:
        x = net_inputs(settings, b, device)
        with torch.inference_mode():
            ref = model(*x)
        for name in DTYPES:
            def row(name=name, x=x, ref=ref, b=b) -> dict:
                def fwd():
                    with torch.inference_mode(), autocast(device, name):
                        return model(*x)

                r = summary(time_ms(fwd, device, settings["warmup"], settings["iters"]), b)
                r["max_rel_diff_vs_fp32"] = map_differences(ref, fwd())
                return r

            run.row(out, f"{name}_b{b}", row, need_s=5)
        if b == 1:
            def channels_last(x=x, ref=ref) -> dict:
                model.to(memory_format=torch.channels_last)
                img = x[0].contiguous(memory_format=torch.channels_last)
                try:
                    def fwd():
                        with torch.inference_mode(), autocast(device, "fp16"):
                            return model(img, x[1], x[2])

                    r = summary(time_ms(fwd, device, settings["warmup"], settings["iters"]), 1)
                    r["max_rel_diff_vs_fp32"] = map_differences(ref, fwd())
                    return r
                finally:
                    model.to(memory_format=torch.contiguous_format)

            run.row(out, "fp16_channels_last_b1", channels_last, need_s=5)
    return out


def dcn_section(run: Run, settings: dict, device: torch.device) -> dict:
    from torchvision.ops import deform_conv2d

    from monocd.models.dcn import deform_conv2d_gather, deform_conv2d_grid_sample

    b, c, h, w = settings["dcn"]
    g = torch.Generator().manual_seed(3)
    x = torch.randn(b, c, h, w, generator=g)
    whole = torch.randint(-3, 4, (b, 18, h, w), generator=g).float()
    offset = whole + 0.05 + 0.9 * torch.rand(b, 18, h, w, generator=g)  # never near an integer position
    mask = torch.rand(b, 9, h, w, generator=g)
    weight = torch.randn(c, c, 3, 3, generator=g) / (9 * c) ** 0.5
    bias = torch.randn(c, generator=g)
    upstream = torch.randn(b, c, h, w, generator=g)
    tensors = [t.to(device).requires_grad_() for t in (x, offset, mask, weight, bias)]
    upstream = upstream.to(device)
    names = ("x", "offset", "mask", "weight", "bias")
    out: dict = {"shape": [b, c, h, w], "tolerance_rel": DCN_TOL, "tf32": False}

    def forward_backward(impl: str):
        xx, oo, mm, ww, bb = tensors
        if impl == "torchvision":
            y = deform_conv2d(xx, oo, ww, bb, padding=1, mask=mm)
        elif impl == "gather":
            y = deform_conv2d_gather(xx, oo, mm, ww, bb, padding=1)
        else:
            y = deform_conv2d_grid_sample(xx, oo, mm, ww, bb, padding=1)
        grads = torch.autograd.grad((y * upstream).sum(), tensors)
        return y.detach(), grads

    prev = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        ref_y, ref_g = forward_backward("torchvision")
        for impl in ("gather", "grid_sample"):
            def row(impl=impl) -> dict:
                y, grads = forward_backward(impl)
                diffs = {"output": float((y - ref_y).abs().max() / ref_y.abs().max())}
                for n, a, r in zip(names, grads, ref_g):
                    diffs[f"grad_{n}"] = float((a - r).abs().max() / r.abs().max())
                passed = all(v <= DCN_TOL["output" if k == "output" else "grad"] for k, v in diffs.items())
                times = {i: statistics.median(time_ms(lambda i=i: forward_backward(i), device, 1,
                                                      settings["dcn_iters"])) for i in ("torchvision", impl)}
                return {"max_rel_diff": diffs, "passed": passed,
                        "forward_backward_ms": {"torchvision": times["torchvision"], impl: times[impl]}}

            run.row(out, impl, row, need_s=5)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = prev
    return out


def train_section(run: Run, settings: dict, device: torch.device) -> dict:
    from monocd.data.synthetic import generate_dataset
    from monocd.engine import build
    from monocd.engine.trainer import make_optimizer

    out: dict = {}
    n = settings["train_batch"]
    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(Path(tmp) / "data", frames=n, seed=0, size=settings["image_size"], val_fraction=0.0)
        cfg = run_config(settings, f"data.root={Path(tmp) / 'data'}", "data.num_workers=0", "data.synthetic=false",
                         "data.filters.min_box_height=4")
        dataset = build.build_dataset(cfg, split="trainval", train=True)
        batch = build.collate([dataset[i] for i in range(n)])
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    out["batch"] = n
    out["objects_in_batch"] = int(batch["mask"].sum())
    out["input"] = list(batch["image"].shape)
    loss_fn = build.build_loss(cfg)
    torch.manual_seed(0)
    model = build.build_model(cfg).to(device).train()
    for amp in DTYPES:
        if amp == "fp16" and device.type == "cpu":
            out[amp] = {"skipped": "fp16 training on a CPU is emulated (minutes per step); it runs on CUDA"}
            continue

        def row(amp=amp) -> dict:
            s = cfg.solver
            optimizer = make_optimizer(model, lr=s.lr, weight_decay=s.weight_decay, bias_lr_factor=s.bias_lr_factor,
                                       betas=s.betas)
            scaler = torch.amp.GradScaler(device.type, enabled=amp == "fp16")
            losses: list[float] = []

            def step() -> None:
                optimizer.zero_grad(set_to_none=True)
                with autocast(device, amp):
                    outputs = model(batch["image"], batch["edge_indices"], batch["edge_len"])
                total = sum(loss_fn(outputs, batch).values())
                scaler.scale(total).backward()
                scaler.step(optimizer)
                scaler.update()
                losses.append(total.detach())

            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            times = time_ms(step, device, settings["train_warmup"], settings["train_steps"])
            r = summary(times, n)
            r = {"steps": len(times), "median_step_ms": r["median_ms"], "images_per_s": r["frames_per_s"],
                 "step_ms": times, "losses": [float(v) for v in losses],
                 "finite": all(math.isfinite(float(v)) for v in losses)}
            if device.type == "cuda":
                r["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
            return r

        run.row(out, amp, row, need_s=15)
    return out


def compile_section(run: Run, settings: dict, device: torch.device, model: torch.nn.Module) -> dict:
    backend = settings["compile_backend"]
    out: dict = {"backend": backend}
    model.eval()
    rows = [("fp16", b, "default") for b in settings["compile_batches"]]
    if device.type == "cuda":
        rows.append(("fp16", 1, "reduce-overhead"))
    for name, b, mode in rows:
        def row(name=name, b=b, mode=mode) -> dict:
            torch._dynamo.reset()
            compiled = torch.compile(model, backend=backend, mode=None if mode == "default" or backend != "inductor"
                                     else mode, dynamic=False)
            x = net_inputs(settings, b, device)
            with torch.inference_mode():
                ref = model(*x)

            def fwd():
                with torch.inference_mode(), autocast(device, name):
                    return compiled(*x)

            t = time.perf_counter()
            fwd()
            sync(device)
            compile_s = time.perf_counter() - t
            r = summary(time_ms(fwd, device, settings["warmup"], settings["iters"]), b)
            r.update(compile_s=compile_s, mode=mode, max_rel_diff_vs_fp32=map_differences(ref, fwd()))
            return r

        run.row(out, f"{name}_b{b}_{mode}", row, need_s=120 if backend == "inductor" else 5)
    return out


def onnxruntime_section(run: Run, settings: dict, device: torch.device, model: torch.nn.Module) -> dict:
    try:
        import onnxruntime as ort
    except ImportError as err:
        return {"note": f"skipped: onnxruntime does not import ({err}); pip install onnxruntime-gpu"}
    providers = ort.get_available_providers()
    if device.type != "cuda" or "CUDAExecutionProvider" not in providers:
        return {"note": f"skipped: no CUDA run with onnxruntime's CUDA provider (device {device}, providers "
                        f"{providers}); CPU rows are in benchmarks/latency.py", "onnxruntime": ort.__version__}
    out: dict = {"onnxruntime": ort.__version__, "providers": providers}

    def row() -> dict:
        import numpy as np

        model.eval()
        x = net_inputs(settings, 1, torch.device("cpu"))
        cpu_model = model.to("cpu")
        try:
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "monocd.onnx"
                torch.onnx.export(cpu_model, x, str(path), dynamo=True, opset_version=19,
                                  input_names=["image", "edge_indices", "edge_len"])
                session = ort.InferenceSession(str(path), providers=["CUDAExecutionProvider", "CPUExecutionProvider"])
        finally:
            model.to(device)
        feeds = {i.name: v.numpy() for i, v in zip(session.get_inputs(), x)}
        with torch.inference_mode():
            ref = model(*(v.to(device) for v in x))
        outs = session.run(None, feeds)
        names = [o.name for o in session.get_outputs()]
        diffs = {}
        if len(outs) == len(ref):
            diffs = {k: float(np.abs(o - r.cpu().numpy()).max()) for (k, r), o in zip(ref.items(), outs)}
        times = time_ms(lambda: session.run(None, feeds), torch.device("cpu"), settings["warmup"], settings["iters"])
        r = summary(times, 1)
        r.update(outputs=names, max_abs_diff_vs_torch_fp32=diffs, session_providers=session.get_providers())
        return r

    run.row(out, "fp32_b1", row, need_s=90)
    return out


# ---------------------------------------------------------------------------------------------------------
def gpu_description(device: torch.device) -> dict:
    if device.type != "cuda":
        return {}
    p = torch.cuda.get_device_properties(device)
    return {"gpu_memory_gib": round(p.total_memory / 2**30, 1), "capability": f"{p.major}.{p.minor}",
            "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto", help="auto (cuda when available) | cuda | cpu")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (automatic without CUDA)")
    parser.add_argument("--budget-s", type=float, default=360.0,
                        help="time budget in seconds, checked before every row (default 360)")
    parser.add_argument("--hard-limit-s", type=float, default=None,
                        help="stop the process at this time with the rows so far (default budget + 60 s)")
    parser.add_argument("--sections", default="latency,dcn,train,onnxruntime,compile",
                        help="comma-separated subset of the sections, in the fixed order")
    parser.add_argument("--json", default=None, help="also write the JSON object here (after every row)")
    args = parser.parse_args(argv)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    mode = "tiny" if args.tiny or device.type != "cuda" else "full"
    settings = SETTINGS[mode]
    wanted = [s.strip() for s in args.sections.split(",") if s.strip()]
    result: dict = {"benchmark": "gpu_check", "mode": mode,
                    "machine": {**machine_info(str(device)), **gpu_description(device)},
                    "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()},
                    "budget_s": args.budget_s, "sections": {}, "errors": []}
    run = Run(args.budget_s, args.json, result)
    watchdog = start_watchdog(run, args.hard_limit_s if args.hard_limit_s is not None else args.budget_s + 60)
    run.log(f"{mode} run on {device} ({result['machine'].get('gpu', result['machine']['cpu'])}), "
            f"budget {args.budget_s:.0f} s, sections {', '.join(wanted)}")
    sections = result["sections"]
    model = None

    def get_model() -> torch.nn.Module:
        nonlocal model
        if model is None:
            model = network(settings, device)
        return model

    plan = {
        "latency": lambda: latency_section(run, settings, device, get_model()),
        "dcn": lambda: dcn_section(run, settings, device),
        "train": lambda: train_section(run, settings, device),
        "onnxruntime": lambda: onnxruntime_section(run, settings, device, get_model()),
        "compile": lambda: compile_section(run, settings, device, get_model()),
    }
    unknown = [s for s in wanted if s not in plan]
    if unknown:
        parser.error(f"unknown sections {unknown}; choose from {list(plan)}")
    for name in plan:
        if name in wanted:
            run.log(f"section {name}")
            run.row(sections, name, plan[name])
    fp16 = sections.get("latency", {}).get("fp16_b1", {})
    if "ms_per_frame" in fp16:
        best = min([fp16["ms_per_frame"]] + [r["ms_per_frame"] for r in sections.get("compile", {}).values()
                                             if isinstance(r, dict) and r.get("batch") == 1 and "ms_per_frame" in r])
        result["fp16_b1_ms_per_frame"] = fp16["ms_per_frame"]
        result["best_b1_ms_per_frame"] = best
        result["goal_b1_ms_per_frame"] = GOAL_FP16_B1_MS
        result["goal_met"] = best < GOAL_FP16_B1_MS if mode == "full" else None
    rows = [s for s in sections.values() if isinstance(s, dict)]
    rows += [r for s in rows for r in s.values() if isinstance(r, dict)]
    result["complete"] = not result["errors"] and not any("time budget" in r.get("skipped", "") for r in rows)
    watchdog.cancel()
    run.save()
    print(json.dumps(result, indent=1))
    return result


def start_watchdog(run: Run, limit_s: float) -> threading.Timer:
    """At ``limit_s`` (a row that overran the budget: a compile that takes minutes, a hung kernel) write and
    print the rows so far and end the process (exit code 3), so the command never runs past its slot."""

    def fire() -> None:
        run.result["aborted"] = f"hard limit {limit_s:.0f} s reached during a row; the rows so far are kept"
        run.result["complete"] = False
        run.save()
        run.log(run.result["aborted"])
        print(json.dumps(run.result, indent=1), flush=True)
        os._exit(3)

    timer = threading.Timer(limit_s, fire)
    timer.daemon = True
    timer.start()
    return timer


if __name__ == "__main__":
    main()
