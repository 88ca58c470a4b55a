"""torch.compile for the small-tensor math around the rasterizer, built once per function.

A training step is bound by the host launching many small kernels: compiling the per-surfel and per-pixel
math fuses them, forward and backward. Per-surfel functions (symbolic sizes) run compiled in renders without
gradients too (viewer, ns-eval, export: the same path as training); per-pixel ones only in training steps
(`torch.is_grad_enabled()`): the viewer renders at any resolution, and each new size of a statically compiled
function would compile again.
"""

from __future__ import annotations

from typing import Callable, Dict, Tuple

import torch

_cache: Dict[Tuple[Callable, bool], Callable] = {}


def compiled(fn: Callable, dynamic: bool) -> Callable:
    """`fn` through torch.compile (dynamic: symbolic sizes, for per-surfel functions whose counts change
    every step; static: per-pixel functions of a fixed image size)."""
    key = (fn, dynamic)
    if key not in _cache:
        if dynamic:  # parameters are specialised to their shapes by default: each anchor refinement would recompile
            torch._dynamo.config.force_parameter_static_shapes = False
        _cache[key] = torch.compile(fn, dynamic=dynamic)
    return _cache[key]


def maybe_compiled(fn: Callable, enabled: bool, dynamic: bool) -> Callable:
    """The compiled `fn` when enabled, for a dynamic `fn` always and for a static one in training steps
    (gradients on); else `fn` itself."""
    return compiled(fn, dynamic) if enabled and (dynamic or torch.is_grad_enabled()) else fn
