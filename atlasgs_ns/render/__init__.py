"""Surfel (2D Gaussian) rasterizer: one interface, gsplat CUDA and pure-torch backends."""

from .config import RasterizerConfig
from .interface import rasterize_surfels
from .types import SurfelCamera, SurfelRenderOutput

__all__ = ["rasterize_surfels", "RasterizerConfig", "SurfelCamera", "SurfelRenderOutput"]
