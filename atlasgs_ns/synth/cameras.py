"""Camera intrinsics and trajectories (canonical frame, z up, OpenCV camera axes)."""

from __future__ import annotations

import numpy as np

from .layout import SceneGeometry, inside_distance, polygon_contains, signed_distance_inside


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """[3, 3] pinhole K with square pixels and the principal point at the image centre
    (COLMAP convention: pixel (0, 0) covers [0, 1] x [0, 1])."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """[4, 4] camera-to-canonical pose with OpenCV axes (x right, y down, z forward), z up world."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def _perimeter_point(polygon: np.ndarray, s: float) -> np.ndarray:
    """Point [2] at fraction s (mod 1) of the polygon's perimeter."""
    edges = np.roll(polygon, -1, 0) - polygon
    lengths = np.linalg.norm(edges, axis=1)
    t = (s % 1.0) * lengths.sum()
    k = int(np.searchsorted(np.cumsum(lengths), t, side="right"))
    k = min(k, len(polygon) - 1)
    return polygon[k] + edges[k] * (t - (np.cumsum(lengths)[k] - lengths[k])) / lengths[k]


def _inside_obstacle(point: np.ndarray, geometry: SceneGeometry, margin: float) -> bool:
    return any(signed_distance_inside(point[None], foot)[0] > -margin for foot in geometry.obstacles)


def indoor_trajectory(geometry: SceneGeometry, num_views: int, rng: np.random.Generator) -> np.ndarray:
    """[N, 4, 4] camera-to-canonical poses inside the room at 1.2-1.8 m.

    View i looks at the wall point at perimeter fraction i/N (corners included as i sweeps) from
    the far side of an inner loop, so consecutive views overlap and every wall is seen many times;
    target heights vary for pitch variation (floor and ceiling both come into view).
    """
    polygon = geometry.floor_polygon
    centroid = polygon.mean(0)
    poses = []
    for i in range(num_views):
        s_target = (i + rng.uniform(-0.3, 0.3)) / num_views
        for _attempt in range(100):
            s_eye = s_target + 0.5 + rng.uniform(-0.12, 0.12)
            shrink = rng.uniform(0.25, 0.55)
            eye2 = centroid + shrink * (_perimeter_point(polygon, s_eye) - centroid)
            if signed_distance_inside(eye2[None], polygon)[0] > 0.8 and not _inside_obstacle(eye2, geometry, 0.5):
                break
        else:
            raise RuntimeError("could not place a camera inside the room away from the walls and furniture")
        target2 = _perimeter_point(polygon, s_target)
        if i % 4 == 3:  # every fourth view looks up at the wall-ceiling junction, so the ceiling is seen well
            eye = np.array([*eye2, rng.uniform(1.2, 1.4)])
            target = np.array([*target2, geometry.ceiling_height + rng.uniform(-0.2, 0.6)])
        else:
            eye = np.array([*eye2, rng.uniform(1.2, 1.8)])
            target = np.array([*target2, rng.uniform(0.2, 2.2)])
        poses.append(look_at(eye, target, np.radians(rng.uniform(-3, 3))))
    return np.stack(poses)


def _edge_at(polygon: np.ndarray, s: float) -> int:
    """Index of the edge holding the point at perimeter fraction s (mod 1)."""
    lengths = np.linalg.norm(np.roll(polygon, -1, 0) - polygon, axis=1)
    return min(int(np.searchsorted(np.cumsum(lengths), (s % 1.0) * lengths.sum(), side="right")), len(polygon) - 1)


def line_of_sight(a: np.ndarray, b: np.ndarray, polygon: np.ndarray) -> bool:
    """Whether the segment a -> b [2] crosses no edge of the polygon [N, 2] (touching counts as crossing)."""
    p, q = polygon, np.roll(polygon, -1, 0)

    def side(o, u, v):
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    d1, d2 = side(p, q, a[None]), side(p, q, b[None])
    d3, d4 = side(a[None], b[None], p), side(a[None], b[None], q)
    return not np.any((d1 * d2 <= 0) & (d3 * d4 <= 0))


TRAJECTORIES = ("loop", "roam", "close")
"""Indoor camera paths: loop (`indoor_trajectory`, convex rooms only), roam and close (`roam_trajectory`)."""


def _random_inside(polygon: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A uniform random point [2] inside the polygon (rejection from its bounding box)."""
    lo, hi = polygon.min(0), polygon.max(0)
    while True:
        p = rng.uniform(lo, hi)
        if polygon_contains(p[None], polygon)[0]:
            return p


def roam_trajectory(geometry: SceneGeometry, num_views: int, rng: np.random.Generator,
                    close_fraction: float = 0.0, candidates: int = 24) -> np.ndarray:
    """[N, 4, 4] camera-to-canonical poses for a room of any simple outline (non-convex ones included).

    View i aims at the wall point at perimeter fraction ~i/N from the farthest of `candidates` random eyes
    inside the room that see it (a clear 2D line of sight), stand 0.7 m or more from the walls and away from
    the furniture: far eyes see the floor and the room around the wall, as in `indoor_trajectory`. A fraction
    `close_fraction` of the views instead stands 0.45-0.9 m in front of the wall it looks at (0.4 m clearance),
    so a bare wall fills the image, and half of those look up at the ceiling (45-70 deg pitch); every fourth
    of the others looks at the wall-ceiling junction.
    """
    polygon, ceiling = geometry.floor_polygon, geometry.ceiling_height
    poses = []

    def sees(eye2: np.ndarray, target2: np.ndarray, clearance: float) -> bool:
        towards = (eye2 - target2) / np.linalg.norm(eye2 - target2)
        return (inside_distance(eye2[None], polygon)[0] > clearance and not _inside_obstacle(eye2, geometry, 0.5)
                and line_of_sight(eye2, target2 + 0.02 * towards, polygon))

    for i in range(num_views):
        close = rng.random() < close_fraction
        eye2 = None
        for attempt in range(300):  # past 100 tries, aim anywhere within a widening stretch of the walls
            s_target = (i + rng.uniform(-0.4, 0.4) * (1.0 + max(0, attempt - 100) / 10.0)) / num_views
            target2 = _perimeter_point(polygon, s_target)
            k = _edge_at(polygon, s_target)
            along = (polygon[(k + 1) % len(polygon)] - polygon[k]) / np.linalg.norm(polygon[(k + 1) % len(polygon)] - polygon[k])
            inward = np.array([-along[1], along[0]])
            if close:
                options = [target2 + rng.uniform(0.45, 0.9) * inward + rng.uniform(-0.4, 0.4) * along for _ in range(candidates)]
                options = [e for e in options if sees(e, target2, 0.4)]
            else:
                options = [_random_inside(polygon, rng) for _ in range(candidates)]
                options = [e for e in options if (e - target2) @ inward > 1.0 and sees(e, target2, 0.7)]
            if options:
                eye2 = max(options, key=lambda e: np.linalg.norm(e - target2)) if not close else options[0]
                break
        if eye2 is None:
            raise RuntimeError(f"could not place camera {i} with a view of the walls, away from walls and furniture")
        if close and rng.random() < 0.5:  # look up at the ceiling in front of the wall
            eye = np.array([*eye2, rng.uniform(1.2, 1.7)])
            pitch = np.radians(rng.uniform(45.0, 70.0))
            ahead = (target2 - eye2) / np.linalg.norm(target2 - eye2)
            target = np.array([*(eye2 + (ceiling - eye[2]) / np.tan(pitch) * ahead), ceiling])
        elif close:
            eye = np.array([*eye2, rng.uniform(1.2, 1.8)])
            target = np.array([*target2, rng.uniform(0.6, 2.2)])
        elif i % 4 == 3:
            eye = np.array([*eye2, rng.uniform(1.2, 1.4)])
            target = np.array([*target2, ceiling + rng.uniform(-0.2, 0.6)])
        else:
            eye = np.array([*eye2, rng.uniform(1.2, 1.8)])
            target = np.array([*target2, rng.uniform(0.2, 2.2)])
        poses.append(look_at(eye, target, np.radians(rng.uniform(-3, 3))))
    return np.stack(poses)


def urban_trajectory(geometry: SceneGeometry, num_views: int, rng: np.random.Generator) -> np.ndarray:
    """[N, 4, 4] camera-to-canonical poses in the plaza between the buildings, 1.5-4 m high,
    looking across the plaza at the facades (consecutive views sweep around the ring)."""
    poses = []
    for i in range(num_views):
        theta = 2 * np.pi * (i + rng.uniform(-0.3, 0.3)) / num_views
        for _attempt in range(100):
            phi = theta + np.pi + rng.uniform(-0.5, 0.5)
            eye2 = rng.uniform(1.5, 4.5) * np.array([np.cos(phi), np.sin(phi)])
            if not _inside_obstacle(eye2, geometry, 0.6):
                break
        else:
            raise RuntimeError("could not place a street-level camera away from the objects")
        eye = np.array([*eye2, rng.uniform(1.5, 4.0)])
        target = np.array([*(rng.uniform(10.0, 13.0) * np.array([np.cos(theta), np.sin(theta)])), rng.uniform(2.0, 6.0)])
        poses.append(look_at(eye, target, np.radians(rng.uniform(-3, 3))))
    return np.stack(poses)
