"""Anchor densification as a strategy object, in the manner of gsplat's `strategy/` (one dataclass that is
both the configuration and the code; its mutable state lives in a separate object the model holds).

A training step calls, in order:
- `initialize_state(num_anchors, k)` once (and again after a checkpoint resized the anchors);
- `step_pre_backward(state, step, info)` from the training forward pass: hands over what the
  post-backward step needs (the decoded surfels and the render whose `means2d.grad` the backward fills);
- `step_post_backward(params, optimizers, state, step, voxel_size)` after the optimizer step: accumulates
  the growth statistics of that pass and, every `interval` steps, grows and prunes anchors (all ranks alike).
The refinement itself (candidates, pruning, statistics bookkeeping) is model/anchor_growth.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, NamedTuple, Optional

import torch
from jaxtyping import Float
from torch import Tensor, nn

from atlasgs_ns.engine import distributed
from atlasgs_ns.render.device_values import small_constant
from atlasgs_ns.model.anchor_field import Surfels
from atlasgs_ns.model.anchor_growth import AnchorStatistics, refine_anchors
from atlasgs_ns.render.types import SurfelRenderOutput


class GrowthPass(NamedTuple):
    """What one training pass leaves for the post-backward step."""

    surfels: Surfels
    render: SurfelRenderOutput


@dataclass
class GrowthState:
    """The strategy's mutable state: statistics since the last refinement, the pass awaiting its backward,
    and running totals (for logs and tests)."""

    stats: AnchorStatistics
    pending: Optional[GrowthPass] = None
    totals: Dict[str, int] = field(default_factory=lambda: {"grown": 0, "pruned": 0, "refinements": 0})


@dataclass
class GrowthStrategy:
    """Scaffold-GS multi-level anchor growing and pruning (paper appendix thresholds)."""

    start_step: int = 1500
    stop_step: int = 20000
    interval: int = 100
    grad_threshold: float = 2e-4
    """Threshold on the mean screen-space gradient norm (in NDC-like units: pixels / (0.5 * image size))."""
    min_opacity: float = 0.005
    levels: int = 3
    level_size_factor: int = 4
    """Level i grows anchors on a grid of voxel * factor^(levels-1-i), with threshold * 2^i."""
    min_visible_fraction: float = 0.4
    """A slot or anchor is judged once it was in view in at least fraction * interval steps (Scaffold-GS:
    0.8 * 0.5 of its check interval). Statistics of rows not yet judged keep accumulating across
    refinements, so surfels seen from few views are judged too, just later."""
    max_anchors: int = 2_000_000

    def initialize_state(self, num_anchors: int, k: int, device="cpu") -> GrowthState:
        return GrowthState(AnchorStatistics(num_anchors, k, device))

    def step_pre_backward(self, state: GrowthState, step: int, info: GrowthPass) -> None:
        """Keeps the training pass until its backward has run (its `render.means2d.grad` is the signal)."""
        state.pending = info

    def active(self, step: int) -> bool:
        """Whether statistics are still gathered at `step` (growth stops at stop_step; pruning with it)."""
        return step < self.stop_step or step <= self.start_step

    @torch.no_grad()
    def step_post_backward(self, params: nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer],
                           state: GrowthState, step: int, voxel_size: float) -> Optional[Dict[str, int]]:
        """Accumulates the pending pass's statistics and refines when due; returns the refinement's counts
        (None when no refinement ran)."""
        info, state.pending = state.pending, None
        if info is None or not self.active(step):
            return None
        anchors = params["anchors"]
        stats = state.stats
        if stats.grad_sum.device != anchors.device or stats.anchor_count.numel() != anchors.shape[0]:
            stats.reset(anchors.shape[0], anchors.device)
        grad = info.render.means2d.grad
        if grad is not None:
            self._accumulate(stats, info, grad, anchors.shape[0])
        if step < self.start_step or step % self.interval != 0 or stats.steps == 0:
            return None
        scaling = torch.exp(params["scaling"][:, :3])
        positions = (anchors[:, None, :] + params["offsets"] * scaling[:, None, :]).reshape(-1, 3)
        distributed.sum_over_ranks_([stats.grad_sum, stats.slot_count, stats.anchor_count, stats.opacity_sum])
        result = refine_anchors(params, optimizers, stats, positions, voxel_size, self, grow=step < self.stop_step)
        distributed.check_same_shapes(list(params.items()), f"anchor refinement at step {step}")
        distributed.broadcast_(list(params.values()))
        state.totals["grown"] += result["grown"]
        state.totals["pruned"] += result["pruned"]
        state.totals["refinements"] += 1
        return result

    @staticmethod
    def _accumulate(stats: AnchorStatistics, info: GrowthPass, grad: Float[Tensor, "N 2"], num_anchors: int) -> None:
        surfels, render = info
        height, width = render.alpha.shape[:2]
        # NDC units, as the 2e-4 threshold of Scaffold-GS expects
        grad_norm = (grad * small_constant([width / 2.0, height / 2.0], grad)).norm(dim=-1)
        anchor_ids = surfels.decoded_anchor_ids
        max_opacity = torch.full((num_anchors,), -1.0, device=grad.device)
        max_opacity.scatter_reduce_(0, surfels.anchor_index, surfels.opacities.detach(), reduce="amax")
        stats.accumulate(surfels.slot_index, grad_norm, render.visible, anchor_ids, max_opacity[anchor_ids])
