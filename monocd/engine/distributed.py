"""Process-group helpers: one code path for a single process, ``torchrun`` on GPUs (one or many nodes), or
gloo on CPUs.

``torchrun --nproc_per_node=N [--nnodes M --rdzv_backend c10d --rdzv_endpoint HOST:PORT] -m monocd.cli train
...`` sets, in every process, ``RANK`` (global, 0 .. WORLD_SIZE - 1), ``WORLD_SIZE`` (all processes of all
nodes), ``LOCAL_RANK`` (0 .. N - 1 on this node), ``LOCAL_WORLD_SIZE`` (N) and ``GROUP_RANK`` (the node).
:func:`launch_from_env` reads them; :func:`init_distributed` joins the group (NCCL on CUDA, gloo on CPU)
and puts the process on GPU ``LOCAL_RANK`` of its node (never ``RANK``, which exceeds a node's GPU count
from the second node on). Sharding (data, evaluation) and "rank 0 writes" use the global rank. Without
those variables every helper degrades to the single-process behaviour.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from monocd.errors import MonocdError


@dataclass(frozen=True)
class Launch:
    """Where this process sits in a torchrun launch."""

    rank: int  # global
    world_size: int  # processes on all nodes
    local_rank: int  # on this node: the GPU index
    local_world_size: int  # processes on this node
    node_rank: int


def _env_int(env: Mapping[str, str], key: str, default: int | None = None) -> int:
    text = env.get(key)
    if text is None:
        if default is None:
            raise MonocdError(f"environment variable {key} is not set (torchrun sets it)")
        return default
    try:
        return int(text)
    except ValueError:
        raise MonocdError(f"environment variable {key}={text!r} is not an integer") from None


def launch_from_env(env: Mapping[str, str] | None = None) -> Launch | None:
    """The launch described by torchrun's variables in ``env`` (default ``os.environ``); ``None`` without
    ``RANK`` / ``WORLD_SIZE`` (a plain single process). Inconsistent values are a :class:`MonocdError`."""
    env = os.environ if env is None else env
    if "RANK" not in env or "WORLD_SIZE" not in env:
        return None
    rank, world = _env_int(env, "RANK"), _env_int(env, "WORLD_SIZE")
    local_rank = _env_int(env, "LOCAL_RANK", 0)
    local_world = _env_int(env, "LOCAL_WORLD_SIZE", world)
    node = _env_int(env, "GROUP_RANK", _env_int(env, "NODE_RANK", rank // max(local_world, 1)))
    if not 0 <= rank < world:
        raise MonocdError(f"RANK={rank} is outside 0 .. WORLD_SIZE-1 = {world - 1}")
    if not 0 <= local_rank < local_world <= world:
        raise MonocdError(f"LOCAL_RANK={local_rank}, LOCAL_WORLD_SIZE={local_world}, WORLD_SIZE={world}: expected "
                          "0 <= LOCAL_RANK < LOCAL_WORLD_SIZE <= WORLD_SIZE")
    return Launch(rank=rank, world_size=world, local_rank=local_rank, local_world_size=local_world, node_rank=node)


def process_device(launch: Launch | None, use_cuda: bool, cuda_devices: int, index: int | None = None
                   ) -> torch.device:
    """This process's device: GPU ``LOCAL_RANK`` of its node under torchrun (``index``, default 0, otherwise),
    or the CPU. ``cuda_devices``: GPUs visible on this node."""
    if not use_cuda:
        return torch.device("cpu")
    local = launch.local_rank if launch is not None else (index or 0)
    if local >= cuda_devices:
        per_node = f" (--nproc_per_node {launch.local_world_size})" if launch is not None else ""
        raise MonocdError(f"process {local} on this node{per_node} needs GPU {local}, but {cuda_devices} "
                          "CUDA device(s) are visible: start at most one process per GPU on each node")
    return torch.device("cuda", local)


def init_distributed(device: str = "auto") -> torch.device:
    """Join the process group if launched by torchrun and return this process's device."""
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    launch = launch_from_env()
    index = torch.device(device).index if use_cuda and device != "auto" else None
    dev = process_device(launch, use_cuda, torch.cuda.device_count() if use_cuda else 0, index)
    if use_cuda:
        torch.cuda.set_device(dev)  # before the group, so NCCL binds this GPU
    if launch is not None and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return dev


def is_dist() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_dist() else 0


def world_size() -> int:
    return dist.get_world_size() if is_dist() else 1


def is_main() -> bool:
    return rank() == 0


def barrier() -> None:
    if is_dist():
        dist.barrier()


def all_reduce_mean(value: torch.Tensor) -> torch.Tensor:
    """Mean over ranks (differentiable path not needed: used for counts and logging)."""
    if not is_dist():
        return value
    value = value.detach().clone()
    dist.all_reduce(value, op=dist.ReduceOp.SUM)
    return value / world_size()


def all_reduce_sum(value: torch.Tensor) -> torch.Tensor:
    """Sum over ranks of a detached copy (loss normalisers, counts)."""
    if not is_dist():
        return value
    value = value.detach().clone()
    dist.all_reduce(value, op=dist.ReduceOp.SUM)
    return value


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` in rank order (a one-element list without a process group)."""
    if not is_dist():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def cleanup() -> None:
    if is_dist():
        dist.destroy_process_group()
