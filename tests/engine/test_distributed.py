"""Rank / world size / local rank / device under a multi-node torchrun launch, from the environment alone
(no processes are started; the 2-process gloo run is in test_trainer.py)."""

from __future__ import annotations

import pytest
import torch

from monocd.engine import distributed
from monocd.engine.distributed import Launch, launch_from_env, process_device
from monocd.engine.sampler import EpochSampler
from monocd.errors import MonocdError


def torchrun_env(node: int, local: int, nodes: int = 2, per_node: int = 8) -> dict[str, str]:
    """What ``torchrun --nnodes 2 --nproc_per_node 8 --rdzv_backend c10d ...`` sets in one process."""
    return {"RANK": str(node * per_node + local), "WORLD_SIZE": str(nodes * per_node), "LOCAL_RANK": str(local),
            "LOCAL_WORLD_SIZE": str(per_node), "GROUP_RANK": str(node), "MASTER_ADDR": "node0",
            "MASTER_PORT": "29400"}


def test_second_node_uses_its_local_gpu_not_the_global_rank():
    launch = launch_from_env(torchrun_env(node=1, local=3))
    assert launch == Launch(rank=11, world_size=16, local_rank=3, local_world_size=8, node_rank=1)
    assert process_device(launch, use_cuda=True, cuda_devices=8) == torch.device("cuda", 3)
    assert process_device(launch, use_cuda=False, cuda_devices=0) == torch.device("cpu")
    # every process of both nodes: global ranks 0..15 once each, GPUs 0..7 on each node
    launches = [launch_from_env(torchrun_env(n, k)) for n in range(2) for k in range(8)]
    assert sorted(x.rank for x in launches) == list(range(16))
    for n in range(2):
        devs = [process_device(x, True, 8).index for x in launches if x.node_rank == n]
        assert sorted(devs) == list(range(8))


def test_node_rank_without_group_rank_and_plain_process():
    env = torchrun_env(node=1, local=2, per_node=4)
    del env["GROUP_RANK"]
    assert launch_from_env(env).node_rank == 1  # 6 // 4
    assert launch_from_env({}) is None
    assert process_device(None, use_cuda=True, cuda_devices=1) == torch.device("cuda", 0)


@pytest.mark.parametrize("change, match", [
    ({"RANK": "16"}, "RANK=16 is outside"),
    ({"LOCAL_RANK": "8"}, "LOCAL_RANK=8"),
    ({"WORLD_SIZE": "two"}, "WORLD_SIZE='two' is not an integer"),
])
def test_inconsistent_launch_variables_are_errors(change, match):
    env = torchrun_env(node=1, local=3)
    env.update(change)
    with pytest.raises(MonocdError, match=match):
        launch_from_env(env)


def test_more_processes_than_gpus_on_a_node_is_an_error():
    launch = launch_from_env(torchrun_env(node=1, local=3))
    with pytest.raises(MonocdError, match="needs GPU 3, but 2 CUDA device"):
        process_device(launch, use_cuda=True, cuda_devices=2)


def test_init_distributed_on_the_second_node(monkeypatch):
    for k, v in torchrun_env(node=1, local=5).items():
        monkeypatch.setenv(k, v)
    calls = {}
    monkeypatch.setattr(distributed.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(distributed.dist, "init_process_group", lambda backend: calls.setdefault("backend", backend))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 8)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls.setdefault("device", d))
    assert distributed.init_distributed("auto") == torch.device("cuda", 5)
    assert calls == {"device": torch.device("cuda", 5), "backend": "nccl"}
    calls.clear()
    assert distributed.init_distributed("cpu") == torch.device("cpu")
    assert calls == {"backend": "gloo"}


def test_sampler_shards_by_global_rank_over_both_nodes():
    # 16 processes, 2 per rank per step: each global batch of 32 is split over all ranks of both nodes
    shards = [list(EpochSampler(100, batch_size=2, seed=3, rank=r, world_size=16)) for r in range(16)]
    assert all(len(s) == 6 for s in shards)
    flat = [i for s in shards for i in s]
    assert len(set(flat)) == 96 and set(flat) <= set(range(100))
