"""Ground truth of a scene's structure: gt/planes.json (the generator's format, docs/interfaces.md) and,
where it lists no wall segments, walls recovered from gt/mesh.ply and gt/face_labels.npy."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.mesh_io import read_mesh

WALL = 1


class TruthError(ValueError):
    """A scene without usable structure ground truth; the message names the file."""


@dataclass
class WallTruth:
    normal: np.ndarray  # [3] unit, into the room (out of the building for a facade)
    offset: float  # n.p + d = 0
    endpoints: np.ndarray  # [2, 3] on the floor
    group: Optional[int] = None  # the building a facade belongs to; None: one room

    @property
    def midpoint(self) -> np.ndarray:
        return self.endpoints.mean(axis=0)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.endpoints[1] - self.endpoints[0]))


@dataclass
class StructureTruth:
    gravity: np.ndarray
    floor_offset: Optional[float]
    ceiling_offset: Optional[float]
    wall_normals: np.ndarray  # [K, 3] one per wall direction
    walls: List[WallTruth]
    walls_source: str


def _walls_from_record(records: list, path: Path) -> List[WallTruth]:
    walls = []
    for i, rec in enumerate(records):
        try:
            group = rec.get("building")
            walls.append(WallTruth(np.asarray(rec["normal"], dtype=np.float64).reshape(3), float(rec["offset"]),
                                   np.asarray(rec["endpoints"], dtype=np.float64).reshape(2, 3),
                                   None if group is None else int(group)))
        except (KeyError, TypeError, ValueError) as err:
            raise TruthError(f"{path}: wall_segments[{i}] needs normal [3], offset, endpoints [2, 3] and an "
                             f"optional integer building ({err})") from None
    return walls


def read_true_mesh(scene: Path) -> Tuple[Optional[TriangleMesh], Optional[np.ndarray]]:
    """(gt/mesh.ply, gt/face_labels.npy [F]) of a scene, or (None, None) when it lacks either; TruthError when
    they disagree on the face count."""
    mesh_path, labels_path = Path(scene) / "gt" / "mesh.ply", Path(scene) / "gt" / "face_labels.npy"
    if not (mesh_path.is_file() and labels_path.is_file()):
        return None, None
    mesh, labels = read_mesh(mesh_path), np.load(labels_path)
    if len(labels) != mesh.num_faces:
        raise TruthError(f"{labels_path}: {len(labels)} labels for the {mesh.num_faces} faces of {mesh_path}")
    return mesh, labels


def walls_from_mesh(scene: Path, gravity: np.ndarray, floor_offset: float) -> List[WallTruth]:
    """One wall per connected component of the wall faces of gt/mesh.ply (the generator tessellates each
    wall on its own, without vertices shared with its neighbours): total least-squares plane, extent
    along the floor."""
    for path in (scene / "gt" / "mesh.ply", scene / "gt" / "face_labels.npy"):
        if not path.is_file():
            raise TruthError(f"{path}: missing; wall segments need it when gt/planes.json lists none")
    mesh, labels = read_true_mesh(scene)
    faces = mesh.faces[labels == WALL]
    if len(faces) == 0:
        return []
    n = mesh.num_vertices
    rows, cols = np.concatenate([faces[:, 0], faces[:, 0]]), np.concatenate([faces[:, 1], faces[:, 2]])
    _, comp = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    g = np.asarray(gravity, dtype=np.float64)
    walls = []
    for c in np.unique(comp[faces[:, 0]]):
        pts = mesh.vertices[np.unique(faces[comp[faces[:, 0]] == c])]
        centroid = pts.mean(0)
        normal = np.linalg.svd(pts - centroid, full_matrices=False)[2][-1]
        along = np.cross(g, normal)
        along /= np.linalg.norm(along)
        t = pts @ along
        base = centroid - (centroid @ g + floor_offset) * g  # on the floor
        ends = np.stack([base + (t.min() - base @ along) * along, base + (t.max() - base @ along) * along])
        walls.append(WallTruth(normal, -float(normal @ centroid), ends))
    centre = np.mean([w.midpoint for w in walls], axis=0)  # normals into the room (convex rooms)
    for w in walls:
        if w.normal @ centre + w.offset < 0:
            w.normal, w.offset = -w.normal, -w.offset
    return walls


def read_structure_truth(scene: Path) -> StructureTruth:
    path = Path(scene) / "gt" / "planes.json"
    if not path.is_file():
        raise TruthError(f"{path}: missing; this scene has no structure ground truth (scenes made by "
                         "atlasgs-make-scene have it, or write one in the documented format)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        gravity = np.asarray(data["gravity"], dtype=np.float64).reshape(3)
        floor = data.get("floor_offset")
        ceiling = data.get("ceiling_offset")
        normals = np.asarray(data.get("wall_normals", []), dtype=np.float64).reshape(-1, 3)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise TruthError(f"{path}: not a planes.json with gravity [3] and wall_normals [K, 3] ({err})") from None
    gravity = gravity / np.linalg.norm(gravity)
    if "wall_segments" in data:
        walls, source = _walls_from_record(data["wall_segments"], path), "gt/planes.json"
    elif floor is not None:
        walls, source = walls_from_mesh(Path(scene), gravity, float(floor)), "gt/mesh.ply wall components"
    else:
        walls, source = [], "none"
    return StructureTruth(gravity, None if floor is None else float(floor), None if ceiling is None else float(ceiling),
                          normals, walls, source)
