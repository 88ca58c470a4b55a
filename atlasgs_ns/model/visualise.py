"""Colour maps for the viewer and for logged images."""

from __future__ import annotations

from typing import Dict, Tuple

import torch
from jaxtyping import Float
from torch import Tensor

# other, wall, floor, ceiling
CLASS_COLORS = ((0.55, 0.55, 0.55), (0.25, 0.45, 0.85), (0.90, 0.55, 0.20), (0.30, 0.75, 0.40))


_PALETTES: Dict[Tuple[torch.device, torch.dtype], Tensor] = {}


def _palette(like: Tensor) -> Float[Tensor, "C 3"]:
    """CLASS_COLORS on `like`'s device and dtype, copied there once (a copy per frame would wait for the GPU)."""
    key = (like.device, like.dtype)
    if key not in _PALETTES:
        _PALETTES[key] = torch.tensor(CLASS_COLORS, device=like.device, dtype=like.dtype)
    return _PALETTES[key]


def semantic_colormap(probs: Float[Tensor, "H W C"], alpha: Float[Tensor, "H W 1"]) -> Float[Tensor, "H W 3"]:
    """Argmax class colour, faded to black where nothing was rendered."""
    return _palette(probs)[probs.argmax(-1)] * alpha.clamp(0.0, 1.0)
