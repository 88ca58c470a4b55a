"""Mesh clean-up after fusion: axis-aligned crop and removal of small connected components."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import connected_components

from atlasgs_ns.fusion.mesh import TriangleMesh

CropBox = Sequence[Sequence[float]]  # ((xmin, ymin, zmin), (xmax, ymax, zmax))


def parse_crop_box(crop_box: Optional[CropBox]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Validate a crop box given as (min [3], max [3]); None passes through."""
    if crop_box is None:
        return None
    box = np.asarray(crop_box, dtype=np.float64)
    if box.shape != (2, 3):
        raise ValueError(f"crop_box must be ((xmin, ymin, zmin), (xmax, ymax, zmax)), got shape {box.shape}")
    if not np.all(box[0] < box[1]):
        raise ValueError(f"crop_box min {box[0].tolist()} must be below max {box[1].tolist()} on every axis")
    return box[0], box[1]


def crop_mesh(mesh: TriangleMesh, crop_box: CropBox) -> TriangleMesh:
    """Keep the faces whose three vertices all lie inside the closed box."""
    lo, hi = parse_crop_box(crop_box)
    inside = np.all((mesh.vertices >= lo) & (mesh.vertices <= hi), axis=1)
    return mesh.select_faces(inside[mesh.faces].all(axis=1))


def face_components(mesh: TriangleMesh) -> np.ndarray:
    """int [F] component label per face; faces sharing a vertex belong to the same component."""
    if mesh.is_empty():
        return np.zeros(0, dtype=np.int64)
    f = mesh.faces
    # Graph on vertices: each face links v0-v1 and v0-v2 (enough for connectivity).
    rows = np.concatenate([f[:, 0], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = scipy.sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)),
                                    shape=(mesh.num_vertices, mesh.num_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    return vertex_label[f[:, 0]].astype(np.int64)


def remove_small_components(mesh: TriangleMesh, min_triangles: int) -> TriangleMesh:
    """Drop connected components with fewer than `min_triangles` faces (0 or 1 keeps everything)."""
    if min_triangles <= 1 or mesh.is_empty():
        return mesh
    label = face_components(mesh)
    sizes = np.bincount(label)
    return mesh.select_faces(sizes[label] >= min_triangles)
