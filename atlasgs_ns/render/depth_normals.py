"""Surface normals from a depth map (pure torch, both backends)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from .projection import pixel_grid


def depth_to_points(depth: Float[Tensor, "H W 1"], K: Float[Tensor, "3 3"]) -> Float[Tensor, "H W 3"]:
    """Back-project z-depth at pixel centres (x + 0.5, y + 0.5) to camera-frame points."""
    H, W = depth.shape[:2]
    P = pixel_grid(H, W, depth)
    x = (P[..., 0] - K[0, 2]) / K[0, 0]
    y = (P[..., 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1) * depth


def normals_from_depth(depth: Float[Tensor, "H W 1"], K: Float[Tensor, "3 3"]) -> Float[Tensor, "H W 3"]:
    """Camera-frame unit normals facing the camera, from central differences of the points.

    n = normalize((X[y+1] - X[y-1]) x (X[x+1] - X[x-1])); zero on the 1-pixel border and wherever
    one of the four neighbours has depth 0 (no surface). Same as gsplat.utils.depth_to_normal in
    the camera frame.
    """
    X = depth_to_points(depth, K)
    d_row = X[2:, 1:-1] - X[:-2, 1:-1]
    d_col = X[1:-1, 2:] - X[1:-1, :-2]
    n = F.normalize(torch.cross(d_row, d_col, dim=-1), dim=-1)
    z = depth[..., 0]
    ok = (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0) & (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0)
    n = torch.where(ok[..., None], n, torch.zeros_like(n))
    return F.pad(n, (0, 0, 1, 1, 1, 1))
