"""TSDF fusion in pure torch (CPU or CUDA, no open3d), then marching cubes with scikit-image.

The volume is a dense grid over the bounding box of all back-projected depth (padded by the
truncation), optionally intersected with a crop box. Integration follows open3d's legacy
`ScalableTSDFVolume`: a voxel centre p projects to pixel (floor(u), floor(v)) of a frame with
valid depth d; with sdf = d - z_cam(p), voxels with sdf > -sdf_trunc get tsdf = min(1, sdf/sdf_trunc)
folded into a running average with weight 1 per observation (colours alike). Each frame only
visits the voxels of the box around its own points and camera centre. A triangle is kept only
when all 8 corners of its marching-cubes cell were observed (weight > 0), as in open3d.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.postprocess import parse_crop_box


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
    `margin`: what the views see, without the few far floaters that would blow up a dense TSDF grid.
    Every `every`-th valid pixel is used. None without valid depth."""
    samples = [pts[::every] for pts in (frame.backproject(depth_trunc) for frame in frames) if len(pts)]
    if not samples:
        return None
    pts = np.concatenate(samples, 0)
    lo = np.percentile(pts, percentile, axis=0) - margin
    hi = np.percentile(pts, 100.0 - percentile, axis=0) + margin
    return lo, hi


class TorchTSDFVolume:
    """Dense TSDF grid. Voxel (i, j, k) has its centre at origin + (i, j, k) * voxel_size."""

    def __init__(
        self,
        origin: np.ndarray,
        dims: tuple[int, int, int],
        voxel_size: float,
        sdf_trunc: float,
        with_color: bool,
        device: torch.device,
    ) -> None:
        self.origin = np.asarray(origin, dtype=np.float64)
        self.dims = tuple(int(d) for d in dims)
        self.voxel_size = float(voxel_size)
        self.sdf_trunc = float(sdf_trunc)
        self.device = device
        n = int(np.prod(self.dims))
        self.tsdf = torch.ones(n, dtype=torch.float32, device=device)
        self.weight = torch.zeros(n, dtype=torch.float32, device=device)
        self.color = torch.zeros(n, 3, dtype=torch.float32, device=device) if with_color else None
        # Voxels processed at once; bounds the temporaries (about 20 floats per voxel).
        self.chunk_voxels = 1 << (25 if device.type == "cuda" else 21)

    def _index_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i0 = np.floor((lo - self.origin) / self.voxel_size).astype(np.int64)
        i1 = np.ceil((hi - self.origin) / self.voxel_size).astype(np.int64)
        return np.clip(i0, 0, np.array(self.dims) - 1), np.clip(i1, 0, np.array(self.dims) - 1)

    @torch.no_grad()
    def integrate(self, frame: DepthFrame, depth_trunc: float) -> None:
        pts = frame.backproject(depth_trunc)
        if len(pts) == 0:
            return
        centre = frame.camera_center()
        lo = np.minimum(pts.min(axis=0), centre) - self.sdf_trunc
        hi = np.maximum(pts.max(axis=0), centre) + self.sdf_trunc
        i0, i1 = self._index_box(lo, hi)
        if np.any(i1 < i0):
            return
        dev = self.device
        depth = torch.from_numpy(frame.clean_depth(depth_trunc)).to(dev)
        rgb = None
        if self.color is not None:
            rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb)).to(dev).reshape(-1, 3)
        H, W = depth.shape
        R = torch.tensor(frame.viewmat[:3, :3], dtype=torch.float32, device=dev)
        t = torch.tensor(frame.viewmat[:3, 3], dtype=torch.float32, device=dev)
        fx, fy, cx, cy = (float(frame.K[0, 0]), float(frame.K[1, 1]), float(frame.K[0, 2]), float(frame.K[1, 2]))
        _, ny, nz = self.dims
        jy = torch.arange(i0[1], i1[1] + 1, device=dev)
        kz = torch.arange(i0[2], i1[2] + 1, device=dev)
        ys = (self.origin[1] + jy * self.voxel_size).float()
        zs = (self.origin[2] + kz * self.voxel_size).float()
        # Camera coordinates are separable in the grid axes: cam = R[:,0] x + R[:,1] y + R[:,2] z + t.
        yz_cam = R[:, 1, None, None] * ys[None, :, None] + R[:, 2, None, None] * zs[None, None, :] + t[:, None, None]
        yz_index = jy[:, None] * nz + kz[None, :]
        slab = max(1, self.chunk_voxels // (len(jy) * len(kz)))
        for a in range(int(i0[0]), int(i1[0]) + 1, slab):
            ix = torch.arange(a, min(a + slab, int(i1[0]) + 1), device=dev)
            xs = (self.origin[0] + ix * self.voxel_size).float()
            cam = R[:, 0, None, None, None] * xs[None, :, None, None] + yz_cam[:, None]  # [3, sx, sy, sz]
            z = cam[2]
            z_safe = torch.where(z > 0, z, torch.ones_like(z))
            u = fx * cam[0] / z_safe + cx
            v = fy * cam[1] / z_safe + cy
            ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            pix = v.clamp(0, H - 1).long() * W + u.clamp(0, W - 1).long()
            d = depth.reshape(-1)[pix]
            sdf = d - z
            ok &= (d > 0) & (sdf > -self.sdf_trunc)
            if not bool(ok.any()):
                continue
            flat = (ix[:, None, None] * (ny * nz) + yz_index[None])[ok]
            obs = torch.clamp(sdf[ok] / self.sdf_trunc, max=1.0)
            w = self.weight[flat]
            self.tsdf[flat] = (self.tsdf[flat] * w + obs) / (w + 1.0)
            if self.color is not None:
                self.color[flat] = (self.color[flat] * w[:, None] + rgb[pix[ok]]) / (w[:, None] + 1.0)
            self.weight[flat] = w + 1.0

    def extract_mesh(self) -> TriangleMesh:
        """Marching cubes (CPU, scikit-image) on the observed cells, world-frame vertices and colours."""
        from skimage.measure import marching_cubes

        dims = self.dims
        empty = TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        if min(dims) < 2:
            return empty
        weight = self.weight.reshape(dims).cpu().numpy()
        observed = weight > 0
        cell_ok = np.ones(tuple(d - 1 for d in dims), dtype=bool)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    cell_ok &= observed[dx : dims[0] - 1 + dx, dy : dims[1] - 1 + dy, dz : dims[2] - 1 + dz]
        if not cell_ok.any():
            return empty
        # Crop to the observed cells to keep marching cubes small.
        nzi = [np.nonzero(cell_ok.any(axis=tuple(a for a in range(3) if a != ax)))[0] for ax in range(3)]
        c0 = np.array([ix[0] for ix in nzi])
        c1 = np.array([ix[-1] + 1 for ix in nzi])  # last cell index + 1 = last voxel index
        sl = tuple(slice(c0[a], c1[a] + 1) for a in range(3))
        cells = cell_ok[tuple(slice(c0[a], c1[a]) for a in range(3))]
        tsdf = self.tsdf.reshape(dims).cpu().numpy()[sl]
        volume = np.where(observed[sl], tsdf, 1.0).astype(np.float32)
        if not (volume.min() < 0.0 < volume.max()):
            return empty
        # skimage's mask marks cubes by one of their corners (which one differs between versions),
        # so mark both the low and the high corner; the exact cell test below decides.
        mask = np.zeros(volume.shape, dtype=bool)
        mask[:-1, :-1, :-1] |= cells
        mask[1:, 1:, 1:] |= cells
        try:
            verts, faces, _, _ = marching_cubes(volume, level=0.0, mask=mask, gradient_direction="descent")
        except RuntimeError:  # "No surface found at the given iso value."
            return empty
        centroid_cell = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
        centroid_cell = np.clip(centroid_cell, 0, np.array(cells.shape) - 1)
        keep = cells[centroid_cell[:, 0], centroid_cell[:, 1], centroid_cell[:, 2]]
        colors = None
        if self.color is not None:
            color_grid = self.color.reshape(*dims, 3).cpu().numpy()[sl]
            colors = np.clip(_trilinear(color_grid, verts), 0.0, 1.0)
        world = self.origin + (verts.astype(np.float64) + c0) * self.voxel_size
        mesh = TriangleMesh(world, faces[keep].astype(np.int64), colors)
        return mesh.compact()


def _trilinear(grid: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Sample grid [X, Y, Z, C] at float index coords [N, 3] trilinearly (clamped at the border)."""
    shape = np.array(grid.shape[:3])
    base = np.clip(np.floor(coords).astype(np.int64), 0, shape - 2)
    frac = np.clip(coords - base, 0.0, 1.0)
    out = np.zeros((len(coords), grid.shape[3]), dtype=np.float64)
    for dx in (0, 1):
        wx = frac[:, 0] if dx else 1.0 - frac[:, 0]
        for dy in (0, 1):
            wy = frac[:, 1] if dy else 1.0 - frac[:, 1]
            for dz in (0, 1):
                wz = frac[:, 2] if dz else 1.0 - frac[:, 2]
                out += (wx * wy * wz)[:, None] * grid[base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz]
    return out


# Bytes per voxel: on the device tsdf + weight + colour (float32); on the host during extraction the same
# copies plus masks and the marching-cubes volume.
DEVICE_BYTES_PER_VOXEL = 20
HOST_BYTES_PER_VOXEL = 48


def available_host_bytes() -> int:
    """Host memory available to new allocations (psutil, a nerfstudio dependency)."""
    import psutil

    return int(psutil.virtual_memory().available)


def default_max_voxels(device: torch.device, host_bytes: Optional[int] = None,
                       device_bytes: Optional[int] = None) -> int:
    """Largest dense grid that fits in half the free memory of the host and, on CUDA, of the device.

    host_bytes / device_bytes override the measured free memory (tests).
    """
    host = available_host_bytes() if host_bytes is None else host_bytes
    budget = host // 2 // HOST_BYTES_PER_VOXEL
    if device_bytes is None and device.type == "cuda":
        device_bytes = torch.cuda.mem_get_info(device)[0]
    if device_bytes is not None:
        budget = min(budget, device_bytes // 2 // DEVICE_BYTES_PER_VOXEL)
    return int(budget)


def fuse_tsdf_torch(
    frames: Sequence[DepthFrame],
    voxel_size: float,
    sdf_trunc: float,
    depth_trunc: float,
    device: Optional[str | torch.device] = "auto",
    crop_box=None,
    progress: bool = True,
    max_voxels: Optional[int] = None,
) -> TriangleMesh:
    """Fuse depth frames into a mesh with the dense torch TSDF (see module docstring).

    Raises ValueError when the grid would exceed `max_voxels` (default: what fits in half the free
    device and host memory, `default_max_voxels`).
    """
    dev = resolve_device(device)
    limit_source = "given"
    if max_voxels is None:
        max_voxels, limit_source = default_max_voxels(dev), "half the free memory"
    bounds = fused_bounds(frames, depth_trunc, pad=sdf_trunc + voxel_size, crop_box=crop_box)
    if bounds is None:
        return TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    lo, hi = bounds
    # Put voxel centres on open3d's lattice ((i + 0.5) * voxel_size) so both backends sample alike.
    lo = (np.floor(lo / voxel_size - 0.5) + 0.5) * voxel_size
    dims = tuple(int(math.ceil((hi[a] - lo[a]) / voxel_size)) + 1 for a in range(3))
    n = int(np.prod(dims))
    if n > max_voxels:
        raise ValueError(
            f"TSDF grid {dims[0]}x{dims[1]}x{dims[2]} = {n:.3g} voxels at voxel_size {voxel_size} over the box "
            f"{np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} exceeds max_voxels={max_voxels:.3g} "
            f"({limit_source}); use a larger voxel_size, a crop_box, a smaller depth_trunc or, where memory "
            "allows, a larger max_voxels (ns-export atlasgs-mesh --max-voxels)"
        )
    with_color = all(f.rgb is not None for f in frames)
    volume = TorchTSDFVolume(lo, dims, voxel_size, sdf_trunc, with_color, dev)
    for frame in tqdm(frames, desc=f"TSDF fusion (torch, {dev.type})", disable=not progress, leave=False):
        volume.integrate(frame, depth_trunc)
    return volume.extract_mesh()
