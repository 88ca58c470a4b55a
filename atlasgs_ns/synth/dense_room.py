"""A finely tessellated, labelled L-shaped room mesh of a chosen face count, built in seconds: the input of the
structure step's scaling benchmark and of its large-mesh tests (a TSDF room mesh at 1 cm has millions of faces).

The room (7 x 7 m outline, arms 3.5 m wide, 2.8 m high, three boxes) stands in its own frame (z up) and is
then turned by `yaw_deg` about z and tilted by `tilt_deg` about x, so that neither the walls nor gravity are
aligned with the axes. Every vertex is moved along its surface's normal by Gaussian noise of `noise` grid steps
(the roughness of a fused surface, at the scale of its voxels: the same crumpling at every face count), and its class probabilities are one-hot with `wrong` of the vertices given a random class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from atlasgs_ns.fusion.mesh import TriangleMesh

OUTLINE = np.array([[0.0, 0.0], [7.0, 0.0], [7.0, 3.5], [3.5, 3.5], [3.5, 7.0], [0.0, 7.0]])  # CCW
HEIGHT = 2.8
BOXES = (((0.3, 0.3, 0.0), (1.5, 0.9, 0.8)), ((5.5, 2.6, 0.0), (6.7, 3.2, 0.45)), ((0.3, 5.0, 0.0), (0.9, 6.6, 1.9)))
ARMS = (((0.0, 0.0), (7.0, 3.5)), ((0.0, 3.5), (3.5, 7.0)))  # floor and ceiling rectangles (lo, hi)
OTHER, WALL, FLOOR, CEILING = 0, 1, 2, 3


@dataclass
class DenseRoom:
    mesh: TriangleMesh
    rotation: np.ndarray
    """[3, 3] room frame -> world frame."""
    up: np.ndarray
    """[3] gravity's up in the world frame."""
    wall_azimuths_deg: Tuple[float, float]
    """The room's two wall directions, azimuths of the walls' normals in the room frame turned by the yaw."""
    centre: np.ndarray
    """[3] a point inside the room (world frame)."""


def surface_area() -> float:
    """Area (m^2) of the room's surfaces: walls, floor, ceiling and the boxes' sides and tops."""
    perimeter = float(np.sum(np.linalg.norm(np.roll(OUTLINE, -1, 0) - OUTLINE, axis=1)))
    floor = sum((hi[0] - lo[0]) * (hi[1] - lo[1]) for lo, hi in ARMS)
    boxes = sum(2 * ((h[0] - l[0]) * (h[1] - l[1]) + (h[0] - l[0]) * (h[2] - l[2]) + (h[1] - l[1]) * (h[2] - l[2]))
                for l, h in BOXES)
    return perimeter * HEIGHT + 2 * floor + boxes


def step_for_faces(faces: int) -> float:
    """Grid step (m) at which the room has about `faces` triangles (two per grid square)."""
    return math.sqrt(2.0 * surface_area() / faces)


def _grid(origin, u, v, step: float) -> Tuple[np.ndarray, np.ndarray]:
    """Vertices [V, 3] and triangles [F, 3] of the rectangle origin + a u + b v (a, b in [0, 1]) at `step`;
    triangle normals along u x v."""
    origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    nu = max(1, int(math.ceil(np.linalg.norm(u) / step)))
    nv = max(1, int(math.ceil(np.linalg.norm(v) / step)))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    v00, v10, v01, v11 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    return verts, np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])


def _rotation(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    y, t = math.radians(yaw_deg), math.radians(tilt_deg)
    yaw = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])
    return tilt @ yaw


def dense_room(faces: int = 1_000_000, noise: float = 0.3, wrong: float = 0.1, yaw_deg: float = 27.0,
               tilt_deg: float = 14.0, seed: int = 0) -> DenseRoom:
    """The room with about `faces` triangles (see the module docstring)."""
    step = step_for_faces(faces)
    parts: List[Tuple[np.ndarray, np.ndarray, int, np.ndarray]] = []  # vertices, triangles, class, normal
    up = np.array([0.0, 0.0, HEIGHT])
    for i in range(len(OUTLINE)):
        a, b = (np.array([*OUTLINE[j], 0.0]) for j in (i, (i + 1) % len(OUTLINE)))
        verts, tris = _grid(a, up, b - a, step)  # normal up x (b - a): into the room
        normal = np.cross(up, b - a)
        parts.append((verts, tris, WALL, normal / np.linalg.norm(normal)))
    for lo, hi in ARMS:
        size = np.array([hi[0] - lo[0], hi[1] - lo[1], 0.0])
        verts, tris = _grid([lo[0], lo[1], 0.0], [size[0], 0, 0], [0, size[1], 0], step)
        parts.append((verts, tris, FLOOR, np.array([0.0, 0.0, 1.0])))
        parts.append((verts + [0.0, 0.0, HEIGHT], tris[:, ::-1], CEILING, np.array([0.0, 0.0, -1.0])))
    for lo, hi in BOXES:
        lo, hi = np.asarray(lo), np.asarray(hi)
        ex, ey, ez = np.diag(hi - lo)
        for origin, u, v in ((lo + ez, ex, ey), (lo, ex, ez), (lo + ey, ez, ex), (lo, ez, ey), (lo + ex, ey, ez)):
            verts, tris = _grid(origin, u, v, step)
            parts.append((verts, tris, OTHER, np.cross(u, v) / np.linalg.norm(np.cross(u, v))))
    rng = np.random.default_rng(seed)
    vertices, triangles, labels, start = [], [], [], 0
    for verts, tris, label, normal in parts:
        vertices.append(verts + rng.normal(0.0, noise * step, (len(verts), 1)) * normal)
        triangles.append(tris + start)
        labels.append(np.full(len(verts), label, dtype=np.int64))
        start += len(verts)
    labels = np.concatenate(labels)
    flip = rng.random(len(labels)) < wrong
    labels[flip] = rng.integers(0, 4, int(flip.sum()))
    probs = np.zeros((len(labels), 4), dtype=np.float32)
    probs[np.arange(len(labels)), labels] = 1.0
    rotation = _rotation(yaw_deg, tilt_deg)
    world = np.concatenate(vertices) @ rotation.T
    mesh = TriangleMesh(world, np.concatenate(triangles), None, probs)
    azimuths = tuple(sorted(float((yaw_deg + 90.0 * k) % 180.0) for k in (0, 1)))
    return DenseRoom(mesh, rotation, rotation[:, 2].copy(), azimuths, rotation @ np.array([2.0, 2.0, 1.4]))
