"""Plane fitting: RANSAC (open3d `segment_plane`, or a vectorised numpy fallback) + least-squares refit.

Both backends end with the same refinement (SVD of the inliers, then one more inlier pass and refit),
so on clean data they agree to well below the noise level. The plane is n.p + d = 0 with |n| = 1; the
sign of n is whatever the fit gives (callers orient it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Backend = Literal["auto", "open3d", "numpy"]

_MAX_CHUNK_ELEMENTS = 4_000_000  # hypotheses x points evaluated at once by the numpy backend


@dataclass
class PlaneFit:
    normal: np.ndarray
    """float64 [3] unit normal."""
    offset: float
    """d in n.p + d = 0."""
    inliers: np.ndarray
    """bool [N] points within the threshold of the refined plane."""
    backend: str

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except Exception:  # noqa: BLE001 - open3d fails with OSError when libusb is missing
        return False
    return True


def refine_plane_lstsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Total least-squares plane through points [M, 3] (M >= 3): normal = smallest singular vector of
    the centred points. Returns (unit normal [3], d)."""
    centroid = points.mean(0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, -float(normal @ centroid)


def _ransac_numpy(points: np.ndarray, threshold: float, iterations: int, seed: int) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    samples = rng.integers(0, len(points), size=(iterations, 3))  # repeated indices give a zero normal: dropped
    a, b, c = points[samples[:, 0]], points[samples[:, 1]], points[samples[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-12 * max(1.0, float(np.abs(points).max()) ** 2)
    if not good.any():
        raise ValueError("fit_plane_ransac: all sampled point triples are collinear")
    normals = normals[good] / norms[good, None]
    offsets = -(normals * a[good]).sum(1)
    # scored in float32 about the points' centre, in place: a few times faster than float64, and the
    # centring keeps the distances exact to well below any inlier threshold
    centre = points.mean(0)
    centred = (points - centre).astype(np.float32).T
    normals32 = normals.astype(np.float32)
    offsets32 = (offsets + normals @ centre).astype(np.float32)
    chunk = max(1, _MAX_CHUNK_ELEMENTS // len(points))
    counts = np.empty(len(normals), dtype=np.int64)
    for i in range(0, len(normals), chunk):
        dist = normals32[i:i + chunk] @ centred
        dist += offsets32[i:i + chunk, None]
        np.abs(dist, out=dist)
        counts[i:i + chunk] = (dist <= threshold).sum(1)
    best = int(np.argmax(counts))  # first maximum: deterministic for a given seed
    return normals[best], float(offsets[best])


def _ransac_open3d(points: np.ndarray, threshold: float, iterations: int, seed: int) -> tuple[np.ndarray, float]:
    import open3d as o3d

    o3d.utility.random.seed(int(seed))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model, _ = cloud.segment_plane(distance_threshold=float(threshold), ransac_n=3,
                                   num_iterations=int(iterations), probability=1.0)
    model = np.asarray(model, dtype=np.float64).reshape(4)
    norm = np.linalg.norm(model[:3])
    return model[:3] / norm, float(model[3] / norm)


def fit_plane_ransac(
    points: np.ndarray,
    threshold: float,
    iterations: int = 1000,
    seed: int = 0,
    backend: Backend = "auto",
    refine_passes: int = 2,
) -> PlaneFit:
    """Dominant plane of points [N, 3] (N >= 3): RANSAC with inlier distance `threshold` (same units as
    the points), then `refine_passes` rounds of (inliers -> least-squares plane). backend 'auto' uses
    open3d when it imports, else numpy."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"fit_plane_ransac: points must be [N, 3], got shape {points.shape}")
    finite = np.isfinite(points).all(1)
    points = points[finite]
    if len(points) < 3:
        raise ValueError(f"fit_plane_ransac: need at least 3 finite points, got {len(points)}")
    if not threshold > 0:
        raise ValueError(f"fit_plane_ransac: threshold must be > 0, got {threshold}")
    if iterations < 1:
        raise ValueError(f"fit_plane_ransac: iterations must be >= 1, got {iterations}")
    if backend == "auto":
        backend = "open3d" if open3d_available() else "numpy"
    if backend == "open3d":
        normal, offset = _ransac_open3d(points, threshold, iterations, seed)
    elif backend == "numpy":
        normal, offset = _ransac_numpy(points, threshold, iterations, seed)
    else:
        raise ValueError(f"fit_plane_ransac: unknown backend {backend!r} (auto, open3d, numpy)")

    inliers = np.abs(points @ normal + offset) <= threshold
    for _ in range(refine_passes):
        if inliers.sum() < 3:
            break
        refined, refined_offset = refine_plane_lstsq(points[inliers])
        if refined @ normal < 0:  # keep the RANSAC orientation
            refined, refined_offset = -refined, -refined_offset
        normal, offset = refined, refined_offset
        inliers = np.abs(points @ normal + offset) <= threshold
    full = np.zeros(len(finite), dtype=bool)
    full[finite] = inliers
    return PlaneFit(normal=normal, offset=offset, inliers=full, backend=backend)
