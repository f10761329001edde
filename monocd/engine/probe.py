"""A fixed reference workload that says how fast this machine is today.

The same code runs 2-3x slower on some machines of one class (or on a shared machine under load), so every
time the demo quotes comes with this probe: the median wall time of timm's DLA-34 (random weights, no
download) forward on one 1x3x384x1280 image, with the process's torch thread count. A reader scales the
quoted times by the ratio of their probe to the quoted one. ``benchmarks/machine_probe.py`` prints it alone.
"""

from __future__ import annotations

import statistics
import time

import torch

PROBE_NAME = "timm dla34 forward, 1x3x384x1280, fp32, median of 3"


@torch.no_grad()
def machine_probe(repeat: int = 3, device: str | torch.device = "cpu") -> float:
    """Median seconds of the reference forward (one warm-up run first)."""
    import timm

    dev = torch.device(device)
    torch.manual_seed(0)
    net = timm.create_model("dla34", pretrained=False, features_only=True).eval().to(dev)
    x = torch.randn(1, 3, 384, 1280, device=dev)
    net(x)
    times = []
    for _ in range(repeat):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        net(x)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
