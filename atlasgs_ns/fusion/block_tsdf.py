"""Block-sparse TSDF volume in torch (CPU or CUDA): storage, allocation and integration.

Voxels sit on open3d's lattice: global voxel (i, j, k) has its centre at ((i, j, k) + 0.5) * voxel_size.
Voxels are stored in cubic blocks of `block_size`^3; block (bx, by, bz) holds the voxels
block_size * (bx, by, bz) + [0, block_size)^3. Only blocks within `sdf_trunc` (per axis) of a depth
sample are allocated, so memory and time follow the observed surface, not its bounding box.

Integration rules are those of open3d's legacy `ScalableTSDFVolume` (0.19): a voxel centre p projects to
pixel (floor(u), floor(v)) of a frame with valid depth d; with sdf = (d - z_cam(p)) * |r|, the distance
along the pixel's ray (r = ((u_c - cx) / fx, (v_c - cy) / fy, 1) at the pixel centre), voxels with
sdf > -sdf_trunc get tsdf = min(1, sdf / sdf_trunc) folded into a running average with weight 1 per
observation. Every frame updates every allocated voxel it sees, as a dense grid would. Per-voxel features
(colour now, class probabilities later: any `C` channels) are averaged with the same weights.
"""

from __future__ import annotations

import itertools
import math
from typing import Optional

import numpy as np
import torch
from jaxtyping import Float, Int64
from torch import Tensor

from atlasgs_ns.fusion.block_index import BlockIndex, pack_keys
from atlasgs_ns.fusion.frames import DepthFrame

_REL_BITS = 16  # per-axis bits of frame-relative block coordinates when de-duplicating band boxes
_EXT_BITS = 4


def block_bytes(block_size: int, feature_dim: int) -> int:
    """Device bytes of one allocated block: tsdf, weight and `feature_dim` feature channels (float32)."""
    return block_size**3 * 4 * (2 + feature_dim)


class BlockTSDFVolume:
    """Block-sparse TSDF with an `N x C` feature channel averaged like the TSDF.

    tsdf, weight: float32 [blocks, block_size^3]; features: float32 [blocks, block_size^3, C] or None.
    Row r belongs to the block at `index.coords[r]`; voxels within a block are ordered x-major, z fastest.
    """

    def __init__(self, voxel_size: float, sdf_trunc: float, feature_dim: int, device: torch.device,
                 block_size: int = 8, class_channels: int = 0) -> None:
        """class_channels: the last that many of the `feature_dim` channels are class probabilities (the
        others colour); they are averaged like every channel, which fuses the views' class distributions."""
        if block_size < 2:
            raise ValueError(f"block_size must be at least 2, got {block_size}")
        if not 0 <= class_channels <= feature_dim:
            raise ValueError(f"class_channels must be in [0, feature_dim={feature_dim}], got {class_channels}")
        self.class_channels = int(class_channels)
        self.voxel_size = float(voxel_size)
        self.sdf_trunc = float(sdf_trunc)
        self.block_size = int(block_size)
        self.block_length = self.block_size * self.voxel_size
        self.feature_dim = int(feature_dim)
        self.device = device
        self.index = BlockIndex(device)
        n3 = self.block_size**3
        self.tsdf = torch.ones(0, n3, dtype=torch.float32, device=device)
        self.weight = torch.zeros(0, n3, dtype=torch.float32, device=device)
        self.features = (torch.zeros(0, n3, self.feature_dim, dtype=torch.float32, device=device)
                         if self.feature_dim else None)
        r = torch.arange(self.block_size, device=device)
        self.voxel_offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)  # [n3, 3]
        # Voxels processed at once; bounds the temporaries (about 20 floats per voxel).
        self.chunk_blocks = max(1, (1 << (24 if device.type == "cuda" else 20)) // n3)

    @property
    def num_blocks(self) -> int:
        return len(self.index)

    # ---- allocation -------------------------------------------------------------------------------------

    def _frame_tensors(self, frame: DepthFrame, depth_trunc: float):
        dev = self.device
        depth = torch.from_numpy(frame.clean_depth(depth_trunc)).to(dev)
        R = torch.tensor(frame.viewmat[:3, :3], dtype=torch.float64, device=dev)
        t = torch.tensor(frame.viewmat[:3, 3], dtype=torch.float64, device=dev)
        return depth, R, t

    def _backproject(self, depth: Float[Tensor, "h w"], K: np.ndarray, R: Tensor, t: Tensor) -> Float[Tensor, "n 3"]:
        """World points [N, 3] (float64) of the valid pixels through their centres (as DepthFrame.backproject)."""
        rows, cols = torch.nonzero(depth > 0, as_tuple=True)
        z = depth[rows, cols].double()
        x = (cols.double() + 0.5 - float(K[0, 2])) / float(K[0, 0]) * z
        y = (rows.double() + 0.5 - float(K[1, 2])) / float(K[1, 1]) * z
        return (torch.stack([x, y, z], 1) - t) @ R

    def band_keys(self, frame: DepthFrame, depth_trunc: float) -> Int64[Tensor, " m"]:
        """Sorted distinct keys of the blocks that meet the box +-sdf_trunc around any valid depth sample."""
        depth, R, t = self._frame_tensors(frame, depth_trunc)
        pts = self._backproject(depth, frame.K, R, t)
        if len(pts) == 0:
            return torch.zeros(0, dtype=torch.int64, device=self.device)
        lo = torch.floor((pts - self.sdf_trunc) / self.block_length).long()
        ext = torch.floor((pts + self.sdf_trunc) / self.block_length).long() - lo
        span = int(math.ceil(2.0 * self.sdf_trunc / self.block_length)) + 1
        base = lo.min(0).values
        rel = lo - base
        if span <= (1 << _EXT_BITS) and int(rel.max()) < (1 << _REL_BITS):
            # Neighbouring samples share their box of blocks: de-duplicate (box corner, extent) first.
            code = ((rel[:, 0] << (2 * _REL_BITS + 3 * _EXT_BITS)) | (rel[:, 1] << (_REL_BITS + 3 * _EXT_BITS))
                    | (rel[:, 2] << (3 * _EXT_BITS)) | (ext[:, 0] << (2 * _EXT_BITS)) | (ext[:, 1] << _EXT_BITS)
                    | ext[:, 2])
            code = torch.unique(code)
            m_rel, m_ext = (1 << _REL_BITS) - 1, (1 << _EXT_BITS) - 1
            lo = torch.stack([(code >> (2 * _REL_BITS + 3 * _EXT_BITS)) & m_rel,
                              (code >> (_REL_BITS + 3 * _EXT_BITS)) & m_rel,
                              (code >> (3 * _EXT_BITS)) & m_rel], 1) + base
            ext = torch.stack([(code >> (2 * _EXT_BITS)) & m_ext, (code >> _EXT_BITS) & m_ext, code & m_ext], 1)
        keys = [pack_keys(lo + torch.minimum(torch.tensor(o, device=self.device), ext))
                for o in itertools.product(range(span), repeat=3)]
        return torch.unique(torch.cat(keys))

    def allocate(self, keys: Int64[Tensor, " m"]) -> int:
        """Allocate (tsdf 1, weight 0) the blocks of `keys` not allocated yet; returns how many were new."""
        new = self.index.missing(keys)
        if len(new) == 0:
            return 0
        self.index.add_keys(new)
        n3 = self.block_size**3
        dev = self.device
        self.tsdf = torch.cat([self.tsdf, torch.ones(len(new), n3, dtype=torch.float32, device=dev)])
        self.weight = torch.cat([self.weight, torch.zeros(len(new), n3, dtype=torch.float32, device=dev)])
        if self.features is not None:
            self.features = torch.cat(
                [self.features, torch.zeros(len(new), n3, self.feature_dim, dtype=torch.float32, device=dev)])
        return int(len(new))

    def block_bounds(self) -> tuple[Float[Tensor, "b 3"], Float[Tensor, "b 3"]]:
        """World (min, max) corners of every allocated block (float64)."""
        lo = self.index.coords.double() * self.block_length
        return lo, lo + self.block_length

    # ---- integration ------------------------------------------------------------------------------------

    def _visible_blocks(self, depth: Tensor, K: np.ndarray, R: Tensor, t: Tensor) -> Int64[Tensor, " v"]:
        """Rows of the blocks that may hold a voxel this frame updates (conservative frustum test)."""
        H, W = depth.shape
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        centre = (self.index.coords.double() + 0.5) * self.block_length @ R.T + t  # [B, 3] camera frame
        x, y, z = centre.unbind(1)
        radius = 0.5 * math.sqrt(3.0) * self.block_length
        far = float(depth.max()) + self.sdf_trunc
        planes = (((fx * x + cx * z), math.hypot(fx, cx)), (((W - cx) * z - fx * x), math.hypot(fx, W - cx)),
                  ((fy * y + cy * z), math.hypot(fy, cy)), (((H - cy) * z - fy * y), math.hypot(fy, H - cy)))
        ok = (z > -radius) & (z - radius < far)
        for dist, norm in planes:
            ok &= dist / norm > -radius
        return torch.nonzero(ok).squeeze(1)

    @torch.no_grad()
    def integrate(self, frame: DepthFrame, depth_trunc: float,
                  features: Optional[Float[Tensor, "h w c"]] = None) -> None:
        """Fold one frame into the allocated blocks. features: [H, W, C] per-pixel channels (C = feature_dim)."""
        if self.num_blocks == 0:
            return
        depth, R, t = self._frame_tensors(frame, depth_trunc)
        if not bool((depth > 0).any()):
            return
        H, W = depth.shape
        feat = None
        if self.features is not None:
            if features is None or tuple(features.shape) != (H, W, self.feature_dim):
                raise ValueError(f"integrate needs features [H, W, C] = [{H}, {W}, {self.feature_dim}], got "
                                 f"{None if features is None else tuple(features.shape)}")
            feat = features.to(self.device, torch.float32).reshape(-1, self.feature_dim)
        K = frame.K
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        rows = self._visible_blocks(depth, K, R, t)
        # Length of each pixel's ray per unit of depth: open3d measures the sdf along the ray, not in z.
        xn = (torch.arange(W, device=self.device, dtype=torch.float32) + 0.5 - cx) / fx
        yn = (torch.arange(H, device=self.device, dtype=torch.float32) + 0.5 - cy) / fy
        ray = torch.sqrt(1.0 + yn[:, None] ** 2 + xn[None, :] ** 2).reshape(-1)  # [H * W]
        depth_flat = depth.reshape(-1)
        trunc = self.sdf_trunc
        # Camera coordinates of a voxel = camera coordinates of its block's corner (float64, then float32)
        # + the rotated in-block offset, so large world coordinates keep their precision.
        offsets_cam = ((self.voxel_offsets.double() + 0.5) * self.voxel_size @ R.T).float()  # [n3, 3]
        for start in range(0, len(rows), self.chunk_blocks):
            r = rows[start:start + self.chunk_blocks]
            corner_cam = (self.index.coords[r].double() * self.block_length @ R.T + t).float()  # [b, 3]
            cam = corner_cam[:, None, :] + offsets_cam[None]  # [b, n3, 3]
            z = cam[..., 2]
            z_safe = torch.where(z > 0, z, torch.ones_like(z))
            u = fx * cam[..., 0] / z_safe + cx
            v = fy * cam[..., 1] / z_safe + cy
            ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            pix = v.clamp(0, H - 1).long() * W + u.clamp(0, W - 1).long()
            d = depth_flat[pix]
            sdf = (d - z) * ray[pix]
            ok &= (d > 0) & (sdf > -trunc)
            obs = torch.clamp(sdf / trunc, max=1.0)
            w = self.weight[r]
            w_new = w + ok.float()
            denom = w_new.clamp(min=1.0)
            old = self.tsdf[r]
            self.tsdf[r] = torch.where(ok, (old * w + obs) / denom, old)
            if feat is not None:
                f = self.features[r]
                self.features[r] = torch.where(ok[..., None], (f * w[..., None] + feat[pix]) / denom[..., None], f)
            self.weight[r] = w_new
