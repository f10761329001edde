"""A resumable, rank-sharded epoch sampler.

Each epoch's order is a permutation drawn from ``torch.Generator`` seeded by ``(seed, epoch)``, so it does not
depend on any global RNG state; the permutation is truncated to a multiple of the global batch (drop_last),
dealt out to ranks like ``DistributedSampler``, and can start after ``start_batch`` batches, so that a resumed
run sees exactly the samples the interrupted one would have seen.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class EpochSampler(Sampler[int]):
    def __init__(self, size: int, *, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True, drop_last: bool = True) -> None:
        """``batch_size`` is the per-rank batch; the global batch is ``batch_size * world_size``."""
        self.size, self.batch_size, self.seed = size, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.shuffle, self.drop_last = shuffle, drop_last
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    def batches_per_epoch(self) -> int:
        global_batch = self.batch_size * self.world_size
        return self.size // global_batch if self.drop_last else -(-self.size // global_batch)

    def _indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1000003 + self.epoch)
            order = torch.randperm(self.size, generator=g).tolist()
        else:
            order = list(range(self.size))
        global_batch = self.batch_size * self.world_size
        n = self.batches_per_epoch() * global_batch
        if len(order) < n:  # not drop_last: pad by wrapping around so every rank has whole batches
            order = order + order[: n - len(order)]
        order = order[:n]
        # rank r takes every world_size-th sample, so each global batch is split over ranks
        mine = order[self.rank::self.world_size]
        return mine[self.start_batch * self.batch_size:]

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices())

    def __len__(self) -> int:
        return (self.batches_per_epoch() - self.start_batch) * self.batch_size
