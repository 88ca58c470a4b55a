"""Structure pseudo-labels of a fused indoor mesh, for scenes converted from real RGB-D captures.

Gravity comes from the floor: the lowest large horizontal plane with the cameras above it, found among the
faces whose normals lie near the cameras' mean up vector (`atlasgs_ns.process.gravity.horizontal_planes`), then
refit by total least squares to its faces. Each face is then labelled from its normal against gravity and its
height: floor (up-facing, on the floor plane), ceiling (down-facing, on one plane above every camera), wall
(vertical, on a vertical plane at least `min_wall_height` tall and `min_wall_width` wide, peeled off the vertical
faces by RANSAC and refit to contain gravity) and other (everything else: furniture, cabinet fronts, clutter).
Why: a real capture comes without labels, and the geometry is the only truth it has.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import List, Optional

import numpy as np
from jaxtyping import Float

from atlasgs_ns.atlanta.ransac import refine_plane_lstsq
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.process.gravity import camera_up, horizontal_planes

OTHER, WALL, FLOOR, CEILING = 0, 1, 2, 3

METHOD = ("pseudo-labels from the fused sensor mesh: gravity = normal of the lowest large horizontal plane with "
          "the cameras above it; floor = up-facing faces on that plane; ceiling = down-facing faces on one plane "
          "above every camera; wall = vertical faces on vertical planes (RANSAC, refit to contain gravity) at least "
          "min_wall_height tall and min_wall_width wide; other = the rest")


@dataclass(frozen=True)
class StructureSettings:
    """Thresholds of the labelling (recorded in scene.json)."""

    horizontal_deg: float = 20.0  # a face is horizontal when its normal is within this of +-up
    vertical_deg: float = 15.0  # a face is vertical when its normal is within this of the horizontal plane
    member_deg: float = 45.0  # a face on a found plane belongs to it when its normal is within this of the plane's
    plane_distance: float = 0.03  # metres: a face lies on a plane when its centroid is this close
    min_plane_area: float = 0.5  # m^2 of faces a floor, ceiling or wall plane needs
    min_wall_height: float = 1.2  # metres of vertical extent (2nd to 98th percentile) of a wall's faces
    min_wall_width: float = 0.8  # metres of horizontal extent of a wall's faces
    max_plane_tries: int = 24  # vertical planes peeled off before giving up
    max_wall_tilt_deg: float = 5.0  # a RANSAC plane whose normal leaves the horizontal by more is no wall
    ransac_points: int = 50_000  # face centroids each RANSAC fit samples
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class StructureLabels:
    face_labels: np.ndarray  # uint8 [F]
    up: np.ndarray  # [3] unit, pointing up
    floor_height: float  # up . p on the floor
    ceiling_height: Optional[float]  # up . p on the ceiling, None when no ceiling plane was seen
    walls: List[dict] = field(default_factory=list)  # normal, offset, endpoints, height (planes.json wall_segments)
    camera_up_angle_deg: float = 0.0  # floor normal against the cameras' mean up vector

    def planes_record(self) -> dict:
        """gt/planes.json content in the generator's convention."""
        return {
            "gravity": self.up.tolist(),
            "floor_offset": -float(self.floor_height),
            "ceiling_offset": None if self.ceiling_height is None else float(self.ceiling_height),
            "wall_normals": wall_directions([np.asarray(w["normal"]) for w in self.walls]),
            "wall_segments": self.walls,
            "convention": "d_f + n_g.p = 0 on the floor, d_c - n_g.p = 0 on the ceiling, n_g points up; walls: "
            "n.p + offset = 0, normals towards the cameras",
            "source": METHOD,
        }


def face_geometry(mesh: TriangleMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroids [F, 3], unit normals [F, 3] (right-hand winding) and areas [F] of the mesh's faces."""
    v = mesh.vertices[mesh.faces]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return v.mean(axis=1), cross / np.maximum(norm, 1e-20)[:, None], 0.5 * norm


def wall_directions(normals: List[np.ndarray], merge_deg: float = 5.0) -> list:
    """One unit normal per wall direction (normals within `merge_deg` of each other, up to sign, merged)."""
    out: List[np.ndarray] = []
    for n in normals:
        if not any(abs(float(n @ m)) > np.cos(np.radians(merge_deg)) for m in out):
            out.append(n / np.linalg.norm(n))
    return [m.tolist() for m in out]


def _floor(centroids, normals, areas, centres, guess, s: StructureSettings) -> tuple[np.ndarray, float]:
    near_up = np.abs(normals @ guess) > np.cos(np.radians(30.0))
    rng = np.random.default_rng(s.seed)
    idx = np.flatnonzero(near_up)
    if len(idx) > 100_000:
        idx = rng.choice(idx, 100_000, replace=False)
    floors = [p for p in horizontal_planes(centroids[idx], centres, guess, seed=s.seed) if p.is_floor]
    for plane in sorted(floors, key=lambda p: p.height):  # the lowest plane with enough area
        on = ((np.abs(centroids @ plane.normal - plane.height) < s.plane_distance)
              & (normals @ plane.normal > np.cos(np.radians(s.horizontal_deg))))
        if areas[on].sum() >= s.min_plane_area:
            normal, offset = refine_plane_lstsq(centroids[on])
            if normal @ guess < 0:
                normal, offset = -normal, -offset
            return normal, -offset
    raise ValueError("no floor: no horizontal plane of at least "
                     f"{s.min_plane_area} m^2 with the cameras above it")


def _ceiling(heights, cos_up, areas, camera_heights, s: StructureSettings) -> Optional[float]:
    down = (cos_up < -np.cos(np.radians(s.horizontal_deg))) & (heights > camera_heights.max() + s.plane_distance)
    if areas[down].sum() < s.min_plane_area:
        return None
    bins = np.round(heights[down] / s.plane_distance).astype(np.int64)
    weight = np.bincount(bins - bins.min(), weights=areas[down])
    peak = (np.argmax(weight) + bins.min()) * s.plane_distance
    on = down & (np.abs(heights - peak) < s.plane_distance)
    if areas[on].sum() < s.min_plane_area:
        return None
    return float(np.average(heights[on], weights=areas[on]))


def _walls(centroids, normals, areas, heights, up, floor_height, ceiling_height, centres, free,
           s: StructureSettings) -> tuple[np.ndarray, List[dict]]:
    """Wall planes peeled off the vertical faces; a wall takes the `free` (not yet labelled) faces on its plane."""
    import open3d as o3d

    vertical = np.abs(normals @ up) < np.sin(np.radians(s.vertical_deg))
    remaining = np.flatnonzero(vertical)
    is_wall = np.zeros(len(centroids), dtype=bool)
    walls: List[dict] = []
    rng = np.random.default_rng(s.seed)
    o3d.utility.random.seed(s.seed)
    for _ in range(s.max_plane_tries):
        if areas[remaining].sum() < s.min_plane_area or len(remaining) < 3:
            break
        sample = (remaining if len(remaining) <= s.ransac_points
                  else rng.choice(remaining, s.ransac_points, replace=False))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids[sample]))
        plane, inliers = cloud.segment_plane(s.plane_distance, 3, 1000)
        fitted = np.asarray(plane[:3], dtype=np.float64)
        fitted_offset = float(plane[3]) / np.linalg.norm(fitted)
        fitted /= np.linalg.norm(fitted)
        # an Atlanta wall contains gravity: keep the fit's horizontal direction, its offset from its inliers
        normal = fitted - (fitted @ up) * up
        normal /= max(np.linalg.norm(normal), 1e-12)
        offset = -float(np.median(centroids[sample[np.asarray(inliers, dtype=np.int64)]] @ normal))
        on_plane = ((np.abs(centroids[remaining] @ normal + offset) < s.plane_distance)
                    | (np.abs(centroids[remaining] @ fitted + fitted_offset) < s.plane_distance))
        remaining = remaining[~on_plane]
        if abs(fitted @ up) > np.sin(np.radians(s.max_wall_tilt_deg)):
            continue
        aligned = np.flatnonzero((np.abs(centroids @ normal + offset) < s.plane_distance)
                                 & (np.abs(normals @ normal) > np.cos(np.radians(s.member_deg))) & free)
        if areas[aligned].sum() < s.min_plane_area:
            continue
        along = np.cross(up, normal)
        along /= np.linalg.norm(along)
        t_lo, t_hi = np.percentile(centroids[aligned] @ along, [2, 98])
        h_lo, h_hi = np.percentile(heights[aligned], [2, 98])
        if h_hi - h_lo < s.min_wall_height or t_hi - t_lo < s.min_wall_width:
            continue
        if np.median(centres @ normal + offset) < 0:  # normal towards the cameras
            normal, offset = -normal, -offset
            along = -along
            t_lo, t_hi = -t_hi, -t_lo
        is_wall[aligned] = True
        free = free & ~is_wall
        base = -offset * normal  # a point of the plane; moved onto the floor below
        base = base - (base @ up - floor_height) * up
        base = base - (base @ along) * along
        walls.append({"normal": normal.tolist(), "offset": offset,
                      "endpoints": [(base + t_lo * along).tolist(), (base + t_hi * along).tolist()],
                      "height": float((ceiling_height if ceiling_height is not None else h_hi) - floor_height)})
    return is_wall, walls


def label_structure(mesh: TriangleMesh, world_from_cams: Float[np.ndarray, "N 4 4"],
                    settings: StructureSettings = StructureSettings()) -> StructureLabels:
    """Label every face of `mesh` (world frame, metres) as other / wall / floor / ceiling (module docstring);
    world_from_cams: the capture's camera-to-world poses, OpenCV axes. Raises ValueError without a floor."""
    s = settings
    centroids, normals, areas = face_geometry(mesh)
    guess, _ = camera_up(world_from_cams[:, :3, :3])
    centres = world_from_cams[:, :3, 3]
    if np.median(np.sign(np.sum((centres.mean(0) - centroids) * normals, axis=1))) < 0:
        normals = -normals  # a fused mesh winds its faces consistently: turn them towards the cameras
    up, floor_height = _floor(centroids, normals, areas, centres, guess, s)
    heights = centroids @ up
    cos_up = normals @ up
    labels = np.full(len(centroids), OTHER, dtype=np.uint8)
    member = np.cos(np.radians(s.member_deg))
    labels[(cos_up > member) & (np.abs(heights - floor_height) < s.plane_distance)] = FLOOR
    ceiling = _ceiling(heights, cos_up, areas, centres @ up, s)
    if ceiling is not None:
        labels[(cos_up < -member) & (np.abs(heights - ceiling) < s.plane_distance)] = CEILING
    is_wall, walls = _walls(centroids, normals, areas, heights, up, floor_height, ceiling, centres, labels == OTHER, s)
    labels[is_wall] = WALL
    angle = float(np.degrees(np.arccos(np.clip(up @ guess, -1.0, 1.0))))
    return StructureLabels(labels, up, float(floor_height), ceiling, walls, angle)
