"""Anchor growing and pruning (the Scaffold-GS multi-level scheme, paper appendix thresholds); driven by
model/growth_strategy.py, whose GrowthStrategy holds the thresholds (`GrowthThresholds` here).

Statistics are accumulated per surfel slot (anchor * K + k) and per anchor between refinements:
- the screen-space positional gradient norm of each rendered surfel (densification signal);
- the largest decoded opacity of each anchor's K surfels, averaged over the steps it was in view
  (pruning signal: an anchor goes when all its K surfels stayed below the threshold on average).
"""

from __future__ import annotations

from typing import Dict, Protocol, Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from atlasgs_ns.model.anchor_field import new_anchor_rows
from atlasgs_ns.model.optimizer_ops import append_rows, keep_rows
from atlasgs_ns.model.voxel_grid import occupied_mask, voxel_keys


class GrowthThresholds(Protocol):
    """What these functions read of their configuration (the strategy passes itself)."""

    grad_threshold: float
    interval: int
    min_opacity: float
    levels: int
    level_size_factor: int
    min_visible_fraction: float
    max_anchors: int


class AnchorStatistics:
    def __init__(self, num_anchors: int, k: int, device):
        self.k = k
        self.reset(num_anchors, device)

    def reset(self, num_anchors: int, device) -> None:
        self.grad_sum = torch.zeros(num_anchors * self.k, device=device)
        self.slot_count = torch.zeros(num_anchors * self.k, device=device)
        self.anchor_count = torch.zeros(num_anchors, device=device)
        self.opacity_sum = torch.zeros(num_anchors, device=device)
        self.steps = 0

    @torch.no_grad()
    def accumulate(self, slot_index: Int[Tensor, "N"], grad_norm: Float[Tensor, "N"], visible: Tensor,
                   anchor_ids_in_view: Int[Tensor, "V"], anchor_max_opacity: Float[Tensor, "V"]) -> None:
        """One training step's statistics. `visible` [N] marks surfels that reached the image."""
        seen = visible.to(grad_norm.dtype)  # a weight, not a boolean index: no wait for the GPU
        self.grad_sum.index_add_(0, slot_index, grad_norm * seen)
        self.slot_count.index_add_(0, slot_index, seen)
        self.anchor_count.index_add_(0, anchor_ids_in_view, torch.ones_like(anchor_max_opacity))
        self.opacity_sum.index_add_(0, anchor_ids_in_view, anchor_max_opacity.clamp_min(0.0))
        self.steps += 1

    @torch.no_grad()
    def restart_judged(self, judged_slots: Tensor, judged_anchors: Tensor, keep: Tensor, grown: int) -> None:
        """Zeroes judged rows, then follows the anchor edit: `grown` new anchors appended, rows `keep` kept."""
        self.grad_sum[judged_slots] = 0.0
        self.slot_count[judged_slots] = 0.0
        self.anchor_count[judged_anchors] = 0.0
        self.opacity_sum[judged_anchors] = 0.0

        def edit(values: Tensor, per_anchor: int) -> Tensor:
            rows = values.view(-1, per_anchor)
            rows = torch.cat([rows, rows.new_zeros((grown, per_anchor))], 0)[keep]
            return rows.reshape(-1)

        self.grad_sum, self.slot_count = edit(self.grad_sum, self.k), edit(self.slot_count, self.k)
        self.anchor_count, self.opacity_sum = edit(self.anchor_count, 1), edit(self.opacity_sum, 1)
        self.steps = 0


def min_visible_count(config: GrowthThresholds) -> float:
    return max(1.0, config.min_visible_fraction * config.interval)


@torch.no_grad()
def grow_candidates(params: nn.ParameterDict, stats: AnchorStatistics, surfel_positions: Float[Tensor, "AK 3"],
                    voxel_size: float, config: GrowthThresholds) -> Tuple[Tensor, Tensor, Tensor]:
    """New anchor positions [B,3], the index of the anchor each grows from [B] and the cell size of the
    level that grew it [B] (its initial scaling, as in Scaffold-GS: coarse cells start with large surfels)."""
    min_count = min_visible_count(config)
    mean_grad = stats.grad_sum / stats.slot_count.clamp_min(1.0)
    eligible = stats.slot_count >= min_count
    existing = params["anchors"].data
    new_positions, parents, sizes = [], [], []
    for level in range(config.levels):
        size = voxel_size * config.level_size_factor ** (config.levels - 1 - level)
        threshold = config.grad_threshold * 2**level
        chosen = torch.nonzero(eligible & (mean_grad >= threshold)).squeeze(-1)
        if chosen.numel() == 0:
            continue
        positions = surfel_positions[chosen]
        keys, first = _unique_first(voxel_keys(positions, size))
        centres = (keys.float() + 0.5) * size
        taken = occupied_mask(centres, torch.cat([existing] + new_positions, 0), size)
        new_positions.append(centres[~taken])
        parents.append((chosen[first] // stats.k)[~taken])
        sizes.append(torch.full((int((~taken).sum()),), size, device=existing.device))
    if not new_positions:
        empty = existing.new_zeros((0, 3))
        return empty, torch.zeros(0, dtype=torch.long, device=existing.device), existing.new_zeros(0)
    return torch.cat(new_positions, 0), torch.cat(parents, 0), torch.cat(sizes, 0)


def _unique_first(keys: Tensor) -> Tuple[Tensor, Tensor]:
    """Unique rows of `keys` and the index of the first occurrence of each."""
    unique, inverse = torch.unique(keys, dim=0, return_inverse=True)
    order = torch.arange(inverse.numel(), device=keys.device)
    first = torch.full((unique.shape[0],), inverse.numel(), dtype=torch.long, device=keys.device)
    first.scatter_reduce_(0, inverse, order, reduce="amin")
    return unique, first


@torch.no_grad()
def prune_mask(stats: AnchorStatistics, config: GrowthThresholds) -> Tensor:
    """[A] True for anchors to remove: seen often enough and all K opacities below the threshold."""
    judged = stats.anchor_count >= min_visible_count(config)
    mean_max_opacity = stats.opacity_sum / stats.anchor_count.clamp_min(1.0)
    return judged & (mean_max_opacity < config.min_opacity)


@torch.no_grad()
def refine_anchors(params: nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer], stats: AnchorStatistics,
                   surfel_positions: Float[Tensor, "AK 3"], voxel_size: float, config: GrowthThresholds,
                   grow: bool) -> Dict[str, int]:
    """Grows (if `grow`) then prunes anchors in place; returns counts.

    Statistics of the judged slots and anchors restart from zero; the others keep accumulating."""
    min_count = min_visible_count(config)
    judged_slots = stats.slot_count >= min_count
    judged_anchors = stats.anchor_count >= min_count
    grown = 0
    if grow:
        positions, parents, sizes = grow_candidates(params, stats, surfel_positions, voxel_size, config)
        room = max(0, config.max_anchors - params["anchors"].shape[0])
        positions, parents, sizes = positions[:room], parents[:room], sizes[:room]
        if positions.shape[0] > 0:
            rows = new_anchor_rows(positions, params, sizes)  # the scaling of the level cell that grew them
            rows["geometry_features"] = params["geometry_features"].data[parents].clone()
            rows["semantic_features"] = params["semantic_features"].data[parents].clone()
            append_rows(params, optimizers, rows)
            grown = positions.shape[0]
    remove = prune_mask(stats, config)
    remove = torch.cat([remove, remove.new_zeros(grown)])  # new anchors are never pruned at birth
    if remove.all():
        remove[:] = False  # never delete the whole scene
    pruned = int(remove.sum())
    if pruned:
        keep_rows(params, optimizers, ~remove)
    stats.restart_judged(judged_slots, judged_anchors, keep=~remove, grown=grown)
    return {"grown": grown, "pruned": pruned, "anchors": int(params["anchors"].shape[0])}


def __getattr__(name: str):
    """Run configs (config.yml) written before the strategy refactor name its class GrowthConfig here."""
    if name == "GrowthConfig":
        from atlasgs_ns.model.growth_strategy import GrowthStrategy

        return GrowthStrategy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
