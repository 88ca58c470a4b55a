"""Voxelising points into unique anchor positions."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def voxel_keys(points: Float[Tensor, "N 3"], voxel_size: float) -> Tensor:
    """[N,3] integer voxel coordinates of each point."""
    return torch.floor(points / voxel_size).long()


def unique_voxel_centres(points: Float[Tensor, "N 3"], voxel_size: float) -> Float[Tensor, "M 3"]:
    """Centres of the distinct voxels that contain at least one point (sorted, deterministic)."""
    if points.numel() == 0:
        return points.new_zeros((0, 3))
    keys = torch.unique(voxel_keys(points, voxel_size), dim=0)
    return (keys.to(points.dtype) + 0.5) * voxel_size


def occupied_mask(
    candidates: Float[Tensor, "N 3"], existing: Float[Tensor, "M 3"], voxel_size: float
) -> Tensor:
    """[N] bool: True where a candidate's voxel already holds an existing point."""
    if existing.numel() == 0 or candidates.numel() == 0:
        return torch.zeros(candidates.shape[0], dtype=torch.bool, device=candidates.device)
    cand = voxel_keys(candidates, voxel_size)
    have = voxel_keys(existing, voxel_size)
    lo = torch.minimum(cand.min(0).values, have.min(0).values)
    span = torch.maximum(cand.max(0).values, have.max(0).values) - lo + 1
    def flat(keys: Tensor) -> Tensor:
        k = keys - lo
        return (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
    return torch.isin(flat(cand), flat(have))
