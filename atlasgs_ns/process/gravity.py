"""Up axis of an SfM model: the normal of the floor plane among its points, else the mean camera up vector.

Camera up: the -y axis of each OpenCV camera (y points down in the image) in world coordinates; a hand-held
capture keeps it roughly vertical, so the mean is a first guess of up. Floor: planes are peeled off the
SfM points one after the other with open3d's RANSAC; a plane counts as the floor when its normal, turned
towards the cameras, is within `max_floor_tilt_deg` of the camera up and nearly all cameras are above it.
The lowest such plane wins (table tops lie above the floor; the ceiling has the cameras below it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from jaxtyping import Float

MAX_CAMERA_UP_SPREAD_DEG = 25.0


@dataclass
class UpEstimate:
    up: Optional[np.ndarray]
    """float64 [3] unit up vector in the SfM frame, None when neither cue is reliable."""
    source: str
    """"floor plane", "camera up vectors" or "none"."""
    floor_height: Optional[float] = None
    """Height of the floor along `up` (up . p on the floor), when found."""
    floor_inliers: int = 0
    camera_up_spread_deg: float = 0.0
    floor_to_camera_up_deg: Optional[float] = None

    def as_dict(self) -> dict:
        return {"source": self.source, "up_in_sfm_frame": None if self.up is None else self.up.tolist(),
                "floor_inliers": self.floor_inliers, "camera_up_spread_deg": round(self.camera_up_spread_deg, 2),
                "floor_to_camera_up_deg": None if self.floor_to_camera_up_deg is None
                else round(self.floor_to_camera_up_deg, 2)}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0)))


def camera_up(world_from_cam: Float[np.ndarray, "N 3 3"]) -> tuple[np.ndarray, float]:
    """Mean camera up vector (unit [3]) and the median angle (deg) of the cameras' up vectors to it."""
    ups = -world_from_cam[:, :, 1]
    mean = ups.mean(0)
    mean /= max(np.linalg.norm(mean), 1e-12)
    return mean, float(np.median(_angle_deg(ups, mean)))


def find_floor(points: Float[np.ndarray, "P 3"], centres: Float[np.ndarray, "N 3"], up_guess: np.ndarray,
               max_floor_tilt_deg: float = 30.0, max_planes: int = 6, min_inliers: int = 30,
               seed: int = 0) -> Optional[tuple[np.ndarray, float, int]]:
    """(unit normal pointing up, height up . p, inlier count) of the floor plane, or None."""
    import open3d as o3d

    if len(points) < min_inliers:
        return None
    lo, hi = np.percentile(points, 5, axis=0), np.percentile(points, 95, axis=0)
    threshold = 0.01 * float(np.linalg.norm(hi - lo))
    o3d.utility.random.seed(seed)
    remaining = points
    found = []
    for _ in range(max_planes):
        if len(remaining) < min_inliers:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
        plane, inliers = cloud.segment_plane(threshold, 3, 1000)
        if len(inliers) < min_inliers:
            break
        normal, offset = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
        norm = np.linalg.norm(normal)
        normal, offset = normal / norm, offset / norm
        side = centres @ normal + offset
        if np.median(side) < 0:
            normal, offset, side = -normal, -offset, -side
        if _angle_deg(normal, up_guess) <= max_floor_tilt_deg and (side > 0).mean() >= 0.95:
            found.append((normal, -offset, len(inliers)))
        keep = np.ones(len(remaining), dtype=bool)
        keep[np.asarray(inliers)] = False
        remaining = remaining[keep]
    if not found:
        return None
    # the lowest candidate along the first guess of up
    return min(found, key=lambda f: f[1] * (f[0] @ up_guess))


def estimate_up(points: Float[np.ndarray, "P 3"], world_from_cam: Float[np.ndarray, "N 3 3"],
                centres: Float[np.ndarray, "N 3"], seed: int = 0) -> UpEstimate:
    guess, spread = camera_up(world_from_cam)
    floor = find_floor(points, centres, guess, seed=seed)
    if floor is not None:
        normal, height, inliers = floor
        return UpEstimate(normal, "floor plane", height, inliers, spread, float(_angle_deg(normal, guess)))
    if spread <= MAX_CAMERA_UP_SPREAD_DEG:
        return UpEstimate(guess, "camera up vectors", camera_up_spread_deg=spread)
    return UpEstimate(None, "none", camera_up_spread_deg=spread)


def rotation_to_z(up: np.ndarray) -> Float[np.ndarray, "3 3"]:
    """The smallest rotation R with R @ up = +z."""
    from scipy.spatial.transform import Rotation

    up = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(up @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()
