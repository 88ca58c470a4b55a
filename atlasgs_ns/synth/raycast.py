"""Rendering by ray casting the ground-truth mesh with open3d's tensor RaycastingScene:
exact depth, labels and normals at pixel centres, and Lambert-shaded RGB (optionally supersampled)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .layout import SceneGeometry
from .textures import albedo
from .world import WorldTransform

NO_HIT = np.iinfo(np.uint32).max
IGNORE_LABEL = 255


@dataclass
class RenderedView:
    """rgb uint8 [H, W, 3]; depth float32 [H, W] metric z-depth (0 = no hit); labels uint8 [H, W]
    (255 = no hit); normals float32 [H, W, 3] unit, OpenCV camera frame, facing the camera (0 = no hit)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    normals: np.ndarray
    objects: np.ndarray | None = None  # int64 [H, W] object id of the surface hit (SceneGeometry.face_objects), -1 = no hit


class SceneRenderer:
    """Casts rays against the world-frame mesh; textures and lights are evaluated in the canonical frame."""

    def __init__(self, geometry: SceneGeometry, world: WorldTransform, sensor_noise: float = 0.004) -> None:
        self.geometry = geometry
        self.world = world
        self.sensor_noise = sensor_noise
        self._face_objects = geometry.face_objects()
        vertices_world = world.apply(geometry.vertices)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(vertices_world.astype(np.float32)), o3d.core.Tensor(geometry.triangles.astype(np.uint32))
        )
        if geometry.kind == "indoor":
            self.light_position = np.array([*geometry.floor_polygon.mean(0), 0.6 * geometry.ceiling_height])
            self.ambient, self.diffuse = 0.3, 0.6
        else:
            self.sun_direction = np.array([0.5, 0.3, 0.8]) / np.linalg.norm([0.5, 0.3, 0.8])
            self.ambient, self.diffuse = 0.45, 0.65

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """origins, directions [N, 3] world -> t [N] (multiples of |direction|, inf = miss),
        face ids [N] int64 (-1 = miss), face normals [N, 3] world."""
        rays = np.concatenate([origins, directions], 1).astype(np.float32)
        out = self._scene.cast_rays(o3d.core.Tensor(rays))
        prim = out["primitive_ids"].numpy().astype(np.int64)
        prim[prim == NO_HIT] = -1
        return out["t_hit"].numpy().astype(np.float64), prim, out["primitive_normals"].numpy().astype(np.float64)

    def closest_faces(self, points: np.ndarray) -> np.ndarray:
        """World points [N, 3] -> index [N] of the nearest mesh face."""
        out = self._scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        return out["primitive_ids"].numpy().astype(np.int64)

    def _shade(self, points_world: np.ndarray, dirs_world: np.ndarray, prim: np.ndarray, normals_world: np.ndarray) -> np.ndarray:
        """Hits -> linear RGB [N, 3] (misses get the sky colour)."""
        rgb = np.empty((len(prim), 3))
        hit = prim >= 0
        dirs_c = dirs_world @ self.world.rotation
        dirs_c /= np.linalg.norm(dirs_c, axis=1, keepdims=True)
        # sky: smooth gradient by elevation, the same for every view
        elev = np.clip(dirs_c[~hit, 2], 0.0, 1.0)[:, None]
        rgb[~hit] = (1 - elev) * np.array([0.78, 0.84, 0.90]) + elev * np.array([0.42, 0.58, 0.85])
        if not hit.any():
            return rgb
        p = self.world.invert(points_world[hit])
        n = normals_world[hit] @ self.world.rotation
        n *= -np.sign(np.sum(n * dirs_c[hit], 1, keepdims=True) + 1e-12)  # two-sided: face the viewer
        surf = self.geometry.face_surface[prim[hit]]
        alb = np.empty((len(p), 3))
        for sid in np.unique(surf):
            sel = surf == sid
            s = self.geometry.surfaces[sid]
            rel = p[sel] - s.origin
            alb[sel] = albedo(np.stack([rel @ s.u_axis, rel @ s.v_axis], 1), s)
        if self.geometry.kind == "indoor":
            to_light = self.light_position - p
            dist = np.linalg.norm(to_light, axis=1, keepdims=True)
            lambert = np.clip(np.sum(n * to_light / dist, 1, keepdims=True), 0, 1) / (1 + 0.04 * dist**2)
        else:
            lambert = np.clip(n @ self.sun_direction, 0, 1)[:, None]
        rgb[hit] = alb * (self.ambient + self.diffuse * lambert)
        return rgb

    def render(self, K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int, supersample: int,
               rng: np.random.Generator) -> RenderedView:
        """Render one view. K [3, 3]; cam_to_world [4, 4] (world frame, OpenCV axes)."""
        R, eye = cam_to_world[:3, :3], cam_to_world[:3, 3]
        K_inv = np.linalg.inv(K)

        def rays(offsets: np.ndarray) -> np.ndarray:
            jj, ii = np.meshgrid(np.arange(width) + offsets[0], np.arange(height) + offsets[1])
            pix = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], 1)
            return (pix @ K_inv.T) @ R.T  # camera z = 1, so t_hit is z-depth

        dirs = rays(np.array([0.5, 0.5]))
        origins = np.broadcast_to(eye, dirs.shape)
        t, prim, nrm = self.cast(origins, dirs)
        hit = prim >= 0
        depth = np.where(hit, t, 0.0).astype(np.float32).reshape(height, width)
        labels = np.full(prim.shape, 255, np.uint8)
        labels[hit] = self.geometry.face_labels[prim[hit]]
        n_cam = nrm @ R  # world -> camera
        n_cam *= -np.sign(np.sum(n_cam * (dirs @ R), 1, keepdims=True) + 1e-12)
        n_cam[~hit] = 0.0
        n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)

        if supersample <= 1:
            color = self._shade(origins + dirs * np.where(hit, t, 0)[:, None], dirs, prim, nrm)
        else:
            color = np.zeros((width * height, 3))
            grid = (np.arange(supersample) + 0.5) / supersample
            for oy in grid:
                for ox in grid:
                    d = rays(np.array([ox, oy]))
                    ts, ps, ns = self.cast(origins, d)
                    color += self._shade(origins + d * np.where(ps >= 0, ts, 0)[:, None], d, ps, ns)
            color /= supersample**2
        color = color + rng.normal(0.0, self.sensor_noise, color.shape)
        rgb = np.round(np.clip(color, 0, 1) * 255).astype(np.uint8).reshape(height, width, 3)
        objects = np.full(prim.shape, -1, np.int64)
        objects[hit] = self._face_objects[prim[hit]]
        return RenderedView(rgb, depth, labels.reshape(height, width), n_cam.reshape(height, width, 3).astype(np.float32),
                            objects.reshape(height, width))
