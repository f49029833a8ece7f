"""Distributed helpers of the training loop: process group, main-rank decisions, per-step agreement.

Under ``torchrun`` (``RANK``/``WORLD_SIZE`` set) training is DDP over NCCL on GPUs, gloo on CPU. Rank 0 alone
judges and writes the run folder; :func:`main_decides` runs such a decision on rank 0 and hands its result
(or its one-line error) to every rank, so that no rank waits forever at a barrier rank 0 never reaches.
:func:`any_rank` ORs per-step flags (a Ctrl-C, a non-finite loss) so that all ranks stop at the same step.
Without a process group every helper is a no-op on the one rank.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

from ..errors import UserError


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def world_size_from_env() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def local_rank_from_env() -> int | None:
    """``LOCAL_RANK`` under torchrun with more than one process, else None (for ``pick_device``)."""
    return int(os.environ.get("LOCAL_RANK", "0")) if world_size_from_env() > 1 else None


def init_distributed(device_kind: str) -> DistInfo:
    """Join the process group torchrun describes (NCCL for ``cuda``, gloo otherwise); one process: no-op."""
    world = world_size_from_env()
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(rank, world, local)


def barrier(info: DistInfo) -> None:
    if info.distributed:
        import torch.distributed as dist

        dist.barrier()


def shutdown(info: DistInfo) -> None:
    """Leave the process group (after a last barrier)."""
    if info.distributed:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()


def main_decides(info: DistInfo, decide, device=None):
    """``decide()`` on rank 0, its (picklable) result on every rank.

    A UserError of rank 0 is raised on every rank (the others say it came from rank 0); another exception
    of rank 0 stops the other ranks with a UserError pointing at rank 0's output.
    """
    if not info.distributed:
        return decide()
    import torch.distributed as dist

    box: list = [None]
    if info.main:
        try:
            box[0] = ("ok", decide())
        except UserError as e:
            box[0] = ("error", str(e))
            dist.broadcast_object_list(box, src=0, device=device)
            raise
        except BaseException as e:
            box[0] = ("error", f"rank 0 stopped ({type(e).__name__}); see its output")
            dist.broadcast_object_list(box, src=0, device=device)
            raise
    dist.broadcast_object_list(box, src=0, device=device)
    status, value = box[0]
    if status == "error" and not info.main:
        raise UserError(f"rank 0: {value}")
    return value


def any_rank(info: DistInfo, flags: list[bool], device) -> list[bool]:
    """Each flag ORed over the ranks (one small all-reduce; the flags themselves on one rank)."""
    if not info.distributed:
        return list(flags)
    import torch
    import torch.distributed as dist

    t = torch.tensor([1.0 if f else 0.0 for f in flags], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return [bool(v > 0) for v in t.tolist()]
