"""The process group of a training run under ``torchrun`` (gloo on CPU, nccl on GPUs), and the
one rank helper."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch


def rank_world() -> tuple[int, int]:
    """(rank, world size): the process group's once it is up, else torchrun's environment."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def init_distributed() -> bool:
    """Join the torchrun group when WORLD_SIZE > 1; True if this is a distributed run."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return True


def all_mean(values: np.ndarray) -> np.ndarray:
    """The mean of ``values`` over the ranks (itself in a single process)."""
    _, world = rank_world()
    if world == 1 or not torch.distributed.is_initialized():
        return values
    t = torch.as_tensor(values, dtype=torch.float64)
    torch.distributed.all_reduce(t)
    return (t / world).numpy()


def barrier() -> None:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()


def wait_for_file(path: Path, timeout: float = 7200.0) -> None:
    """Other ranks wait for rank 0's file (e.g. the training cache's manifest) before the
    process group is up."""
    t0 = time.time()
    while not path.exists():
        if time.time() - t0 > timeout:
            raise FileNotFoundError(f"{path}: did not appear within {timeout:.0f} s (rank 0 writes it)")
        time.sleep(2.0)
