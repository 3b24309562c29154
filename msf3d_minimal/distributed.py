"""Processes, devices and a data order that survives a restart (used by `msf3d_minimal.train`).

One process, or several under ``torchrun`` (gloo on CPU, nccl on CUDA with each process's GPU
set before the process group starts, as nccl requires). `ResumableSampler` gives the
`DistributedSampler` order but can skip the batches a resumed run has already done, so a
resumed run sees exactly the data an uninterrupted one would.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import Sampler
from torch.utils.data.distributed import DistributedSampler

# ---------------------------------------------------------------------------------------
# Data order that can resume in the middle of an epoch
# ---------------------------------------------------------------------------------------


class ResumableSampler(Sampler):
    """`DistributedSampler` order (seeded by seed + epoch, independent of the global RNG), minus
    the first ``skip`` indices of this process's share: the batches a resumed run has done."""

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int, shuffle: bool = True):
        self.base = DistributedSampler(
            dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed
        )
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self):
        return iter(list(self.base)[self.skip :])

    def __len__(self) -> int:
        return len(self.base) - self.skip


def to_device(batch, device):
    """Move every tensor of a (nested) batch to ``device``."""
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ---------------------------------------------------------------------------------------
# Processes and devices
# ---------------------------------------------------------------------------------------


@dataclass
class Context:
    """Where this process runs."""

    rank: int  # global rank (0 under a single process)
    world_size: int  # number of processes
    local_rank: int  # rank on this machine (the GPU index on CUDA)
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_process(device: str = "auto") -> Context:
    """Pick the device and, under torchrun (WORLD_SIZE > 1), join the process group: nccl on
    CUDA (after setting this process's GPU, as nccl requires), gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu, cuda or auto, got {device!r}")
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda was asked for but torch.cuda.is_available() is False")
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Context(rank, world, local, dev)


def gather(obj, ctx: Context) -> list:
    if ctx.world_size == 1:
        return [obj]
    out = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def mean_over_processes(values: dict, ctx: Context) -> dict:
    if ctx.world_size == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return dict(zip(keys, (t / ctx.world_size).tolist()))
