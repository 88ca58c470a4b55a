"""A compact copy of the exported mesh (`mesh_compact.ply`): quadric edge-collapse decimation to a face budget,
with the vertex colours and class probabilities carried over from the nearest vertex of the full mesh.

A fused room mesh has millions of faces, more than most viewers, Blender and game engines take comfortably;
most of it is walls, floor and ceiling, which quadric decimation folds into few large triangles while it keeps
the triangles where the surface bends. Decimation runs through fast-simplification (Fast-Quadric-Mesh-
Simplification) where it imports, else open3d's simplify_quadric_decimation (much slower on large meshes).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from atlasgs_ns.fusion.mesh import TriangleMesh

Decimator = Literal["auto", "fast-simplification", "open3d"]


class DecimationError(RuntimeError):
    """No decimation library is available, or the face budget cannot be used; the message says which."""


def available_decimator() -> str:
    """'fast-simplification' or 'open3d', whichever imports first; DecimationError with the install line otherwise."""
    try:
        import fast_simplification  # noqa: F401

        return "fast-simplification"
    except ImportError:
        pass
    from atlasgs_ns.atlanta.ransac import open3d_available

    if open3d_available():
        return "open3d"
    raise DecimationError("--target-faces needs a mesh decimation library: pip install fast-simplification "
                          "(or open3d); the full-resolution mesh.ply was written")


def _decimate_geometry(vertices: Float[np.ndarray, "v 3"], faces: Int[np.ndarray, "f 3"], target_faces: int,
                       decimator: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V', 3], faces [F', 3]) of the quadric decimation of the mesh to about target_faces faces."""
    if decimator == "fast-simplification":
        import fast_simplification

        points, tris = vertices.astype(np.float32), faces.astype(np.int32)
        for _ in range(3):  # a pass can stop short of the budget on a rough mesh; the next one goes on from there
            if len(tris) <= 1.02 * target_faces:
                break
            points, tris = fast_simplification.simplify(points, tris, target_count=int(target_faces))
            points, tris = np.asarray(points, dtype=np.float32), np.asarray(tris, dtype=np.int32)
        return np.asarray(points, dtype=np.float64), np.asarray(tris, dtype=np.int64)
    if decimator == "open3d":
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                         o3d.utility.Vector3iVector(faces.astype(np.int32)))
        out = mesh.simplify_quadric_decimation(int(target_faces))
        return np.asarray(out.vertices, dtype=np.float64), np.asarray(out.triangles, dtype=np.int64)
    raise DecimationError(f"unknown decimator {decimator!r} (auto, fast-simplification, open3d)")


def decimate(mesh: TriangleMesh, target_faces: int, decimator: Decimator = "auto") -> TriangleMesh:
    """`mesh` reduced by quadric edge collapse to about `target_faces` faces (unchanged when it has no more),
    each kept vertex taking the colour and class probabilities of the full mesh's nearest vertex (the
    decimators move vertices and drop per-vertex data)."""
    if target_faces < 4:
        raise DecimationError(f"--target-faces must be at least 4, got {target_faces}")
    if mesh.num_faces <= target_faces:
        return mesh
    decimator = available_decimator() if decimator == "auto" else decimator
    vertices, faces = _decimate_geometry(mesh.vertices, mesh.faces, target_faces, decimator)
    if len(faces) == 0:
        raise DecimationError(f"decimation to {target_faces} faces left no faces")
    nearest = cKDTree(mesh.vertices).query(vertices)[1]
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[nearest]
    probs = None if mesh.vertex_probs is None else mesh.vertex_probs[nearest]
    return TriangleMesh(vertices, faces, colors, probs).compact()


def planar_snapped(mesh: TriangleMesh, structure: dict, tolerance: float) -> TriangleMesh:
    """`mesh` with its vertices within `tolerance` of a wall segment, the floor or the ceiling fitted in
    `structure` (structure.json's content) projected onto that plane (`snap_to_planes`): those regions become
    exactly planar, so quadric decimation folds them into few large triangles and spends the budget elsewhere."""
    from atlasgs_ns.structure_export.snapping import planes_from_structure, snap_to_planes

    return snap_to_planes(mesh, planes_from_structure(structure), tolerance)[0]
