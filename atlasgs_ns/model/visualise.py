"""Colour maps for the viewer and for logged images."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

# other, wall, floor, ceiling
CLASS_COLORS = ((0.55, 0.55, 0.55), (0.25, 0.45, 0.85), (0.90, 0.55, 0.20), (0.30, 0.75, 0.40))


def semantic_colormap(probs: Float[Tensor, "H W C"], alpha: Float[Tensor, "H W 1"]) -> Float[Tensor, "H W 3"]:
    """Argmax class colour, faded to black where nothing was rendered."""
    palette = torch.tensor(CLASS_COLORS, device=probs.device, dtype=probs.dtype)
    return palette[probs.argmax(-1)] * alpha.clamp(0.0, 1.0)
