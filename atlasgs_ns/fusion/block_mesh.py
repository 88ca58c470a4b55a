"""Marching cubes (scikit-image) over the allocated blocks of a `BlockTSDFVolume`, without seams.

Blocks are grouped into chunks of `chunk_blocks`^3 blocks. A chunk that may hold a zero crossing becomes
one dense array of chunk_blocks * block_size + 1 voxels per axis: its own voxels plus a one-voxel overlap
into the neighbouring blocks (unallocated voxels count as unobserved). Every marching-cubes cell belongs
to exactly one chunk, so no face is made twice, and a vertex on a chunk face is interpolated from the
same two voxel values by both chunks, so welding those vertices closes the seams exactly. A triangle is
kept only when all 8 corners of its cell were observed (weight > 0), as in open3d.
"""

from __future__ import annotations

import itertools
from typing import Optional

import numpy as np
import torch
from jaxtyping import Float, Int64

from atlasgs_ns.fusion.block_index import pack_keys, unpack_keys
from atlasgs_ns.fusion.block_tsdf import BlockTSDFVolume

_WELD_STEPS = 1024  # vertices on chunk faces are welded on a 1/1024-voxel grid
_BATCH_VOXELS = 1 << 22  # chunk voxels gathered (and copied to the host) at once


def cells_observed(observed: np.ndarray) -> np.ndarray:
    """bool [X-1, Y-1, Z-1]: cells whose 8 corner voxels of observed [X, Y, Z] are all observed."""
    X, Y, Z = observed.shape
    cells = np.ones((X - 1, Y - 1, Z - 1), dtype=bool)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        cells &= observed[dx:X - 1 + dx, dy:Y - 1 + dy, dz:Z - 1 + dz]
    return cells


def marching_cubes_observed(tsdf: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of tsdf [X, Y, Z] over the fully observed cells: verts [V, 3] (voxel index units) and
    faces [F, 3]."""
    from skimage.measure import marching_cubes

    none = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    volume = np.where(observed, tsdf, 1.0).astype(np.float32)
    if not (volume.min() < 0.0 < volume.max()):
        return none
    cells = cells_observed(observed)
    if not cells.any():
        return none
    # skimage's mask marks cubes by one of their corners (which one differs between versions), so mark both
    # the low and the high corner; the exact cell test below decides.
    mask = np.zeros(volume.shape, dtype=bool)
    mask[:-1, :-1, :-1] |= cells
    mask[1:, 1:, 1:] |= cells
    try:
        verts, faces, _, _ = marching_cubes(volume, level=0.0, mask=mask, gradient_direction="descent")
    except RuntimeError:  # "No surface found at the given iso value."
        return none
    cell = np.clip(np.floor(verts[faces].mean(axis=1)).astype(np.int64), 0, np.array(cells.shape) - 1)
    keep = cells[cell[:, 0], cell[:, 1], cell[:, 2]]
    return verts.astype(np.float64), faces[keep].astype(np.int64)


def trilinear(grid: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Sample grid [X, Y, Z, C] at float index coords [N, 3] trilinearly (clamped at the border)."""
    shape = np.array(grid.shape[:3])
    base = np.clip(np.floor(coords).astype(np.int64), 0, shape - 2)
    frac = np.clip(coords - base, 0.0, 1.0)
    out = np.zeros((len(coords), grid.shape[3]), dtype=np.float64)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        w = ((frac[:, 0] if dx else 1.0 - frac[:, 0]) * (frac[:, 1] if dy else 1.0 - frac[:, 1])
             * (frac[:, 2] if dz else 1.0 - frac[:, 2]))
        out += w[:, None] * grid[base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz]
    return out


def _crossing_chunks(volume: BlockTSDFVolume, chunk_blocks: int) -> Int64[torch.Tensor, "c 3"]:
    """Chunks whose cells may cross zero: those holding a block with an observed negative voxel, and the
    chunks below such a block when it starts its chunk (their last cell layer reaches into it)."""
    negative = ((volume.tsdf < 0) & (volume.weight > 0)).any(dim=1)
    coords = volume.index.coords[negative]
    if len(coords) == 0:
        return coords
    shifts = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=torch.int64, device=coords.device)
    first = torch.remainder(coords, chunk_blocks) == 0  # [b, 3]
    reaches = ((shifts[None] == 0) | first[:, None, :]).all(dim=2)  # [b, 8]
    chunks = torch.div(coords[:, None, :] - shifts[None], chunk_blocks, rounding_mode="floor")[reaches]
    return unpack_keys(torch.unique(pack_keys(chunks)))


def _dense_chunks(rows: torch.Tensor, store: torch.Tensor, fill: float, chunk_blocks: int, n: int,
                  size: int) -> torch.Tensor:
    """Dense [c, size, size, size, ...] arrays of a chunk batch from store [B, n^3, ...]; rows [c, (G+1)^3] are
    the store rows of each chunk's blocks and of the next block layer (-1: unallocated, filled with `fill`).
    Of that layer only the voxels inside the chunk's `size` are gathered."""
    c, tail = rows.shape[0], store.shape[2:]
    out = torch.full((c, size, size, size, *tail), fill, dtype=store.dtype, device=store.device)
    local = torch.arange(n**3, device=store.device).reshape(n, n, n)
    for k, pos in enumerate(itertools.product(range(chunk_blocks + 1), repeat=3)):
        ext = [min(n, size - p * n) for p in pos]
        voxels = local[:ext[0], :ext[1], :ext[2]].reshape(-1)
        r = rows[:, k]
        vals = store[r.clamp(min=0)[:, None], voxels[None, :]]  # [c, m, ...]
        vals[r < 0] = fill
        out[:, pos[0] * n:pos[0] * n + ext[0], pos[1] * n:pos[1] * n + ext[1], pos[2] * n:pos[2] * n + ext[2]] = (
            vals.reshape(c, *ext, *tail))
    return out


def extract_block_mesh(
    volume: BlockTSDFVolume, chunk_blocks: int = 4
) -> tuple[Float[np.ndarray, "v 3"], Int64[np.ndarray, "f 3"], Optional[Float[np.ndarray, "v c"]]]:
    """World vertices, faces and per-vertex features (trilinear, or None) of the volume's zero level set."""
    n, g = volume.block_size, chunk_blocks + 1
    size = chunk_blocks * n + 1
    empty = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64),
             None if volume.features is None else np.zeros((0, volume.feature_dim)))
    chunks = _crossing_chunks(volume, chunk_blocks)
    if len(chunks) == 0:
        return empty
    offsets = torch.tensor(list(itertools.product(range(g), repeat=3)), dtype=torch.int64, device=chunks.device)
    verts_all, faces_all, feats_all, boundary_all = [], [], [], []
    n_verts = 0
    batch = max(1, _BATCH_VOXELS // size**3)
    for start in range(0, len(chunks), batch):
        ch = chunks[start:start + batch]
        rows = volume.index.lookup((ch[:, None, :] * chunk_blocks + offsets[None]).reshape(-1, 3)).reshape(len(ch), -1)
        tsdf = _dense_chunks(rows, volume.tsdf, 1.0, chunk_blocks, n, size).cpu().numpy()
        observed = (_dense_chunks(rows, volume.weight, 0.0, chunk_blocks, n, size) > 0).cpu().numpy()
        feats = None
        if volume.features is not None:
            feats = _dense_chunks(rows, volume.features, 0.0, chunk_blocks, n, size).cpu().numpy()
        origin = (ch * (chunk_blocks * n)).cpu().numpy().astype(np.float64)
        for i in range(len(ch)):
            verts, faces = marching_cubes_observed(tsdf[i], observed[i])
            if len(faces) == 0:
                continue
            verts_all.append(verts + origin[i])
            faces_all.append(faces + n_verts)
            boundary_all.append(np.any((verts == 0.0) | (verts == size - 1), axis=1))
            if feats is not None:
                feats_all.append(trilinear(feats[i], verts))
            n_verts += len(verts)
    if not faces_all:
        return empty
    verts = np.concatenate(verts_all)
    faces = np.concatenate(faces_all)
    on_seam = np.nonzero(np.concatenate(boundary_all))[0]
    if len(on_seam):
        q = np.round(verts[on_seam] * _WELD_STEPS).astype(np.int64)
        _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
        remap = np.arange(len(verts))
        remap[on_seam] = on_seam[first[inverse.reshape(-1)]]
        faces = remap[faces]
        faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    used = np.zeros(len(verts), dtype=bool)
    used[faces.reshape(-1)] = True
    index = np.cumsum(used) - 1
    world = (verts[used] + 0.5) * volume.voxel_size
    features = np.concatenate(feats_all)[used] if feats_all else empty[2]
    return world, index[faces], features
