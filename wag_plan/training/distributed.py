"""Data-parallel plumbing: process group from torchrun's environment, deterministic sharding.

``torchrun --nproc_per_node N -m wag_plan.cli train ...`` sets RANK, WORLD_SIZE
and LOCAL_RANK; without them training runs in one process. Every process draws
the same epoch permutation and the same global batches; process r takes the
r-th contiguous slice of each, so N processes with global batch G compute
what one process computes with batch G (DDP averages the gradients of equal
shards, which is the gradient of the global mean loss), up to float rounding,
except where torch's global generator draws (dropout, uniform graphs): it is
seeded per process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from wag_plan.device import resolve_device
from wag_plan.model.masking import BatchShard


@dataclass(frozen=True)
class Distributed:
    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    def all_reduce_sum(self, tensor: torch.Tensor) -> None:
        """In-place sum over processes (no-op in one process)."""
        if self.active:
            dist.all_reduce(tensor, op=dist.ReduceOp.SUM)

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def shard(self, global_batch: int, generator: torch.Generator) -> BatchShard:
        """This process's place in a global batch of ``global_batch`` samples."""
        offset = shard_bounds(global_batch, self.rank, self.world_size)[0]
        return BatchShard(generator, offset, global_batch, self.all_reduce_sum if self.active else None)


def init_distributed(device_name: str) -> Distributed:
    """Join torchrun's process group when launched by it; else a single process."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local_rank)
    if world_size > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank, world_size, device)


def shutdown_distributed(ctx: Distributed) -> None:
    if ctx.active and dist.is_initialized():
        dist.destroy_process_group()


def shard_bounds(global_batch: int, rank: int, world_size: int) -> tuple[int, int]:
    """[start, stop) of process ``rank``'s slice of a global batch, as ``np.array_split`` cuts it."""
    base, extra = divmod(global_batch, world_size)
    start = rank * base + min(rank, extra)
    return start, start + base + (1 if rank < extra else 0)


def epoch_batches(n_windows: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """The epoch's global training batches: a permutation seeded by (seed, epoch), full batches only."""
    order = np.random.default_rng([seed, epoch]).permutation(n_windows)
    n_batches = n_windows // batch_size
    return [order[i * batch_size: (i + 1) * batch_size] for i in range(n_batches)]


def validation_batches(n_windows: int, batch_size: int, world_size: int) -> list[np.ndarray]:
    """Validation windows in order, in global batches; a tail smaller than the process
    count is dropped so that every process gets at least one sample."""
    batches = [np.arange(s, min(s + batch_size, n_windows)) for s in range(0, n_windows, batch_size)]
    return [b for b in batches if len(b) >= world_size]
