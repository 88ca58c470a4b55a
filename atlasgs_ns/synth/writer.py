"""File writers for the scene contract (full and compact copies)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from .layout import CLASS_COLORS, SceneGeometry
from .world import WorldTransform


def write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    """rgb uint8 [H, W, 3]."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def write_jpg_rgb(path: Path, rgb: np.ndarray, quality: int = 95) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"could not write {path}")


def write_png_gray(path: Path, image: np.ndarray) -> None:
    """image uint8 [H, W]."""
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def encode_normals_png(normals: np.ndarray) -> np.ndarray:
    """Unit normals [H, W, 3] (all-zero = invalid) -> uint8 RGB [H, W, 3] with n = 2 * rgb / 255 - 1;
    invalid pixels are written as (0, 0, 0)."""
    rgb = np.round((np.clip(normals, -1, 1) + 1.0) * 127.5).astype(np.uint8)
    rgb[np.all(normals == 0, axis=-1)] = 0
    return rgb


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def write_gt_mesh(gt_dir: Path, geometry: SceneGeometry, world: WorldTransform) -> None:
    """gt/mesh.ply (world frame, vertex colours by class) and gt/face_labels.npy uint8 [F]."""
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(world.apply(geometry.vertices))
    mesh.triangles = o3d.utility.Vector3iVector(geometry.triangles.astype(np.int32))
    vertex_labels = np.zeros(len(geometry.vertices), np.int64)
    vertex_labels[geometry.triangles.ravel()] = np.repeat(geometry.face_labels, 3)  # vertices are not shared across surfaces
    mesh.vertex_colors = o3d.utility.Vector3dVector(CLASS_COLORS[vertex_labels])
    if not o3d.io.write_triangle_mesh(str(gt_dir / "mesh.ply"), mesh, write_ascii=False, compressed=False):
        raise OSError(f"could not write {gt_dir / 'mesh.ply'}")
    np.save(gt_dir / "face_labels.npy", geometry.face_labels.astype(np.uint8))


def planes_record(geometry: SceneGeometry, world: WorldTransform) -> dict:
    """gt/planes.json content: n_g (up), d_f with d_f + n_g.p = 0 on the floor, d_c with d_c - n_g.p = 0
    on the ceiling (None outdoors), wall directions (canonical horizontal angles) and their world normals, and
    the walls as segments (`wall_segments_record`)."""
    up = world.up
    floor_offset = -float(up @ world.translation)
    ceiling = None if geometry.ceiling_height is None else float(geometry.ceiling_height + up @ world.translation)
    normals = []
    for deg in geometry.wall_directions_deg:
        a = np.radians(deg)
        normals.append((world.rotation @ np.array([-np.sin(a), np.cos(a), 0.0])).tolist())
    return {
        "gravity": up.tolist(),
        "floor_offset": floor_offset,
        "ceiling_offset": ceiling,
        "wall_directions_deg": list(geometry.wall_directions_deg),
        "wall_normals": normals,
        "wall_segments": wall_segments_record(geometry, world),
        "world_from_canonical": world.matrix.tolist(),
        "convention": "d_f + n_g.p = 0 on the floor, d_c - n_g.p = 0 on the ceiling, n_g points up; "
        "wall_directions_deg are horizontal angles in the canonical frame (world_from_canonical maps it to the world)",
    }


def _wall_record(a: np.ndarray, b: np.ndarray, inward: bool, height: float, world: WorldTransform) -> dict:
    """The wall over the floor edge a -> b [2] of a CCW outline (canonical frame), its normal to the left of the
    edge (into a room) when `inward`, else to the right (out of a building), in the world frame."""
    edge = (b - a) / np.linalg.norm(b - a)
    left = np.array([-edge[1], edge[0], 0.0])
    normal = world.rotation @ (left if inward else -left)
    ends = world.apply(np.array([[a[0], a[1], 0.0], [b[0], b[1], 0.0]]))
    return {"normal": normal.tolist(), "offset": -float(normal @ ends[0]), "endpoints": ends.tolist(),
            "height": float(height)}


def wall_segments_record(geometry: SceneGeometry, world: WorldTransform) -> list:
    """One entry per wall (world frame): unit normal, offset d with n.p + d = 0, the two ends on the floor
    and the wall height. Indoors the room's walls, normals into the room; outdoors every facade of every
    building, normals out into the street, with "building": the building's index."""
    if geometry.floor_polygon is not None and geometry.ceiling_height is not None:
        polygon = geometry.floor_polygon
        return [_wall_record(polygon[i], polygon[(i + 1) % len(polygon)], True, geometry.ceiling_height, world)
                for i in range(len(polygon))]
    out = []
    for index in range(geometry.building_count):
        foot, height = geometry.obstacles[index], geometry.obstacle_heights[index]
        out += [{**_wall_record(foot[i], foot[(i + 1) % len(foot)], False, height, world), "building": index}
                for i in range(len(foot))]
    return out


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
