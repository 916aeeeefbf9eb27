"""Data-parallel training over several processes (GPUs or machines, or CPU ranks on gloo for testing).

Launch with ``torchrun --nproc_per_node N -m dvi_slam.cli train ...`` (or any launcher that sets RANK,
WORLD_SIZE, MASTER_ADDR and MASTER_PORT). Each rank trains on its own clips (rank r of W takes clip seed
``base + step * W + r``), DistributedDataParallel averages the gradients, so every rank holds the same
weights; rank 0 alone writes the log and the checkpoints. The batch is W clips per step.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn


@dataclass
class DistContext:
    """This process's place in the job (world 1, rank 0 when not distributed)."""

    rank: int = 0
    world: int = 1

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_from_env(device: torch.device) -> DistContext:
    """Join the process group described by the launcher's environment (nccl on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size())


def all_finite(loss: torch.Tensor, ctx: DistContext) -> bool:
    """Whether the loss is finite on every rank (they must all skip a step together)."""
    ok = torch.tensor([1.0 if bool(torch.isfinite(loss)) else 0.0], device=loss.device)
    if ctx.enabled:
        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item() > 0.5)


class ClipForward(nn.Module):
    """The network + DBA mirror + losses on one clip as a module, so DistributedDataParallel can wrap it
    (its gradient hooks follow ``forward``). ``forward(clip) -> (loss, metrics)``."""

    def __init__(self, model: nn.Module, step_fn):
        super().__init__()
        self.model = model
        self._step_fn = step_fn  # (model, clip) -> (loss, metrics)

    def forward(self, clip):
        return self._step_fn(self.model, clip)
