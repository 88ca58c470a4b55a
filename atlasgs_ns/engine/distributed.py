"""Data-parallel training across processes (torch.distributed), launched by nerfstudio's `--machine.num-devices`.

Every rank holds the whole anchor set and renders its own training view each step. nerfstudio's
VanillaPipeline would wrap the model in DistributedDataParallel, whose gradient buckets are sized
once and cannot follow anchors that grow and get pruned; instead:
- parameters are broadcast from rank 0 once training is set up (nn.Linear initialises from each rank's RNG);
- after backward, before the optimizer step, all gradients are averaged in one flat all-reduce
  (a parameter without a gradient on some rank counts as zero there, so no rank waits forever;
  one without a gradient on every rank keeps none, as in a single process);
- growth statistics are summed over ranks before a refinement, so every rank takes the same decision
  (an interval of `interval` steps then covers world_size * interval views);
  the anchor set is then checked to be identical on all ranks and broadcast from rank 0;
- plane indicators are re-initialised on rank 0 and broadcast.
Every helper is a no-op in a single process.
"""

from __future__ import annotations

from typing import Iterable, List, Sequence

import torch
import torch.distributed as dist
from torch import Tensor


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if world_size() > 1 else 0


def _flat_all_reduce_(tensors: Sequence[Tensor], average: bool) -> None:
    """Sums (or averages) tensors of any shapes over ranks in one collective, in place."""
    if world_size() == 1 or not tensors:
        return
    flat = torch.cat([t.reshape(-1).to(torch.float64 if t.dtype == torch.float64 else torch.float32) for t in tensors])
    dist.all_reduce(flat)
    if average:
        flat /= world_size()
    offset = 0
    for t in tensors:
        n = t.numel()
        t.copy_(flat[offset : offset + n].view_as(t))
        offset += n


def average_gradients(parameters: Iterable[torch.nn.Parameter]) -> None:
    """Averages .grad over ranks; a missing gradient is a zero gradient (created, so the optimizer sees it)."""
    if world_size() == 1:
        return
    params = [p for p in parameters if p.requires_grad]
    if not params:
        return
    has_grad = torch.tensor([0.0 if p.grad is None else 1.0 for p in params])
    dist.all_reduce(has_grad)
    params = [p for p, n in zip(params, has_grad.tolist()) if n > 0]  # no rank has one: stays None, as alone
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    _flat_all_reduce_([p.grad for p in params], average=True)


def sum_over_ranks_(tensors: Sequence[Tensor]) -> None:
    _flat_all_reduce_(list(tensors), average=False)


def check_same_shapes(named: Sequence[tuple], what: str) -> None:
    """Raises on every rank if the tensors' shapes differ between ranks (anchor sets drifted apart)."""
    if world_size() == 1:
        return
    shapes = [tuple(t.shape) for _, t in named]
    gathered: List = [None] * world_size()
    dist.all_gather_object(gathered, shapes)
    if any(g != shapes for g in gathered):
        names = [n for n, _ in named]
        raise RuntimeError(f"{what}: ranks disagree on {names}: {gathered}")


def broadcast_(tensors: Sequence[Tensor], source: int = 0) -> None:
    """Copies rank `source`'s values into every rank's tensors (same shapes required)."""
    if world_size() == 1:
        return
    for t in tensors:
        if t.is_contiguous() and t.dtype != torch.bool:
            dist.broadcast(t.data, src=source)
        else:  # gloo has no bool collectives
            buffer = t.data.to(torch.uint8 if t.dtype == torch.bool else t.dtype).contiguous()
            dist.broadcast(buffer, src=source)
            t.data.copy_(buffer.to(t.dtype))


def any_rank(flag: bool) -> bool:
    if world_size() == 1:
        return flag
    value = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(value)
    return bool(value.item() > 0)
