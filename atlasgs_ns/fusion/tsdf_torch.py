"""TSDF fusion in pure torch (CPU or CUDA, no open3d): a block-sparse volume, then marching cubes.

Voxel blocks are allocated only around the depth samples (`block_tsdf.BlockTSDFVolume`, which also holds
the integration rules: those of open3d's legacy `ScalableTSDFVolume`), so memory and time grow with the
observed surface, not with its bounding box. The mesh comes from scikit-image's marching cubes over the
allocated blocks (`block_mesh.extract_block_mesh`); a triangle is kept only when all 8 corners of its
cell were observed, as in open3d.
"""

from __future__ import annotations

import logging
from typing import Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from atlasgs_ns.fusion.block_index import unpack_keys
from atlasgs_ns.fusion.block_mesh import extract_block_mesh
from atlasgs_ns.fusion.block_tsdf import BlockTSDFVolume, block_bytes
from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import TriangleMesh, normalise_probs
from atlasgs_ns.fusion.postprocess import parse_crop_box

logger = logging.getLogger(__name__)


def resolve_device(device: Optional[str | torch.device]) -> torch.device:
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def fused_bounds(
    frames: Sequence[DepthFrame], depth_trunc: float, pad: float, crop_box=None
) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(lo [3], hi [3]) box of all valid back-projected depth padded by `pad`, clipped to crop_box.

    None when no frame has valid depth (or the crop box misses all of it).
    """
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for frame in frames:
        pts = frame.backproject(depth_trunc)
        if len(pts):
            lo = np.minimum(lo, pts.min(axis=0))
            hi = np.maximum(hi, pts.max(axis=0))
    if not np.all(np.isfinite(lo)):
        return None
    lo, hi = lo - pad, hi + pad
    box = parse_crop_box(crop_box)
    if box is not None:
        lo, hi = np.maximum(lo, box[0]), np.minimum(hi, box[1])
        if not np.all(lo < hi):
            return None
    return lo, hi


def robust_depth_box(
    frames: Sequence[DepthFrame], depth_trunc: float, margin: float, percentile: float = 0.5, every: int = 16
) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Box of the back-projected depth between the `percentile` and 100 - `percentile` per axis, grown by
    `margin`: what the views see, without the few far floaters that would add blocks (and faces) far from the scene.
    Every `every`-th valid pixel is used. None without valid depth."""
    samples = [pts for pts in (frame.backproject(depth_trunc, every) for frame in frames) if len(pts)]
    if not samples:
        return None
    pts = np.concatenate(samples, 0)
    lo = np.percentile(pts, percentile, axis=0) - margin
    hi = np.percentile(pts, 100.0 - percentile, axis=0) + margin
    return lo, hi


# Host bytes per allocated block beyond its storage: the extracted mesh (about 100 faces and their
# vertices per block that the surface crosses, float64 with colours) and the extraction temporaries.
HOST_MESH_BYTES_PER_BLOCK = 8192


def available_host_bytes() -> int:
    """Host memory available to new allocations (psutil, a nerfstudio dependency)."""
    import psutil

    return int(psutil.virtual_memory().available)


def default_max_blocks(device: torch.device, feature_dim: int, block_size: int = 8,
                       host_bytes: Optional[int] = None, device_bytes: Optional[int] = None) -> int:
    """Most voxel blocks that fit in half the free memory of the host and, on CUDA, of the device.

    On the CPU a block costs its storage plus the mesh it yields; on CUDA the storage is on the device and
    only the mesh on the host. host_bytes / device_bytes override the measured free memory (tests).
    """
    storage = block_bytes(block_size, feature_dim)
    host = available_host_bytes() if host_bytes is None else host_bytes
    if device_bytes is None and device.type == "cuda":
        device_bytes = torch.cuda.mem_get_info(device)[0]
    if device_bytes is None:  # storage on the host
        return int(host // 2 // (storage + HOST_MESH_BYTES_PER_BLOCK))
    return int(min(host // 2 // HOST_MESH_BYTES_PER_BLOCK, device_bytes // 2 // storage))


def _band_keys(volume: BlockTSDFVolume, frames: Sequence[DepthFrame], depth_trunc: float, crop_box,
               progress: bool) -> torch.Tensor:
    """Distinct keys of the blocks within the truncation band of any frame (and meeting the crop box)."""
    keys = torch.zeros(0, dtype=torch.int64, device=volume.device)
    pending: list[torch.Tensor] = []
    for frame in tqdm(frames, desc="TSDF blocks", disable=not progress, leave=False):
        pending.append(volume.band_keys(frame, depth_trunc))
        if sum(len(p) for p in pending) > 4 * max(len(keys), 1 << 16):  # merge now and then: bounded memory
            keys, pending = torch.unique(torch.cat([keys, *pending])), []
    keys = torch.unique(torch.cat([keys, *pending]))
    box = parse_crop_box(crop_box)
    if box is not None and len(keys):
        lo = unpack_keys(keys).double() * volume.block_length
        inside = torch.ones(len(keys), dtype=torch.bool, device=keys.device)
        for a in range(3):
            inside &= (lo[:, a] + volume.block_length > box[0][a]) & (lo[:, a] < box[1][a])
        keys = keys[inside]
    return keys


def build_block_volume(
    frames: Sequence[DepthFrame],
    voxel_size: float,
    sdf_trunc: float,
    depth_trunc: float,
    device: Optional[str | torch.device] = "auto",
    crop_box=None,
    progress: bool = True,
    max_blocks: Optional[int] = None,
    block_size: int = 8,
) -> BlockTSDFVolume:
    """Allocate the blocks of the truncation band of all frames, then integrate every frame (colour as a
    3-channel feature when every frame has rgb, then the C class probabilities when every frame has semantics).

    Raises ValueError, before integrating anything, when the band needs more than `max_blocks` voxel
    blocks (default: what fits in half the free device and host memory, `default_max_blocks`).
    """
    dev = resolve_device(device)
    with_color = all(f.rgb is not None for f in frames)
    num_classes = semantic_channels(frames)
    feature_dim = (3 if with_color else 0) + num_classes
    limit_source = "given"
    if max_blocks is None:
        max_blocks, limit_source = default_max_blocks(dev, feature_dim, block_size), "half the free memory"
    volume = BlockTSDFVolume(voxel_size, sdf_trunc, feature_dim, dev, block_size, class_channels=num_classes)
    keys = _band_keys(volume, frames, depth_trunc, crop_box, progress)
    n = len(keys)
    if n > max_blocks:
        gb = n * block_bytes(block_size, feature_dim) / 1e9
        raise ValueError(
            f"TSDF needs {n} voxel blocks of {block_size}^3 ({n * block_size**3:.3g} voxels, {gb:.2f} GB) for the "
            f"surface band of {len(frames)} views at voxel_size {voxel_size}, which exceeds max_blocks={max_blocks} "
            f"({limit_source}); use a larger voxel_size, a crop_box, a smaller depth_trunc or, where memory "
            "allows, a larger max_blocks (ns-export atlasgs-mesh --max-blocks)"
        )
    volume.allocate(keys)
    del keys
    for frame in tqdm(frames, desc=f"TSDF fusion (torch, {dev.type})", disable=not progress, leave=False):
        parts = ([frame.rgb] if with_color else []) + ([frame.semantics] if num_classes else [])
        features = torch.from_numpy(np.ascontiguousarray(np.concatenate(parts, axis=2))) if parts else None
        volume.integrate(frame, depth_trunc, features)
    return volume


def semantic_channels(frames: Sequence[DepthFrame]) -> int:
    """C when every frame carries [H, W, C] class probabilities (same C), else 0."""
    if not frames or any(f.semantics is None for f in frames):
        return 0
    counts = {int(f.semantics.shape[2]) for f in frames}
    if len(counts) != 1:
        raise ValueError(f"frames carry different numbers of semantic classes: {sorted(counts)}")
    return counts.pop()


def volume_mesh(volume: BlockTSDFVolume) -> TriangleMesh:
    """The volume's zero level set as a mesh; the colour feature channels become vertex colours and the
    class channels (renormalised) vertex class probabilities."""
    verts, faces, features = extract_block_mesh(volume)
    n_class = volume.class_channels
    n_color = volume.feature_dim - n_class
    colors = None if features is None or n_color == 0 else np.clip(features[:, :n_color], 0.0, 1.0)
    probs = None
    if features is not None and n_class:
        probs = normalise_probs(features[:, n_color:n_color + n_class])
    return TriangleMesh(verts, faces, colors, probs)


def fuse_tsdf_torch(
    frames: Sequence[DepthFrame],
    voxel_size: float,
    sdf_trunc: float,
    depth_trunc: float,
    device: Optional[str | torch.device] = "auto",
    crop_box=None,
    progress: bool = True,
    max_blocks: Optional[int] = None,
    block_size: int = 8,
) -> TriangleMesh:
    """Fuse depth frames into a mesh with the block-sparse torch TSDF (`build_block_volume`, `volume_mesh`)."""
    volume = build_block_volume(frames, voxel_size, sdf_trunc, depth_trunc, device, crop_box, progress,
                                max_blocks, block_size)
    logger.info("torch TSDF: %d blocks of %d^3 voxels", volume.num_blocks, block_size)
    return volume_mesh(volume)
