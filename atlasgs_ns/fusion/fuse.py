"""`fuse_tsdf`: one entry point over the open3d and torch TSDF backends, plus clean-up."""

from __future__ import annotations

import logging
from typing import Literal, Optional, Sequence

import torch

from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.postprocess import CropBox, crop_mesh, parse_crop_box, remove_small_components
from atlasgs_ns.fusion.tsdf_open3d import fuse_tsdf_open3d, open3d_available, open3d_tsdf_works, open3d_version
from atlasgs_ns.fusion.tsdf_torch import fuse_tsdf_torch

logger = logging.getLogger(__name__)

FusionBackend = Literal["open3d", "torch", "auto"]


def choose_fusion_backend(backend: FusionBackend) -> Literal["open3d", "torch"]:
    """'auto' picks torch when CUDA is available, else open3d if it imports and is not a release with a
    broken TSDF (open3d 0.20.0), else torch on the CPU."""
    if backend == "auto":
        if torch.cuda.is_available() or not open3d_available():
            return "torch"
        version = open3d_version()
        if not open3d_tsdf_works(version):
            logger.warning("open3d %s has a broken TSDF volume (empty meshes): fusing with the torch backend",
                           version)
            return "torch"
        return "open3d"
    if backend == "open3d" and not open3d_available():
        raise ImportError("TSDF backend 'open3d' requested but open3d does not import; use backend='torch'")
    if backend not in ("open3d", "torch"):
        raise ValueError(f"unknown TSDF backend {backend!r}; expected 'open3d', 'torch' or 'auto'")
    return backend


def fuse_tsdf(
    frames: Sequence[DepthFrame],
    voxel_size: float = 0.01,
    sdf_trunc: Optional[float] = None,
    depth_trunc: float = 10.0,
    backend: FusionBackend = "auto",
    device: Optional[str | torch.device] = "auto",
    crop_box: Optional[CropBox] = None,
    min_cluster_triangles: int = 0,
    progress: bool = True,
    max_blocks: Optional[int] = None,
) -> TriangleMesh:
    """Fuse metric depth frames into a triangle mesh in the frames' world frame.

    voxel_size: metres; sdf_trunc: truncation in metres (default 5 voxels); depth_trunc: depth
    beyond this (metres) is ignored; device: torch backend only ('auto' = CUDA if available);
    crop_box: ((xmin, ymin, zmin), (xmax, ymax, zmax)) keeps faces inside it (the torch backend
    also allocates only the blocks that meet it); min_cluster_triangles: drop connected components with fewer faces;
    max_blocks: torch backend's limit on allocated 8^3 voxel blocks (default: half the free device and host
    memory).
    """
    if len(frames) == 0:
        raise ValueError("fuse_tsdf needs at least one DepthFrame")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    sdf_trunc = 5.0 * voxel_size if sdf_trunc is None else float(sdf_trunc)
    if sdf_trunc <= 0:
        raise ValueError(f"sdf_trunc must be positive, got {sdf_trunc}")
    if depth_trunc <= 0:
        raise ValueError(f"depth_trunc must be positive, got {depth_trunc}")
    parse_crop_box(crop_box)
    chosen = choose_fusion_backend(backend)
    if chosen == "open3d":
        mesh = fuse_tsdf_open3d(frames, voxel_size, sdf_trunc, depth_trunc, progress=progress)
    else:
        mesh = fuse_tsdf_torch(
            frames, voxel_size, sdf_trunc, depth_trunc, device=device, crop_box=crop_box, progress=progress,
            max_blocks=max_blocks,
        )
    if crop_box is not None:
        mesh = crop_mesh(mesh, crop_box)
    mesh = remove_small_components(mesh, min_cluster_triangles)
    if mesh.is_empty():
        logger.warning("TSDF fusion (%s) produced an empty mesh from %d frames", chosen, len(frames))
    return mesh
