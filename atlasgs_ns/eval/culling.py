"""Visibility culling of surface samples against the cameras and the GT mesh's rendered depth.

Rule (applied to points sampled on a mesh, not to its vertices): a point p is kept when for at
least one camera c, with p_c = viewmat_c @ p,
  1. z = p_c.z > 1e-4 (in front of the camera),
  2. its projection (u, v) = (fx x/z + cx, fy y/z + cy) lies in [0, W) x [0, H), and
  3. z <= D_c[floor(v), floor(u)] + depth_tolerance, where D_c is the GT mesh's z-depth rendered
     through that pixel's centre (+inf where the GT mesh is not hit, so such points pass), and
  4. z <= max_depth (when given: far surface, which a rendered pixel covers coarsely, is not scored).
This is the MonoSDF / ManhattanSDF / neural-SLAM-eval face culling in the limit of an infinitely
subdivided mesh (they subdivide the mesh before culling vertices); culling samples makes the
result independent of how coarsely either mesh is triangulated.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from atlasgs_ns.eval.depth_render import NEAR, PinholeCamera
from atlasgs_ns.fusion.tsdf_torch import resolve_device


@torch.no_grad()
def visible_mask(
    points: np.ndarray,
    cameras: Sequence[PinholeCamera],
    gt_depths: Sequence[np.ndarray],
    depth_tolerance: float,
    device: Optional[str | torch.device] = "cpu",
    chunk: int = 1 << 21,
    max_depth: Optional[float] = None,
) -> np.ndarray:
    """bool [N]: which points [N, 3] pass the rule above for some camera."""
    dev = resolve_device(device)
    if len(cameras) != len(gt_depths):
        raise ValueError(f"{len(cameras)} cameras but {len(gt_depths)} depth maps")
    if max_depth is not None and not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    far = float("inf") if max_depth is None else float(max_depth)
    keep = np.zeros(len(points), dtype=bool)
    for start in range(0, len(points), chunk):
        p = torch.as_tensor(points[start : start + chunk], dtype=torch.float64, device=dev)
        seen = torch.zeros(len(p), dtype=torch.bool, device=dev)
        for cam, depth in zip(cameras, gt_depths):
            R = torch.as_tensor(cam.viewmat[:3, :3], dtype=torch.float64, device=dev)
            t = torch.as_tensor(cam.viewmat[:3, 3], dtype=torch.float64, device=dev)
            pc = p @ R.T + t
            z = pc[:, 2]
            zs = torch.where(z > NEAR, z, torch.ones_like(z))
            u = cam.K[0, 0] * pc[:, 0] / zs + cam.K[0, 2]
            v = cam.K[1, 1] * pc[:, 1] / zs + cam.K[1, 2]
            inside = (z > NEAR) & (z <= far) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            d = torch.as_tensor(depth, dtype=torch.float64, device=dev).reshape(-1)
            pix = v.clamp(0, cam.height - 1).long() * cam.width + u.clamp(0, cam.width - 1).long()
            seen |= inside & (z <= d[pix] + depth_tolerance)
        keep[start : start + len(p)] = seen.cpu().numpy()
    return keep
