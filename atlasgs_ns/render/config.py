"""`RasterizerConfig`: every option of `rasterize_surfels` beyond the surfels and the camera, in one type."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Backend = Literal["auto", "gsplat", "torch"]
DEFAULT_MAX_PAIRS = 1 << 21  # (pixel, surfel) pairs per step of the torch rasterizer's dense candidate test


@dataclass
class RasterizerConfig:
    """How surfels are rasterized: one value handed whole to `rasterize_surfels`; each backend reads the
    fields it has (the others do not change its result)."""

    backend: Backend = "auto"
    """'auto' follows the tensors: gsplat on CUDA (if importable), the bundled pure-torch rasterizer elsewhere."""
    semantic_pass: Literal["separate", "merged"] = "merged"
    """gsplat: "merged" carries the detached features' gradient in the main pass (one backward instead of
    two; same values and gradients, parity-checked by benchmarks/rasterizer_parity.py); "separate" runs a
    second pass for them."""
    compile: bool = False
    """torch.compile the small-tensor math of a training step: around the rasterizer kernels (gsplat's
    ray-transform and channel preparation, both backends' per-pixel finish) and, in the model, the frustum
    selection, decoding, structure terms and image-space losses. Renders without gradients (viewer, evaluation,
    export) run the per-surfel functions compiled too and the per-pixel ones eagerly, so that no resolution
    triggers a compile. Costs compile time at the first steps and the first render; needs a C++/Triton
    toolchain."""
    radius_clip: float = 0.0
    """Skip surfels whose screen radius (pixels) is at most this (both backends)."""
    chunk: int = 64
    """torch: surfels per tile and compositing step (memory against Python overhead; same result)."""
    composite: Literal["fused", "autograd"] = "fused"
    """torch: the fused compositing kernel with a hand-written backward, or plain autograd (slow; tests)."""
    max_pairs: int = DEFAULT_MAX_PAIRS
    """torch: (pixel, surfel) pairs per step of the fused kernel's dense candidate test."""
