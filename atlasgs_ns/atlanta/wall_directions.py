"""Dominant horizontal wall directions (the Atlanta frames) from wall surfels.

A direction is a horizontal unit wall *normal* d (sign-free: d and -d are the same wall direction),
reported as a vector in the model frame and as an angle in [0, 180) degrees in a horizontal basis
(e1, e2 = n_g x e1), e1 being the world axis least aligned with gravity projected onto the horizontal
plane. Estimation: histogram of the orientation theta mod 180 of the horizontal part
of each wall normal (weighted by p_wall), circular smoothing, greedy peak picking with a minimum
separation, and a weighted circular mean (of 2*theta) of the members of each peak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

WALL = 1


def _as_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@dataclass
class WallDirections:
    directions: np.ndarray
    """float64 [K, 3] horizontal unit wall normals (model frame), strongest first."""
    angles_deg: np.ndarray
    """float64 [K] their angles in [0, 180) in the basis (e1, e2)."""
    shares: np.ndarray
    """float64 [K] fraction of the wall weight assigned to each direction."""
    basis: np.ndarray
    """float64 [2, 3] e1, e2."""

    def as_dict(self) -> dict:
        return {"angles_deg": [round(float(a), 3) for a in self.angles_deg],
                "directions": self.directions.tolist(), "shares": [round(float(s), 4) for s in self.shares]}


def horizontal_basis(gravity: np.ndarray) -> np.ndarray:
    """[2, 3] orthonormal e1, e2 spanning the plane orthogonal to gravity, with e1 x e2 = gravity."""
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    axis = np.eye(3)[int(np.argmin(np.abs(g)))]
    e1 = axis - (axis @ g) * g
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(g, e1)])


def horizontal_angles_deg(directions: np.ndarray, gravity: np.ndarray) -> np.ndarray:
    """Angles in [0, 180) of direction vectors [K, 3] in `horizontal_basis(gravity)`."""
    b = horizontal_basis(gravity)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    return np.degrees(np.arctan2(d @ b[1], d @ b[0])) % 180.0


def axial_difference_deg(a, b):
    """Signed difference a - b of sign-free directions (angles mod 180), in [-90, 90)."""
    return (a - b + 90.0) % 180.0 - 90.0


def axial_mean_deg(angles_deg: np.ndarray, weights: np.ndarray) -> float:
    """Weighted mean of sign-free directions (angles mod 180): circular mean of the doubled angles, in [0, 180)."""
    doubled = np.radians(2.0 * np.asarray(angles_deg, dtype=np.float64))
    return float((np.degrees(np.arctan2((weights * np.sin(doubled)).sum(), (weights * np.cos(doubled)).sum())) / 2.0)
                 % 180.0)


def directions_from_angles_deg(angles_deg: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """[K, 3] horizontal unit vectors at angles [K] (degrees) in `basis` [2, 3] (e1, e2)."""
    rad = np.radians(np.asarray(angles_deg, dtype=np.float64).reshape(-1))
    return np.cos(rad)[:, None] * basis[0] + np.sin(rad)[:, None] * basis[1]


def estimate_wall_directions(
    normals,
    probs,
    gravity,
    *,
    min_probability: float = 0.5,
    max_tilt_deg: float = 15.0,
    bin_deg: float = 0.5,
    smooth_deg: float = 1.5,
    min_separation_deg: float = 10.0,
    min_share: float = 0.05,
    max_directions: int = 8,
) -> WallDirections:
    """Dominant wall directions from surfel normals [N, 3] (any sign) and semantic probs [N, 4] (wall
    surfels: argmax wall with p_wall >= min_probability, normal within max_tilt_deg of horizontal).
    Keeps peaks holding at least min_share of the wall weight, at least min_separation_deg apart."""
    n = np.asarray(_as_numpy(normals), dtype=np.float64).reshape(-1, 3)
    p = np.asarray(_as_numpy(probs), dtype=np.float64).reshape(-1, 4)
    if len(n) != len(p):
        raise ValueError(f"estimate_wall_directions: {len(n)} normals but {len(p)} probability rows")
    g = np.asarray(_as_numpy(gravity), dtype=np.float64).reshape(3)
    g = g / np.linalg.norm(g)
    basis = horizontal_basis(g)
    empty = WallDirections(np.zeros((0, 3)), np.zeros(0), np.zeros(0), basis)
    norm = np.linalg.norm(n, axis=1)
    keep = (p.argmax(1) == WALL) & (p[:, WALL] >= min_probability) & (norm > 0)
    n, w = n[keep] / norm[keep, None], p[keep, WALL]
    horizontal = n - (n @ g)[:, None] * g
    keep = np.linalg.norm(horizontal, axis=1) >= math.cos(math.radians(max_tilt_deg))
    horizontal, w = horizontal[keep], w[keep]
    if len(w) == 0 or w.sum() <= 0:
        return empty
    theta = np.degrees(np.arctan2(horizontal @ basis[1], horizontal @ basis[0])) % 180.0
    bins = int(round(180.0 / bin_deg))
    hist = np.bincount(np.minimum((theta / bin_deg).astype(np.int64), bins - 1), weights=w, minlength=bins)
    offsets = np.arange(bins) * bin_deg
    kernel = np.exp(-0.5 * (axial_difference_deg(offsets, 0.0) / smooth_deg) ** 2)
    smooth = np.real(np.fft.ifft(np.fft.fft(hist) * np.fft.fft(kernel)))
    total = w.sum()
    centres = (np.arange(bins) + 0.5) * bin_deg
    found = []
    available = np.ones(bins, dtype=bool)
    while len(found) < max_directions and available.any():
        peak = centres[int(np.argmax(np.where(available, smooth, -np.inf)))]
        angle = peak
        for _ in range(3):  # weighted circular mean of 2*theta over the peak's members
            members = np.abs(axial_difference_deg(theta, angle)) <= min_separation_deg / 2
            if not members.any():
                break
            angle = axial_mean_deg(theta[members], w[members])
        available &= np.abs(axial_difference_deg(centres, peak)) > min_separation_deg
        share = float(w[np.abs(axial_difference_deg(theta, angle)) <= min_separation_deg / 2].sum() / total)
        if share < min_share:
            break
        if all(abs(axial_difference_deg(np.array([angle]), a)[0]) > min_separation_deg / 2 for a, _ in found):
            found.append((angle, share))
    if not found:
        return empty
    angles = np.array([a for a, _ in found])
    directions = directions_from_angles_deg(angles, basis)
    return WallDirections(directions=directions, angles_deg=angles, shares=np.array([s for _, s in found]),
                          basis=basis)
