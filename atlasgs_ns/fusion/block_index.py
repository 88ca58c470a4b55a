"""Sorted-key index from integer block coordinates to storage slots (torch, CPU or CUDA).

Block coordinates (bx, by, bz) are packed into one int64 key (21 bits per axis, offset so that
negative coordinates pack too). The index keeps the keys sorted with the slot of each, so a lookup is
one `torch.searchsorted`; new blocks get the next free slots, so storage only ever grows at its end.
"""

from __future__ import annotations

import torch
from jaxtyping import Int64
from torch import Tensor

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
COORD_LIMIT = _OFFSET - 1  # |block coordinate| must stay below this


def pack_keys(coords: Int64[Tensor, "n 3"]) -> Int64[Tensor, " n"]:
    """int64 key per block coordinate triple; order of keys = lexicographic order of (x, y, z)."""
    c = coords.to(torch.int64) + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys(keys: Int64[Tensor, " n"]) -> Int64[Tensor, "n 3"]:
    mask = (1 << _BITS) - 1
    return torch.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], dim=1) - _OFFSET


class BlockIndex:
    """Block coordinates -> slot. Slots are 0..len-1 in the order blocks were added."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.sorted_keys = torch.zeros(0, dtype=torch.int64, device=device)
        self.sorted_slots = torch.zeros(0, dtype=torch.int64, device=device)
        self.coords = torch.zeros(0, 3, dtype=torch.int64, device=device)  # [slots, 3]

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def missing(self, keys: Int64[Tensor, " n"]) -> Int64[Tensor, " m"]:
        """The distinct keys among `keys` that are not in the index yet (sorted)."""
        keys = torch.unique(keys)
        return keys[self.lookup_keys(keys) < 0]

    def add_keys(self, keys: Int64[Tensor, " m"]) -> Int64[Tensor, " m"]:
        """Add distinct keys not yet present; returns their new slots."""
        first = len(self)
        slots = torch.arange(first, first + len(keys), dtype=torch.int64, device=self.device)
        all_keys = torch.cat([self.sorted_keys, keys])
        all_slots = torch.cat([self.sorted_slots, slots])
        order = torch.argsort(all_keys)
        self.sorted_keys, self.sorted_slots = all_keys[order], all_slots[order]
        self.coords = torch.cat([self.coords, unpack_keys(keys)])
        return slots

    def lookup_keys(self, keys: Int64[Tensor, " n"]) -> Int64[Tensor, " n"]:
        """Slot per key, -1 where absent."""
        if len(self) == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp(max=len(self) - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.sorted_slots[pos], torch.full_like(keys, -1))

    def lookup(self, coords: Int64[Tensor, "n 3"]) -> Int64[Tensor, " n"]:
        """Slot per block coordinate triple, -1 where absent (also outside the packable range)."""
        inside = (coords.abs() < COORD_LIMIT).all(dim=1)
        slots = self.lookup_keys(pack_keys(torch.where(inside[:, None], coords, torch.zeros_like(coords))))
        return torch.where(inside, slots, torch.full_like(slots, -1))
