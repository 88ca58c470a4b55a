"""Per-vertex class probabilities for meshes from a TSDF that cannot carry them (open3d's legacy volume).

open3d's `ScalableTSDFVolume` stores only RGB8 or one float channel per voxel, so the open3d backend fuses
the views' class probabilities at the extracted vertices instead of at the voxels: a vertex gets the
running mean of the probabilities of the pixels it projects to (floor(u), floor(v), as the volume does) in
every view where it lies within the truncation band of the rendered surface, |(d - z) * |r|| <= sdf_trunc
with r the pixel's ray. That is the TSDF's own observation rule at the point where its level set is
evaluated (with weight 1 per observation), so it gives the same labels as fusing the channels in the
volume up to the trilinear interpolation between voxels (the torch backend does exactly that).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from jaxtyping import Float

from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import normalise_probs


def fuse_vertex_semantics(vertices: Float[np.ndarray, "v 3"], frames: Sequence[DepthFrame], sdf_trunc: float,
                          depth_trunc: float) -> Float[np.ndarray, "v c"]:
    """float [V, C] class probabilities per vertex (rows sum to 1; uniform where no view observed it)."""
    if not frames or any(f.semantics is None for f in frames):
        raise ValueError("fuse_vertex_semantics needs semantics [H, W, C] on every frame")
    num_classes = int(frames[0].semantics.shape[2])
    total = np.zeros((len(vertices), num_classes), dtype=np.float64)
    weight = np.zeros(len(vertices), dtype=np.float64)
    for frame in frames:
        depth = frame.clean_depth(depth_trunc)
        H, W = depth.shape
        R, t = frame.viewmat[:3, :3], frame.viewmat[:3, 3]
        cam = vertices @ R.T + t
        z = cam[:, 2]
        z_safe = np.where(z > 0, z, 1.0)
        K = frame.K
        u = K[0, 0] * cam[:, 0] / z_safe + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z_safe + K[1, 2]
        ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        col = np.clip(u, 0, W - 1).astype(np.int64)
        row = np.clip(v, 0, H - 1).astype(np.int64)
        d = depth[row, col]
        ray = np.sqrt(1.0 + ((col + 0.5 - K[0, 2]) / K[0, 0]) ** 2 + ((row + 0.5 - K[1, 2]) / K[1, 1]) ** 2)
        ok &= (d > 0) & (np.abs((d - z) * ray) <= sdf_trunc)
        total[ok] += frame.semantics[row[ok], col[ok]]
        weight[ok] += 1.0
    return normalise_probs(total / np.maximum(weight, 1.0)[:, None])
