"""Distributed data parallel helpers: set-up from torchrun's environment, DDP wrapping, reductions.

``torchrun`` (``python -m torch.distributed.run``) starts one process per rank and sets ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed`
reads them and joins the process group: NCCL when the rank trains on a GPU, gloo on CPU. Without
those variables it returns a single-process context and nothing else changes.

Losses are applied per sample, only where a sample has the labels, so a batch without (say) map
labels leaves the map head without gradient. DDP (with ``find_unused_parameters=False``) would then
wait forever for those gradients. Rather than paying for DDP's unused-parameter search on every
step, :func:`touch_all_parameters` adds ``0 x`` one element of every parameter to the loss: every
parameter then receives a (zero) gradient every step and every rank reduces the same buckets.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DistContext", "init_distributed", "wrap_ddp", "unwrap", "touch_all_parameters", "all_reduce_sum",
           "any_rank", "barrier", "shutdown"]


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the job.

    Attributes:
        rank, world_size: global rank and number of ranks (0 and 1 without torchrun).
        local_rank: rank on this node (selects the GPU).
        device: the device this rank trains on.
        backend: ``nccl``, ``gloo`` or ``""`` (single process).
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _pick_device(preference: str, local_rank: int) -> torch.device:
    if preference == "cpu" or (preference == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' was asked for but torch sees no CUDA device")
    return torch.device("cuda", local_rank % torch.cuda.device_count())


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """Join the process group torchrun describes (or run single-process without it).

    Args:
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        timeout_s: collective timeout; a rank that stops answering fails the job after this long
            instead of hanging it.
    Returns:
        The context of this process.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = _pick_device(device, local_rank)
    if world <= 1:
        return DistContext(0, 1, 0, dev, "")
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return DistContext(rank, world, local_rank, dev, backend)


def wrap_ddp(model: nn.Module, ctx: DistContext, find_unused_parameters: bool = False) -> nn.Module:
    """``DistributedDataParallel`` around ``model`` when distributed, else ``model`` itself."""
    if not ctx.distributed:
        return model
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=ids,
                                               find_unused_parameters=find_unused_parameters)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (or the module itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def touch_all_parameters(model: nn.Module, loss: torch.Tensor) -> torch.Tensor:
    """``loss + 0 x Σ first element of every trainable parameter``: same value, every parameter in the graph.

    Args:
        model: the (possibly DDP-wrapped) model.
        loss: scalar loss tensor.
    Returns:
        A scalar with the same value whose backward reaches every trainable parameter.
    """
    params = [p.reshape(-1)[:1] for p in model.parameters() if p.requires_grad]
    if not params:
        return loss
    return loss + 0.0 * torch.cat(params).sum().to(loss.dtype)


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum over ranks, in place, returned for chaining (no-op single-process)."""
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def any_rank(flag: bool, device: torch.device) -> bool:
    """True when ``flag`` is True on any rank (every rank gets the same answer)."""
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    return bool(all_reduce_sum(t).item() > 0)


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def shutdown() -> None:
    """Leave the process group (safe to call when there is none)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
