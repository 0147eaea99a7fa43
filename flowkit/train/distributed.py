"""Multi-GPU support: the same ``train(cfg)`` runs under ``torchrun`` / ``accelerate launch`` (DDP).

When ``WORLD_SIZE > 1`` the process group is initialised from the launcher's environment, each rank uses
``cuda:LOCAL_RANK`` (gloo on CPU-only hosts), the model is wrapped in DDP, the data are sharded with
``DistributedSampler`` and only rank 0 validates, logs and writes checkpoints.

A run on W processes with ``batch_size`` b is the run of one process with ``batch_size`` W * b, up to float
summation order: rank r's j-th sample is position r + W * j of the global batch (``DistributedSampler``
interleaves the ranks), every random draw of a sample comes from a generator seeded by (seed, step, global
position) (see :func:`flowkit.train.trainer.sample_generators`), and the loss is normalized by the global
batch's weight (see :func:`flowkit.train.trainer.training_loss`). ``tests/train/test_distributed.py`` checks
this with two gloo processes on the CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """World size, this process's rank and local rank; ``enabled`` when WORLD_SIZE > 1."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    owns_group: bool = False
    """Whether :func:`init_distributed` created the process group (and :func:`cleanup` destroys it)."""

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Read WORLD_SIZE/RANK/LOCAL_RANK; initialise the process group when WORLD_SIZE > 1.

    A process group the caller already initialised (a script that trains several times, ``accelerate``) is
    used as it is and left to the caller: rank and world size are then the group's.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_world_size(), dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0")))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    dist.init_process_group(backend=backend)
    return DistInfo(world, rank, local, owns_group=True)


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op in a single process)."""
    if info.enabled:
        dist.barrier()


def all_reduce_sum(info: DistInfo, value: torch.Tensor) -> torch.Tensor:
    """``value`` summed over every rank, as a new tensor (``value`` itself in a single process).

    ``value`` must live on this rank's device (CUDA under NCCL); it is not part of the autograd graph.
    """
    if not info.enabled:
        return value
    out = value.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def cleanup(info: DistInfo) -> None:
    """Destroy the process group :func:`init_distributed` created (not one the caller initialised)."""
    if info.owns_group and dist.is_initialized():
        dist.destroy_process_group()
