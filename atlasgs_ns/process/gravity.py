"""Up axis of an SfM model: the normal of the floor (or ceiling) plane among its points, else the mean
camera up vector.

Camera up: the -y axis of each OpenCV camera (y points down in the image) in world coordinates; a hand-held
capture keeps it roughly vertical, so the mean is a first guess of up. Floor: planes are peeled off the
SfM points one after the other with open3d's RANSAC; a plane counts as the floor when its normal, turned
towards the cameras, is within `max_floor_tilt_deg` of the camera up and nearly all cameras are above it.
The lowest such plane wins (table tops lie above the floor). When no floor is found, a plane with
nearly all cameras below it and its normal (towards the cameras) within the same angle of camera down is
the ceiling, and gives up as well.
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
    """"floor plane", "ceiling plane", "camera up vectors" or "none"."""
    floor_height: Optional[float] = None
    """Height of the floor along `up` (up . p on the floor), when found."""
    plane_inliers: int = 0
    """Inliers of the plane that gave up (floor or ceiling)."""
    camera_up_spread_deg: float = 0.0
    plane_to_camera_up_deg: Optional[float] = None

    def as_dict(self) -> dict:
        return {"source": self.source, "up_in_sfm_frame": None if self.up is None else self.up.tolist(),
                "plane_inliers": self.plane_inliers, "camera_up_spread_deg": round(self.camera_up_spread_deg, 2),
                "plane_to_camera_up_deg": None if self.plane_to_camera_up_deg is None
                else round(self.plane_to_camera_up_deg, 2)}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0)))


def camera_up(world_from_cam: Float[np.ndarray, "N 3 3"]) -> tuple[np.ndarray, float]:
    """Mean camera up vector (unit [3]) and the median angle (deg) of the cameras' up vectors to it."""
    ups = -world_from_cam[:, :, 1]
    mean = ups.mean(0)
    mean /= max(np.linalg.norm(mean), 1e-12)
    return mean, float(np.median(_angle_deg(ups, mean)))


@dataclass
class HorizontalPlane:
    normal: np.ndarray
    """Unit [3], pointing up."""
    height: float
    """up . p on the plane."""
    inliers: int
    is_floor: bool


def horizontal_planes(points: Float[np.ndarray, "P 3"], centres: Float[np.ndarray, "N 3"], up_guess: np.ndarray,
                      max_tilt_deg: float = 30.0, max_planes: int = 10, min_inliers: int = 30,
                      seed: int = 0) -> list[HorizontalPlane]:
    """Floor and ceiling candidates among the planes peeled off `points` (see the module docstring)."""
    import open3d as o3d

    if len(points) < min_inliers:
        return []
    lo, hi = np.percentile(points, 5, axis=0), np.percentile(points, 95, axis=0)
    threshold = 0.01 * float(np.linalg.norm(hi - lo))
    o3d.utility.random.seed(seed)
    remaining, found = points, []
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
        if np.median(side) < 0:  # normal towards the cameras
            normal, offset, side = -normal, -offset, -side
        if (side > 0).mean() >= 0.95:
            if _angle_deg(normal, up_guess) <= max_tilt_deg:
                found.append(HorizontalPlane(normal, -offset, len(inliers), True))
            elif _angle_deg(-normal, up_guess) <= max_tilt_deg:
                found.append(HorizontalPlane(-normal, offset, len(inliers), False))
        keep = np.ones(len(remaining), dtype=bool)
        keep[np.asarray(inliers)] = False
        remaining = remaining[keep]
    return found


def estimate_up(points: Float[np.ndarray, "P 3"], world_from_cam: Float[np.ndarray, "N 3 3"],
                centres: Float[np.ndarray, "N 3"], seed: int = 0) -> UpEstimate:
    guess, spread = camera_up(world_from_cam)
    planes = horizontal_planes(points, centres, guess, seed=seed)
    floors = [p for p in planes if p.is_floor]
    if floors:
        floor = min(floors, key=lambda p: p.height * (p.normal @ guess))  # the lowest
        return UpEstimate(floor.normal, "floor plane", floor.height, floor.inliers, spread,
                          float(_angle_deg(floor.normal, guess)))
    if planes:
        ceiling = max(planes, key=lambda p: p.inliers)
        return UpEstimate(ceiling.normal, "ceiling plane", None, ceiling.inliers, spread,
                          float(_angle_deg(ceiling.normal, guess)))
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
