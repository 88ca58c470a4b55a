"""A minimal triangle mesh container shared by fusion, I/O and evaluation (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class TriangleMesh:
    """Triangle mesh in world units.

    vertices: float [V, 3]; faces: int [F, 3] indices into vertices;
    vertex_colors: float [V, 3] in [0, 1], or None.
    vertex_probs: float [V, C] class probabilities per vertex (rows sum to 1; classes of
    `data.contract.CLASS_NAMES`), or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: Optional[np.ndarray] = None
    vertex_probs: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.float64).reshape(-1, 3)
            if len(self.vertex_colors) != len(self.vertices):
                raise ValueError(
                    f"vertex_colors has {len(self.vertex_colors)} rows for {len(self.vertices)} vertices"
                )
        if self.vertex_probs is not None:
            self.vertex_probs = np.asarray(self.vertex_probs, dtype=np.float64)
            if self.vertex_probs.ndim != 2 or len(self.vertex_probs) != len(self.vertices):
                raise ValueError(f"vertex_probs has shape {self.vertex_probs.shape} for {len(self.vertices)} vertices")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError(
                f"faces index vertices outside [0, {len(self.vertices)}): "
                f"min {self.faces.min()}, max {self.faces.max()}"
            )

    @property
    def num_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def num_faces(self) -> int:
        return int(len(self.faces))

    def is_empty(self) -> bool:
        """True when the mesh has no faces (a point cloud counts as empty)."""
        return self.num_faces == 0

    def face_areas(self) -> np.ndarray:
        """float [F] triangle areas."""
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def face_normals(self) -> np.ndarray:
        """float [F, 3] unit normals by the right-hand rule on (v0, v1, v2); zero for degenerate faces."""
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    @property
    def vertex_labels(self) -> Optional[np.ndarray]:
        """int [V] most probable class per vertex, or None without vertex_probs."""
        return None if self.vertex_probs is None else self.vertex_probs.argmax(axis=1)

    def surface_area(self) -> float:
        return float(self.face_areas().sum())

    def select_faces(self, keep: np.ndarray) -> "TriangleMesh":
        """Mesh with only the faces where keep [F] (bool) is True, unused vertices dropped."""
        return TriangleMesh(self.vertices, self.faces[np.asarray(keep, dtype=bool)], self.vertex_colors,
                            self.vertex_probs).compact()

    def compact(self) -> "TriangleMesh":
        """Drop vertices that no face references and re-index the faces."""
        used = np.zeros(self.num_vertices, dtype=bool)
        used[self.faces.reshape(-1)] = True
        remap = np.cumsum(used) - 1
        colors = None if self.vertex_colors is None else self.vertex_colors[used]
        probs = None if self.vertex_probs is None else self.vertex_probs[used]
        return TriangleMesh(self.vertices[used], remap[self.faces], colors, probs)

    def translated(self, offset: np.ndarray) -> "TriangleMesh":
        return TriangleMesh(self.vertices + np.asarray(offset, dtype=np.float64), self.faces.copy(), self.vertex_colors,
                            self.vertex_probs)


def normalise_probs(values: np.ndarray) -> np.ndarray:
    """float [V, C] rows clipped at 0 and scaled to sum 1 (rows summing to 0 become uniform)."""
    values = np.clip(np.asarray(values, dtype=np.float64), 0.0, None)
    total = values.sum(axis=1, keepdims=True)
    uniform = np.full_like(values, 1.0 / max(values.shape[1], 1))
    return np.divide(values, total, out=uniform, where=total > 0)


def concatenate_meshes(meshes: list[TriangleMesh]) -> TriangleMesh:
    """One mesh holding all faces of `meshes`; colours (class probabilities) are kept only if every mesh has them."""
    offsets = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
    vertices = np.concatenate([m.vertices for m in meshes], axis=0)
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)], axis=0)
    colors = None
    if all(m.vertex_colors is not None for m in meshes):
        colors = np.concatenate([m.vertex_colors for m in meshes], axis=0)
    probs = None
    if all(m.vertex_probs is not None for m in meshes):
        probs = np.concatenate([m.vertex_probs for m in meshes], axis=0)
    return TriangleMesh(vertices, faces, colors, probs)


def sample_surface_points(mesh: TriangleMesh, n_points: int, seed: int = 0) -> np.ndarray:
    """float [n_points, 3] points uniform by area on the mesh surface, deterministic in `seed`.

    Faces are drawn with probability proportional to area, then a uniform barycentric point
    (square-root trick). Two identical meshes with the same seed give identical points.
    """
    if mesh.is_empty():
        raise ValueError("cannot sample points on a mesh without faces")
    areas = mesh.face_areas()
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError(f"mesh surface area is {total}; cannot sample points")
    rng = np.random.default_rng(seed)
    face_idx = rng.choice(len(areas), size=n_points, p=areas / total)
    r1 = np.sqrt(rng.random(n_points))
    r2 = rng.random(n_points)
    tri = mesh.vertices[mesh.faces[face_idx]]
    w0 = 1.0 - r1
    w1 = r1 * (1.0 - r2)
    w2 = r1 * r2
    return w0[:, None] * tri[:, 0] + w1[:, None] * tri[:, 1] + w2[:, None] * tri[:, 2]
