"""Learnable plane indicators: gravity direction n_g, floor offset d_f, ceiling offset d_c (indoor only).

Gravity is stored as an unnormalised 3-vector and normalised on use. That keeps one plain parameter
for Adam, is free of the singularities of angle parametrisations, and the normalisation removes the
radial part of every gradient, so steps only turn the direction. (A rotation of the initial vector
would need a second tensor for the reference and makes re-initialisation change two things.) The raw
vector is reset to unit length whenever an estimate is loaded.

Validity flags are buffers: a term that needs a plane stays off while its flag is False (too few
labelled points so far), and they travel with checkpoints. Each has a Python mirror that the per-step
checks read, so that asking "is the floor valid?" never waits for the GPU; the mirrors follow every
`load_estimate` and `load_state_dict`.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .frames import PlaneEstimate, planes_to_original


class PlaneIndicators(nn.Module):
    def __init__(self, has_ceiling: bool = True):
        super().__init__()
        self.has_ceiling = bool(has_ceiling)
        self.gravity_raw = nn.Parameter(torch.tensor([0.0, 0.0, 1.0]))
        self.floor_offset = nn.Parameter(torch.zeros(()))
        if self.has_ceiling:
            self.ceiling_offset = nn.Parameter(torch.zeros(()))
        else:
            self.register_parameter("ceiling_offset", None)
        self.register_buffer("valid_gravity", torch.tensor(False))
        self.register_buffer("valid_floor", torch.tensor(False))
        self.register_buffer("valid_ceiling", torch.tensor(False))
        self._valid = {"gravity": False, "floor": False, "ceiling": False}  # host mirrors of the buffers
        self.register_load_state_dict_post_hook(lambda module, _keys: module.refresh_valid_flags())

    def refresh_valid_flags(self) -> None:
        """Re-read the host mirrors from the buffers (after anything wrote the buffers directly)."""
        self._valid = {name: bool(getattr(self, f"valid_{name}")) for name in self._valid}

    @property
    def gravity_ok(self) -> bool:
        return self._valid["gravity"]

    # ------------------------------------------------------------------------------------ access
    @property
    def gravity(self) -> Tensor:
        """[3] unit up vector (differentiable w.r.t. gravity_raw)."""
        return F.normalize(self.gravity_raw, dim=0)

    def forward(self) -> Dict[str, Optional[Tensor]]:
        return {"gravity": self.gravity, "floor_offset": self.floor_offset, "ceiling_offset": self.ceiling_offset}

    @property
    def floor_ok(self) -> bool:
        return self._valid["gravity"] and self._valid["floor"]

    @property
    def ceiling_ok(self) -> bool:
        return self.has_ceiling and self._valid["gravity"] and self._valid["ceiling"]

    def valid_offsets(self) -> tuple:
        """(floor offset, ceiling offset), each None while its plane is invalid (its term is then left out)."""
        return (self.floor_offset if self.floor_ok else None, self.ceiling_offset if self.ceiling_ok else None)

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        params = [self.gravity_raw, self.floor_offset]
        if self.ceiling_offset is not None:
            params.append(self.ceiling_offset)
        return {"plane_indicators": params}

    # ------------------------------------------------------------------------------------ update
    @torch.no_grad()
    def load_estimate(self, est: PlaneEstimate) -> None:
        """Copy an estimate (same frame as the model) into the parameters in place (optimizer references
        stay valid) and set the validity flags. Unknown parts keep their values and get flagged invalid."""
        if est.gravity is not None:
            g = torch.as_tensor(np.asarray(est.gravity, dtype=np.float64), dtype=self.gravity_raw.dtype)
            self.gravity_raw.copy_(F.normalize(g, dim=0).to(self.gravity_raw.device))
        self.valid_gravity.fill_(est.gravity is not None)
        if est.floor_offset is not None:
            self.floor_offset.fill_(float(est.floor_offset))
        self.valid_floor.fill_(est.valid_floor)
        if self.has_ceiling:
            if est.ceiling_offset is not None:
                self.ceiling_offset.fill_(float(est.ceiling_offset))
            self.valid_ceiling.fill_(est.valid_ceiling)
        else:
            self.valid_ceiling.fill_(False)
        self.refresh_valid_flags()

    def to_estimate(self, source: str = "indicators") -> PlaneEstimate:
        """Current values as a PlaneEstimate in the model's (normalised) frame; invalid parts are None."""
        g = self.gravity.detach().double().cpu().numpy() if self.gravity_ok else None
        floor = float(self.floor_offset.detach()) if self.floor_ok else None
        ceiling = float(self.ceiling_offset.detach()) if self.ceiling_ok else None
        return PlaneEstimate(gravity=g, floor_offset=floor, ceiling_offset=ceiling, source=source)

    def to_original(self, transform, scale: float) -> PlaneEstimate:
        """Current planes in the original metric frame (for reports and exports)."""
        return planes_to_original(self.to_estimate(), transform, scale)
