"""Nearest-neighbour distances between point sets: scipy cKDTree, torch chunked cdist, open3d KD-tree."""

from __future__ import annotations

from typing import Literal, Optional

import numpy as np
import torch

from atlasgs_ns.fusion.tsdf_torch import resolve_device

NNBackend = Literal["scipy", "torch", "open3d"]


def nearest_distances_scipy(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    # larger leaves: 2x faster queries for points far from a planar reference (urban floaters), same result
    dist, _ = cKDTree(ref, leafsize=64).query(query, k=1, workers=-1)
    return np.asarray(dist, dtype=np.float64)


def nearest_distances_open3d(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    import open3d as o3d

    q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(query, dtype=np.float64)))
    r = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(ref, dtype=np.float64)))
    return np.asarray(q.compute_point_cloud_distance(r), dtype=np.float64)


@torch.no_grad()
def nearest_distances_torch(
    query: np.ndarray, ref: np.ndarray, device: Optional[str | torch.device] = "auto", block: Optional[int] = None
) -> np.ndarray:
    """Brute force in blocks of query x ref pairs, float64 (the |a|^2+|b|^2-2ab expansion used by
    cdist loses ~1 mm in float32 for points a few metres from the origin; in float64 it is exact
    to ~1e-7 m after centring)."""
    dev = resolve_device(device)
    if block is None:
        block = 1 << (27 if dev.type == "cuda" else 23)  # pairs per cdist call
    centre = ref.mean(axis=0)  # centring keeps float32 precise for scenes far from the origin
    q = torch.as_tensor(query - centre, dtype=torch.float64, device=dev)
    r = torch.as_tensor(ref - centre, dtype=torch.float64, device=dev)
    rows = max(1, min(len(q), block // max(1, min(len(r), 1 << 16))))
    cols = max(1, block // rows)
    out = torch.empty(len(q), dtype=torch.float64, device=dev)
    for i in range(0, len(q), rows):
        qi = q[i : i + rows]
        best = torch.full((len(qi),), float("inf"), dtype=torch.float64, device=dev)
        for j in range(0, len(r), cols):
            dmat = torch.cdist(qi, r[j : j + cols], compute_mode="use_mm_for_euclid_dist")
            best = torch.minimum(best, dmat.min(dim=1).values)
        out[i : i + rows] = best
    return out.cpu().numpy().astype(np.float64)


def nearest_distances(
    query: np.ndarray, ref: np.ndarray, backend: NNBackend = "scipy", device: Optional[str | torch.device] = "auto"
) -> np.ndarray:
    """float [N]: distance from each query point [N, 3] to its nearest point of ref [M, 3]."""
    if len(ref) == 0:
        raise ValueError("nearest_distances: the reference point set is empty")
    if len(query) == 0:
        return np.zeros(0, dtype=np.float64)
    if backend == "scipy":
        return nearest_distances_scipy(query, ref)
    if backend == "torch":
        return nearest_distances_torch(query, ref, device=device)
    if backend == "open3d":
        return nearest_distances_open3d(query, ref)
    raise ValueError(f"unknown nearest-neighbour backend {backend!r}; expected 'scipy', 'torch' or 'open3d'")
