"""The process group a run trains in: one process, or `torchrun` / Slurm ranks (env:// init).

Data parallelism follows DistributedSampler's contract without a DataLoader: every rank holds the
same clip sampler with the same seed, so all ranks draw the same global batch of `batch_size` clip
rows in the same order; rank r keeps rows [r * b, (r + 1) * b) with b = batch_size / world_size and
reads the frames of those rows only. The shards are disjoint, cover the global batch exactly, and the sampler state is the same on every
rank, so rank 0's checkpoint resumes all of them. Gradients are averaged by DDP, which equals the
single-process gradient of the mean loss over the same global batch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from predroute.errors import UserError


@dataclass(frozen=True)
class DistEnv:
    """Where this process sits in the run."""

    rank: int  # global rank; rank 0 writes every file
    world_size: int  # number of processes sharing one global batch
    local_rank: int  # rank on this node (picks the GPU)
    device: torch.device  # the device this rank trains on
    owns_group: bool = False  # this call created the process group (so it also destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "auto") -> DistEnv:
    """Join the process group described by WORLD_SIZE / RANK / MASTER_ADDR (torchrun's env vars).

    Without them (or with WORLD_SIZE=1) this is a single process and no group is created.
    Backend: NCCL on CUDA, gloo on the CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("TrainConfig.device is 'cuda' but torch sees no CUDA device")
    dev = torch.device("cuda", local % max(1, torch.cuda.device_count())) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    owns = world > 1 and not dist.is_initialized()
    if owns:
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
    return DistEnv(rank=rank, world_size=world, local_rank=local, device=dev, owns_group=owns)


def shard(batch: np.ndarray, env: DistEnv) -> np.ndarray:
    """Rows of the global `batch` (B, ...) that rank `env.rank` trains on: a contiguous B / world block."""
    b = batch.shape[0] // env.world_size
    return batch[env.rank * b : (env.rank + 1) * b]


def local_batch_size(batch_size: int, env: DistEnv) -> int:
    if batch_size % env.world_size:
        raise UserError(
            f"TrainConfig.batch_size {batch_size} is not divisible by the {env.world_size} processes"
        )
    return batch_size // env.world_size


def barrier(env: DistEnv) -> None:
    if env.world_size > 1:
        dist.barrier()


def broadcast(value, env: DistEnv):
    """`value` as rank 0 has it, on every rank (a picklable object)."""
    if env.world_size == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def mean(value: float, env: DistEnv) -> float:
    """The mean of a scalar over ranks (for logging the global-batch loss)."""
    if env.world_size == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=env.device)
    dist.all_reduce(t)
    return float(t.item()) / env.world_size


def shutdown(env: DistEnv) -> None:
    if env.owns_group and dist.is_initialized():
        dist.destroy_process_group()
