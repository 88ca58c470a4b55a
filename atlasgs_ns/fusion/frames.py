"""Input frames for TSDF fusion.

Pixel convention (COLMAP / nerfstudio / gsplat): pixel (row i, column j) covers image coordinates
[j, j+1) x [i, i+1), its centre is (j + 0.5, i + 0.5) and a camera point projects to
u = fx * x / z + cx, v = fy * y / z + cy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class DepthFrame:
    """One rendered (or sensed) view.

    depth: float32 [H, W] metric z-depth along the camera's optical axis; 0 or non-finite = invalid.
    rgb: float [H, W, 3] in [0, 1], or None.
    K: [3, 3] pinhole intrinsics in pixels of this image.
    viewmat: [4, 4] world->camera, OpenCV axes (x right, y down, z forward).
    semantics: float [H, W, C] per-pixel class probabilities (fused alongside colour), or None.
    """

    depth: np.ndarray
    K: np.ndarray
    viewmat: np.ndarray
    rgb: Optional[np.ndarray] = None
    semantics: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.depth = np.asarray(self.depth, dtype=np.float32)
        self.K = np.asarray(self.K, dtype=np.float64)
        self.viewmat = np.asarray(self.viewmat, dtype=np.float64)
        if self.depth.ndim != 2:
            raise ValueError(f"DepthFrame.depth must be [H, W], got shape {self.depth.shape}")
        if self.K.shape != (3, 3):
            raise ValueError(f"DepthFrame.K must be [3, 3], got shape {self.K.shape}")
        if self.viewmat.shape != (4, 4):
            raise ValueError(f"DepthFrame.viewmat must be [4, 4], got shape {self.viewmat.shape}")
        if not np.all(np.isfinite(self.viewmat)) or not np.all(np.isfinite(self.K)):
            raise ValueError("DepthFrame.K and viewmat must be finite")
        if self.rgb is not None:
            self.rgb = np.asarray(self.rgb, dtype=np.float32)
            if self.rgb.shape != self.depth.shape + (3,):
                raise ValueError(
                    f"DepthFrame.rgb must be [H, W, 3] = {self.depth.shape + (3,)}, got {self.rgb.shape}"
                )
        if self.semantics is not None:
            self.semantics = np.asarray(self.semantics, dtype=np.float32)
            if self.semantics.ndim != 3 or self.semantics.shape[:2] != self.depth.shape:
                raise ValueError(f"DepthFrame.semantics must be [H, W, C] with [H, W] = {self.depth.shape}, "
                                 f"got {self.semantics.shape}")

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def clean_depth(self, depth_trunc: float) -> np.ndarray:
        """float32 [H, W] depth with invalid, non-positive and beyond-`depth_trunc` pixels set to 0."""
        d = np.where(np.isfinite(self.depth), self.depth, 0.0).astype(np.float32)
        d[(d <= 0) | (d > depth_trunc)] = 0.0
        return d

    def camera_center(self) -> np.ndarray:
        """float [3] camera centre in world coordinates."""
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t

    def backproject(self, depth_trunc: float, every: int = 1) -> np.ndarray:
        """float [N, 3] world points of every `every`-th valid pixel in row-major order (through pixel centres):
        the same points as backproject(depth_trunc)[::every], without back-projecting the others."""
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        d = self.clean_depth(depth_trunc)
        rows, cols = np.nonzero(d > 0)
        rows, cols = rows[::every], cols[::every]
        return self.pixel_points(rows, cols, d[rows, cols])

    def pixel_points(self, rows: np.ndarray, cols: np.ndarray, z: np.ndarray) -> np.ndarray:
        """float [N, 3] world points of pixels (rows [N], cols [N]) at z-depths z [N], through pixel centres."""
        z = np.asarray(z).astype(np.float64)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        x = (cols + 0.5 - cx) / fx * z
        y = (rows + 0.5 - cy) / fy * z
        cam = np.stack([x, y, z], axis=1)
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return (cam - t) @ R  # R^T (p_cam - t), row-wise
