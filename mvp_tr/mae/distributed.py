"""torch.distributed for pre-training: the process group ``torchrun`` asks for, and agreement between ranks.

A plain ``python -m`` run is a world of one: nothing is initialised and every helper is a no-op.
"""

from __future__ import annotations

import contextlib
import os

import torch

from mvp_tr.core.errors import UserError

__all__ = ["init_distributed", "all_ranks", "rank_zero_first"]


def init_distributed(device: str = "auto") -> tuple[int, int, torch.device]:
    """``(rank, world size, device)`` of this process, from torchrun's environment variables.

    Joins the process group when the world has more than one process (NCCL on CUDA, gloo on CPU)
    and makes ``cuda:<local rank>`` the current CUDA device, as torchrun's ranks need.

    Args:
        device: ``auto`` (``cuda:<local rank>`` if CUDA is visible, else cpu), ``cpu`` or ``cuda``.

    Example:
        >>> init_distributed("cpu")  # outside torchrun
        (0, 1, device(type='cpu'))
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("device=cuda but no CUDA device is visible; use device=auto or device=cpu")
    want_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device(f"cuda:{local}" if want_cuda else "cpu")
    if want_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if want_cuda else "gloo")
    return rank, world, dev


def all_ranks(flag: bool, world: int, device: torch.device) -> bool:
    """True when ``flag`` holds on every rank (a collective when ``world > 1``)."""
    if world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0)


@contextlib.contextmanager
def rank_zero_first(rank: int, world: int):
    """Rank 0 runs the block first (renders / extracts shared frames), then the other ranks."""
    if world > 1 and rank != 0:
        torch.distributed.barrier()
    yield
    if world > 1 and rank == 0:
        torch.distributed.barrier()
