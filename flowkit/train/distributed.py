"""Multi-GPU support: the same ``train(cfg)`` runs under ``torchrun`` / ``accelerate launch`` (DDP).

When ``WORLD_SIZE > 1`` the process group is initialised from the launcher's environment, each rank uses
``cuda:LOCAL_RANK`` (gloo on CPU-only hosts), the model is wrapped in DDP, the data are sharded with
``DistributedSampler`` and only rank 0 validates, logs and writes checkpoints.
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

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Read WORLD_SIZE/RANK/LOCAL_RANK; initialise the process group when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if torch.cuda.is_available():
            torch.cuda.set_device(local)
        dist.init_process_group(backend=backend)
    return DistInfo(world, rank, local)


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op in a single process)."""
    if info.enabled:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    """Destroy the process group this module initialised."""
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
