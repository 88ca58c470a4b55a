"""Small constants made on the device without a host->device copy.

`torch.tensor(values, device="cuda")` copies from pageable host memory, and a blocking copy makes the host
wait for the GPU's queue to drain; filling a fresh device tensor launches kernels instead.
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor


def small_constant(values: Sequence[float], like: Tensor) -> Tensor:
    """`values` as a 1-D tensor with the dtype and device of `like` (the same values as torch.tensor)."""
    out = like.new_empty(len(values))
    for i, value in enumerate(values):
        out[i].fill_(value)
    return out
