"""Plane estimates and their conversion between the original metric frame and nerfstudio's normalised frame.

Convention (paper): floor d_f + n_g.p = 0, ceiling d_c - n_g.p = 0, n_g a unit vector pointing up
(from the floor towards the cameras). So the floor lies at height -d_f and the ceiling at height d_c
along n_g.

The dataparser maps an original point p_o to p_n = s * (A p_o + t), with transform [3, 4] = [A | t]
(A is a rotation for nerfstudio's orientation methods; any invertible A is handled) and scale s.
A plane n_o.p_o = h_o maps to n_n.p_n = h_n with n_n = normalise(A^-T n_o) and
h_n = s * (h_o / |A^-T n_o| + n_n.t).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Dict, Optional

import numpy as np
import torch


@dataclass
class PlaneEstimate:
    """Plane indicators estimated from labelled points, in one frame (say which in `frame`)."""

    gravity: Optional[np.ndarray]
    """float64 [3] unit up vector, None when no plane gave it."""
    floor_offset: Optional[float]
    """d_f (floor at d_f + n_g.p = 0), None when the floor is unknown."""
    ceiling_offset: Optional[float]
    """d_c (ceiling at d_c - n_g.p = 0), None when unknown or in urban mode."""
    source: str = "sfm"
    frame: str = "normalised"
    counts: Dict[str, int] = field(default_factory=dict)
    """Points used per class and inliers (for reports)."""
    warnings: list = field(default_factory=list)

    @property
    def valid_gravity(self) -> bool:
        return self.gravity is not None

    @property
    def valid_floor(self) -> bool:
        return self.gravity is not None and self.floor_offset is not None

    @property
    def valid_ceiling(self) -> bool:
        return self.gravity is not None and self.ceiling_offset is not None

    def floor_height(self) -> Optional[float]:
        return None if self.floor_offset is None else -self.floor_offset

    def as_dict(self) -> dict:
        return {
            "frame": self.frame,
            "source": self.source,
            "gravity": None if self.gravity is None else [float(v) for v in self.gravity],
            "floor_offset": self.floor_offset,
            "ceiling_offset": self.ceiling_offset,
            "counts": dict(self.counts),
            "warnings": list(self.warnings),
        }


def _split_transform(transform) -> tuple[np.ndarray, np.ndarray]:
    T = transform.detach().cpu().numpy() if isinstance(transform, torch.Tensor) else np.asarray(transform)
    T = T.astype(np.float64)
    if T.shape not in ((3, 4), (4, 4)):
        raise ValueError(f"transform must be [3, 4] or [4, 4], got shape {T.shape}")
    return T[:3, :3], T[:3, 3]


def _map_plane(normal: np.ndarray, height: Optional[float], A: np.ndarray, t: np.ndarray, s: float,
               inverse: bool) -> tuple[np.ndarray, Optional[float]]:
    if not inverse:
        m = np.linalg.solve(A.T, normal)  # A^-T n
        k = np.linalg.norm(m)
        n_new = m / k
        return n_new, None if height is None else s * (height / k + float(n_new @ t))
    # p_o = A^-1 (p_n / s - t): n_n.p_n = h_n  ->  (A^T n_n).p_o = h_n / s - n_n.t
    m = A.T @ normal
    k = np.linalg.norm(m)
    return m / k, None if height is None else (height / s - float(normal @ t)) / k


def _convert(est: PlaneEstimate, transform, scale: float, inverse: bool, frame: str) -> PlaneEstimate:
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    if est.gravity is None:
        return replace(est, frame=frame)
    A, t = _split_transform(transform)
    g = np.asarray(est.gravity, dtype=np.float64)
    floor_h = None if est.floor_offset is None else -est.floor_offset
    g_new, floor_new = _map_plane(g, floor_h, A, t, float(scale), inverse)
    _, ceil_new = _map_plane(g, est.ceiling_offset, A, t, float(scale), inverse)
    return replace(est, gravity=g_new, floor_offset=None if floor_new is None else -floor_new,
                   ceiling_offset=ceil_new, frame=frame)


def planes_to_normalised(est: PlaneEstimate, transform, scale: float) -> PlaneEstimate:
    """Original metric frame -> normalised frame (transform [3, 4] or [4, 4], dataparser scale s)."""
    return _convert(est, transform, scale, inverse=False, frame="normalised")


def planes_to_original(est: PlaneEstimate, transform, scale: float) -> PlaneEstimate:
    """Normalised frame -> original metric frame (the inverse of `planes_to_normalised`)."""
    return _convert(est, transform, scale, inverse=True, frame="original")


def directions_to_original(directions: np.ndarray, transform) -> np.ndarray:
    """Unit plane normals [K, 3] in the normalised frame -> original frame (normals map with A^T)."""
    A, _ = _split_transform(transform)
    m = np.asarray(directions, dtype=np.float64).reshape(-1, 3) @ A
    return m / np.linalg.norm(m, axis=1, keepdims=True)


def points_to_normalised(points: np.ndarray, transform, scale: float) -> np.ndarray:
    """Original-frame points [N, 3] -> normalised frame, as the dataparser maps them."""
    A, t = _split_transform(transform)
    return (np.asarray(points, dtype=np.float64) @ A.T + t) * float(scale)
