"""Z-depth rendering of a triangle mesh for pinhole cameras: open3d ray casting or a torch z-buffer.

Both return float32 [H, W] z-depth (camera-axis distance) of the first surface through each pixel
centre (j + 0.5, i + 0.5), +inf where the ray hits nothing. No back-face culling.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Optional, Sequence

import numpy as np
import torch

from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.tsdf_torch import resolve_device

NEAR = 1e-4  # metres; hits closer than this to the camera centre are ignored


class PinholeCamera(NamedTuple):
    """K [3, 3] intrinsics (pixels), viewmat [4, 4] world->camera (OpenCV), image width and height."""

    K: np.ndarray
    viewmat: np.ndarray
    width: int
    height: int


def as_cameras(cameras: Sequence) -> list[PinholeCamera]:
    """Accept PinholeCamera or plain (K, viewmat, W, H) tuples; validate shapes."""
    out = []
    for i, cam in enumerate(cameras):
        if len(cam) != 4:
            raise ValueError(f"camera {i}: expected (K, viewmat, width, height), got {len(cam)} items")
        K, viewmat, W, H = cam
        K, viewmat = np.asarray(K, dtype=np.float64), np.asarray(viewmat, dtype=np.float64)
        if K.shape != (3, 3) or viewmat.shape != (4, 4):
            raise ValueError(f"camera {i}: K must be [3, 3] and viewmat [4, 4], got {K.shape} and {viewmat.shape}")
        if int(W) <= 0 or int(H) <= 0:
            raise ValueError(f"camera {i}: image size must be positive, got {W}x{H}")
        out.append(PinholeCamera(K, viewmat, int(W), int(H)))
    return out


def pixel_rays_camera(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """float [H, W, 3] camera-frame ray directions with z = 1 through the pixel centres."""
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def render_depth_open3d(mesh: TriangleMesh, cameras: Sequence[PinholeCamera]) -> list[np.ndarray]:
    """Ray-cast the mesh with open3d's RaycastingScene; one [H, W] depth per camera."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    depths = []
    for cam in cameras:
        R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
        dirs = pixel_rays_camera(cam.K, cam.width, cam.height) @ R  # R^T d per pixel, keeps z-scale
        origin = np.broadcast_to(-R.T @ t, dirs.shape)
        rays = np.concatenate([origin, dirs], axis=-1).astype(np.float32)
        # t_hit is in units of the direction length, and the camera-frame direction has z = 1.
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth = np.where(np.isfinite(t_hit) & (t_hit > NEAR), t_hit, np.inf).astype(np.float32)
        depths.append(depth)
    return depths


@torch.no_grad()
def render_depth_torch(
    mesh: TriangleMesh,
    cameras: Sequence[PinholeCamera],
    device: Optional[str | torch.device] = "auto",
    max_pairs: Optional[int] = None,
) -> list[np.ndarray]:
    """Z-buffer rasterisation in torch; one [H, W] depth per camera.

    Each (triangle, pixel) pair in the triangle's screen bounding box is tested by casting the
    pixel's ray against the triangle in camera space (scalar triple products), so triangles that
    cross the camera plane need no clipping (only their bounding box is computed from the clipped part).
    """
    dev = resolve_device(device)
    if max_pairs is None:
        max_pairs = 1 << (26 if dev.type == "cuda" else 22)
    verts_w = torch.as_tensor(mesh.vertices, dtype=torch.float64, device=dev)
    faces = torch.as_tensor(mesh.faces, dtype=torch.long, device=dev)
    depths = []
    for cam in cameras:
        W, H = cam.width, cam.height
        R = torch.as_tensor(cam.viewmat[:3, :3], dtype=torch.float64, device=dev)
        t = torch.as_tensor(cam.viewmat[:3, 3], dtype=torch.float64, device=dev)
        tri = (verts_w @ R.T + t)[faces]  # [F, 3 vertices, 3] camera frame, float64
        z = tri[..., 2]
        front_any = (z > NEAR).any(dim=1)
        tri, z = tri[front_any], z[front_any]
        fx, fy, cx, cy = (float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]), float(cam.K[1, 2]))
        x0, x1, y0, y1 = _screen_bbox(tri, cam.K)
        x0, x1 = x0.clamp(0, W).long(), x1.clamp(-1, W - 1).long()
        y0, y1 = y0.clamp(0, H).long(), y1.clamp(-1, H - 1).long()
        bw, bh = (x1 - x0 + 1).clamp(min=0), (y1 - y0 + 1).clamp(min=0)
        n_pix = bw * bh
        nonempty = n_pix > 0
        tri, x0, y0, bw, n_pix = tri[nonempty], x0[nonempty], y0[nonempty], bw[nonempty], n_pix[nonempty]
        A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
        # Per-triangle ray test data (float32 is enough once in camera space).
        eAB = torch.linalg.cross(A, B).float()
        eBC = torch.linalg.cross(B, C).float()
        eCA = torch.linalg.cross(C, A).float()
        normal = torch.linalg.cross(B - A, C - A)
        offset = (normal * A).sum(-1).float()
        normal = normal.float()
        zbuf = torch.full((H * W,), float("inf"), dtype=torch.float32, device=dev)
        ends = torch.cumsum(n_pix, 0)
        start_tri = 0
        while start_tri < len(n_pix):
            base = int(ends[start_tri - 1]) if start_tri > 0 else 0
            stop_tri = int(torch.searchsorted(ends, torch.tensor(base + max_pairs, device=dev), right=True))
            stop_tri = max(stop_tri, start_tri + 1)
            sel = slice(start_tri, stop_tri)
            counts = n_pix[sel]
            ti = torch.repeat_interleave(torch.arange(start_tri, stop_tri, device=dev), counts)
            local = torch.arange(int(counts.sum()), device=dev) - (torch.cumsum(counts, 0) - counts).repeat_interleave(counts)
            px = x0[ti] + local % bw[ti]
            py = y0[ti] + local // bw[ti]
            d = torch.stack([(px.float() + 0.5 - cx) / fx, (py.float() + 0.5 - cy) / fy, torch.ones_like(px, dtype=torch.float32)], -1)
            s0 = (d * eAB[ti]).sum(-1)
            s1 = (d * eBC[ti]).sum(-1)
            s2 = (d * eCA[ti]).sum(-1)
            inside = ((s0 >= 0) & (s1 >= 0) & (s2 >= 0)) | ((s0 <= 0) & (s1 <= 0) & (s2 <= 0))
            denom = (d * normal[ti]).sum(-1)
            hit_z = offset[ti] / torch.where(denom != 0, denom, torch.ones_like(denom))
            ok = inside & (denom != 0) & (hit_z > NEAR)
            zbuf.scatter_reduce_(0, (py * W + px)[ok], hit_z[ok], reduce="amin")
            start_tri = stop_tri
        depths.append(zbuf.reshape(H, W).cpu().numpy())
    return depths


def _screen_bbox(tri: torch.Tensor, K: np.ndarray) -> tuple[torch.Tensor, ...]:
    """Float pixel-index bounds (x0, x1, y0, y1) [F] of the part of each camera-frame triangle
    [F, 3, 3] in front of z = NEAR: the bbox of its in-front vertices and of its edges' crossings
    of that plane. Pixel j is inside when its centre j + 0.5 lies within the projected extent."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    a, b = tri, tri.roll(-1, dims=1)  # edges (v0 v1), (v1 v2), (v2 v0)
    za, zb = a[..., 2], b[..., 2]
    crosses = (za > NEAR) != (zb > NEAR)
    s = ((NEAR - za) / torch.where(crosses, zb - za, torch.ones_like(za))).clamp(0, 1)
    clip_pts = a + s[..., None] * (b - a)
    pts = torch.cat([tri, clip_pts], dim=1)  # [F, 6, 3]
    valid = torch.cat([tri[..., 2] > NEAR, crosses], dim=1)
    zs = torch.where(valid, pts[..., 2].clamp(min=NEAR), torch.ones_like(pts[..., 2]))
    u = fx * pts[..., 0] / zs + cx
    v = fy * pts[..., 1] / zs + cy
    inf = torch.full_like(u, float("inf"))
    x0 = torch.ceil(torch.where(valid, u, inf).min(1).values - 0.5)
    x1 = torch.floor(torch.where(valid, u, -inf).max(1).values - 0.5)
    y0 = torch.ceil(torch.where(valid, v, inf).min(1).values - 0.5)
    y1 = torch.floor(torch.where(valid, v, -inf).max(1).values - 0.5)
    return x0, x1, y0, y1


RenderBackend = Literal["open3d", "torch"]


def render_depth(
    mesh: TriangleMesh,
    cameras: Sequence,
    backend: RenderBackend = "torch",
    device: Optional[str | torch.device] = "auto",
) -> list[np.ndarray]:
    """Depth of `mesh` seen from each camera ((K, viewmat, W, H)); float32 [H, W], inf = no hit."""
    cams = as_cameras(cameras)
    if mesh.is_empty():
        return [np.full((c.height, c.width), np.inf, dtype=np.float32) for c in cams]
    if backend == "open3d":
        return render_depth_open3d(mesh, cams)
    if backend == "torch":
        return render_depth_torch(mesh, cams, device=device)
    raise ValueError(f"unknown depth render backend {backend!r}; expected 'open3d' or 'torch'")
