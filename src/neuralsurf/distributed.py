"""Several training processes with ``torch.distributed``, as launched by ``torchrun``.

``torchrun --nproc_per_node=N -m neuralsurf fit ...`` (or ``neuralsurf fit --nproc N``) sets
``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the rendezvous address for every process; the
trainer then joins one process group (NCCL on GPUs, gloo on CPU), wraps the renderer in
``DistributedDataParallel`` and lets rank 0 alone write files. Without those variables
everything here is a no-op for a single process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from neuralsurf.errors import NeuralsurfError


@dataclass(frozen=True)
class Group:
    """This process's place among the training processes."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1

    @property
    def main(self) -> bool:
        """Whether this process writes logs, checkpoints and meshes."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def sum(self, values: list[float], device: torch.device) -> list[float]:
        """Element-wise sum of a few numbers over all processes."""
        if not self.active:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=device)
        dist.all_reduce(t)
        return t.tolist()

    def concat(self, t: torch.Tensor) -> torch.Tensor:
        """Every process's ``t`` (of the same shape on each), concatenated in rank order."""
        if not self.active:
            return t
        parts = [torch.empty_like(t) for _ in range(self.world)]
        dist.all_gather(parts, t.contiguous())
        return torch.cat(parts)

    def gather(self, obj: object) -> list[object] | None:
        """Every process's ``obj`` on rank 0 (None on the others)."""
        if not self.active:
            return [obj]
        out = [None] * self.world if self.main else None
        dist.gather_object(obj, out, dst=0)
        return out

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def parallel(self, module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """``module`` in DistributedDataParallel (the processes' gradients averaged) when
        there are several processes."""
        if not self.active:
            return module
        return torch.nn.parallel.DistributedDataParallel(
            module, device_ids=[device.index] if device.type == "cuda" else None
        )


def from_env(device: str) -> Group:
    """Join the process group described by torchrun's environment (a no-op without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Group()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if not dist.is_initialized():
        if cuda:
            if local_rank >= torch.cuda.device_count():
                raise NeuralsurfError(
                    f"process {local_rank} of this machine has no GPU: {torch.cuda.device_count()}"
                    " visible, use --nproc_per_node at most that"
                )
            torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl" if cuda else "gloo")
    return Group(
        dist.get_rank(),
        dist.get_world_size(),
        local_rank,
        int(os.environ.get("LOCAL_WORLD_SIZE", str(world))),
    )


def shutdown(together: bool = False) -> None:
    """Leave the process group; with ``together``, once every process has got here (a process
    tearing down gloo while another still uses it can abort it at exit: "terminate called
    without an active exception"). Not after an error: the others may never arrive."""
    if dist.is_initialized():
        if together:
            dist.barrier()
        dist.destroy_process_group()
