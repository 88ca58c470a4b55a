"""Adam for the atlasgs parameter groups: fused into one kernel per group on CUDA.

nerfstudio keeps one optimizer per parameter group (nine for atlasgs); the default multi-tensor Adam
launches about ten kernels per group and step, the fused one a single kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from nerfstudio.engine.optimizers import AdamOptimizerConfig


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    fused: bool = True
    """Fused Adam when every parameter of the group is a CUDA tensor; the default implementation otherwise."""

    def setup(self, params) -> torch.optim.Optimizer:
        params = list(params)
        kwargs = {"lr": self.lr, "eps": self.eps, "weight_decay": self.weight_decay}
        if self.fused and params and all(p.is_cuda for p in params):
            kwargs["fused"] = True
        return torch.optim.Adam(params, **kwargs)
