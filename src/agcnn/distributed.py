"""Data-parallel training under ``torchrun``: process group, sharding and batch norm over all ranks.

``agcnn train`` runs unchanged under ``torchrun --nproc_per_node=K`` (and ``--nnodes``): every
rank draws the same epoch order and augmentation (one seed), takes its contiguous shard of
every global batch, and ``DistributedDataParallel`` averages the gradients (gloo on CPU, NCCL
on GPU). Two things make K processes compute what one process computes on the global batch:

* each rank's loss, a mean over its scenes, is weighted by its share of the batch (×K to undo
  DDP's averaging), so the gradient is that of the mean over the global batch;
* ``SyncMaskedBatchNorm`` sums the masked batch-norm statistics (count, sum, squared deviation)
  over all ranks, with gradients, so every rank normalises with the global batch's statistics.

Rank 0 alone validates and writes checkpoints and logs; with several nodes the run folder must
be on storage every node sees (a resumed run reads ``last.pt`` on every rank).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from .model import MaskedBatchNorm

_CPU = torch.device("cpu")


@dataclass(frozen=True)
class Context:
    rank: int = 0
    world_size: int = 1
    device: torch.device = _CPU

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup() -> Context:
    """The process group of a ``torchrun`` launch (``WORLD_SIZE`` > 1), joined once; else one process.

    The device is the local GPU (NCCL) when CUDA is available, the CPU (gloo) otherwise.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device("cuda", local_rank) if cuda else torch.device("cpu")
    if world_size == 1:
        return Context(device=device)
    if not dist.is_initialized():
        if cuda:
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if cuda else "gloo")
    return Context(dist.get_rank(), dist.get_world_size(), device)


def shard(indices: torch.Tensor, context: Context) -> slice:
    """This rank's contiguous part of a global batch of ``len(indices)`` scenes."""
    bounds = torch.linspace(0, len(indices), context.world_size + 1).round().long().tolist()
    return slice(bounds[context.rank], bounds[context.rank + 1])


class _SumOverRanks(torch.autograd.Function):
    """Sum over ranks whose gradient is the sum over ranks of the incoming gradients."""

    @staticmethod
    def forward(ctx, values: torch.Tensor) -> torch.Tensor:
        total = values.clone()
        dist.all_reduce(total)
        return total

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        total = grad.clone()
        dist.all_reduce(total)
        return total


def all_reduce(values: torch.Tensor) -> torch.Tensor:
    return _SumOverRanks.apply(values)


class SyncMaskedBatchNorm(MaskedBatchNorm):
    """``MaskedBatchNorm`` whose training statistics cover the real pedestrians of every rank."""

    shared_over_processes = True

    def reduce(self, total: torch.Tensor) -> torch.Tensor:
        if dist.is_initialized() and dist.get_world_size() > 1:
            return all_reduce(total)
        return total


def sync_batch_norm(model: torch.nn.Module) -> torch.nn.Module:
    """Make every ``MaskedBatchNorm`` of ``model`` a ``SyncMaskedBatchNorm`` in place (same state dict)."""
    for module in model.modules():
        if type(module) is MaskedBatchNorm:
            module.__class__ = SyncMaskedBatchNorm
    return model


def wrap(model: torch.nn.Module, context: Context) -> torch.nn.Module:
    """``model`` itself for one process, else its ``DistributedDataParallel`` with synchronised batch norm."""
    if not context.distributed:
        return model
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(sync_batch_norm(model), device_ids=device_ids)


def sum_over_ranks(values: torch.Tensor, context: Context) -> torch.Tensor:
    """``values`` summed over every rank (a copy; itself for one process)."""
    if not context.distributed:
        return values
    total = values.clone()
    dist.all_reduce(total)
    return total


def barrier(context: Context) -> None:
    if context.distributed:
        dist.barrier()
