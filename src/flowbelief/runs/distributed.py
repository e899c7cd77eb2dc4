"""Data-parallel training across processes with ``torch.distributed``.

``flowbelief train`` started by ``torchrun`` (which sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``) trains one model on ``WORLD_SIZE``
processes. Every rank draws the *same* global batch index from the shared seeded generator,
keeps its slice ``index[rank::world_size]``, computes the sum of its pairs' losses divided by
the global batch size, and the gradients are summed across ranks: the step is the one
process' step on the whole batch, up to floating-point summation order. Rank 0 alone
writes files and shows the progress bar; the others wait at barriers.

The backend follows the device: ``gloo`` on CPU, ``nccl`` on CUDA (each rank on
``cuda:LOCAL_RANK``).
"""

from __future__ import annotations

__all__ = [
    "Context",
    "all_reduce_gradients",
    "all_reduce_sum",
    "barrier",
    "broadcast_parameters",
    "context",
    "shutdown",
]

import os
from dataclasses import dataclass

import torch
from torch import distributed as dist
from torch import nn


@dataclass(frozen=True)
class Context:
    """Where this process stands: ``rank`` of ``world_size`` (1: no distribution)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        """Whether more than one process trains."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Whether this process writes files and talks to the user (rank 0)."""
        return self.rank == 0

    def device(self, kind: str) -> torch.device:
        """The device of this rank for ``kind`` (``cpu`` or ``cuda``)."""
        if kind == "cuda":
            return torch.device("cuda", self.local_rank if self.distributed else 0)
        return torch.device(kind)

    def shard(self, index: torch.Tensor) -> torch.Tensor:
        """This rank's part ``index[rank::world_size]`` of a global index ``[B]``."""
        return index[self.rank::self.world_size] if self.distributed else index


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    try:
        return int(value) if value else default
    except ValueError:
        raise RuntimeError(f"environment variable {name}={value!r} is not an integer") from None


def context(device: str = "cpu") -> Context:
    """This process' ``Context``, joining the process group on first use under ``torchrun``.

    Without ``WORLD_SIZE > 1`` in the environment (a plain ``python`` or ``flowbelief``
    start) nothing is initialized and the context is ``rank 0 of 1``.

    Args:
        device: ``cpu`` (backend gloo) or ``cuda`` (backend nccl).

    Raises:
        RuntimeError: ``cuda`` asked for but unavailable, or fewer GPUs than local ranks.
    """
    world_size = _env_int("WORLD_SIZE", 1)
    if world_size <= 1:
        return Context()
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("train.device is 'cuda' but no CUDA device is available")
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(f"local rank {local_rank} has no GPU: this node has "
                               f"{torch.cuda.device_count()}; start at most that many "
                               "processes per node")
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo",
                                rank=rank, world_size=world_size)
    elif dist.get_backend() != ("nccl" if device == "cuda" else "gloo"):
        raise RuntimeError(f"the process group uses {dist.get_backend()}, which does not "
                           f"fit train.device = {device!r}")
    return Context(rank=rank, world_size=world_size, local_rank=local_rank)


def barrier(ctx: Context) -> None:
    """Wait for every rank (no-op on one process)."""
    if ctx.distributed:
        dist.barrier()


def all_reduce_gradients(model: nn.Module, ctx: Context) -> None:
    """Sum every parameter's gradient across ranks, in one flat buffer.

    A parameter without a gradient on this rank contributes zeros (and receives the sum),
    so every rank runs the same collective whatever its batch touched.
    """
    if not ctx.distributed:
        return
    params = [p for p in model.parameters() if p.requires_grad]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            summed = flat[offset:offset + n].view_as(p)
            if p.grad is None:
                p.grad = summed.clone()
            else:  # in place: the gradient may be a view into the optimizer's flat buffer
                p.grad.copy_(summed)
            offset += n


def all_reduce_sum(values: torch.Tensor, ctx: Context) -> torch.Tensor:
    """``values`` summed across ranks (float64 on the rank's device; a copy)."""
    values = values.detach().double().clone()
    if ctx.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def broadcast_parameters(model: nn.Module, ctx: Context) -> None:
    """Give every rank rank 0's parameters and buffers."""
    if not ctx.distributed:
        return
    with torch.no_grad():
        for tensor in list(model.parameters()) + list(model.buffers()):
            dist.broadcast(tensor.data, src=0)


def shutdown() -> None:
    """Leave the process group (if one was joined)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
