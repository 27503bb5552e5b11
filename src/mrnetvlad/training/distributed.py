"""torch.distributed plumbing for ``torchrun`` launches (DDP, gloo on CPU, nccl on CUDA).

``torchrun --nproc_per_node=N -m mrnetvlad.cli.main train ...`` sets ``RANK``/``WORLD_SIZE``/
``LOCAL_RANK``; :func:`distributed_context` then initialises the process group, picks the
device of the local rank and tears the group down at the end. Without those variables it is a
no-op (rank 0 of 1). In the trainer: the feature-cache refresh is sharded (rows ``rank::world``,
all-gathered), each rank forwards its share of every batch's triplets through
DistributedDataParallel (gradients all-reduced), and rank 0 alone writes checkpoints.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def distributed_context(device: str = "cpu") -> Iterator[tuple[int, int, str]]:
    """Yield ``(rank, world_size, device)``; initialises/destroys the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        yield 0, 1, device
        return
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device.startswith("cuda") and torch.cuda.is_available()
    if use_cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    dist.init_process_group("nccl" if use_cuda else "gloo")
    try:
        yield rank, world, device
    finally:
        dist.barrier()
        dist.destroy_process_group()
