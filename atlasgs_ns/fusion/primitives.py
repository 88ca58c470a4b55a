"""Simple analytic meshes (boxes, rectangles) for tests and synthetic checks."""

from __future__ import annotations

from typing import Optional

import numpy as np

from atlasgs_ns.fusion.mesh import TriangleMesh, concatenate_meshes


def rectangle_mesh(
    origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, cell: Optional[float] = None
) -> TriangleMesh:
    """Planar rectangle origin + a*edge_u + b*edge_v, a, b in [0, 1], as a grid of triangle pairs.

    cell: target grid spacing (metres); None = two triangles. Normal = edge_u x edge_v.
    """
    origin, edge_u, edge_v = (np.asarray(x, dtype=np.float64) for x in (origin, edge_u, edge_v))
    nu = 1 if cell is None else max(1, int(np.ceil(np.linalg.norm(edge_u) / cell)))
    nv = 1 if cell is None else max(1, int(np.ceil(np.linalg.norm(edge_v) / cell)))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    v00, v10, v01, v11 = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = np.concatenate(
        [np.stack([v00, v10, v11], -1).reshape(-1, 3), np.stack([v00, v11, v01], -1).reshape(-1, 3)]
    )
    return TriangleMesh(verts, faces)


def box_mesh(lo, hi, cell: Optional[float] = None, inward: bool = False) -> TriangleMesh:
    """Axis-aligned box surface [lo, hi]; normals point outwards, or inwards for a room (inward=True)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    size = hi - lo
    ex, ey, ez = np.diag(size)
    sides = [
        (lo, ey, ex), (lo + ez, ex, ey),  # z-min (normal -z), z-max (+z)
        (lo, ex, ez), (lo + ey, ez, ex),  # y-min (-y), y-max (+y)
        (lo, ez, ey), (lo + ex, ey, ez),  # x-min (-x), x-max (+x)
    ]
    parts = []
    for origin, u, v in sides:
        part = rectangle_mesh(origin, u, v, cell)
        if inward:
            part = TriangleMesh(part.vertices, part.faces[:, ::-1])
        parts.append(part)
    return concatenate_meshes(parts)


def look_at_viewmat(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[4, 4] world->camera (OpenCV: x right, y down, z forward) for a camera at eye looking at target."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at_viewmat: viewing direction is parallel to up")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    viewmat = np.eye(4)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = -R @ eye
    return viewmat
