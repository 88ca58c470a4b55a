"""Per-surfel projection math shared by both backends (pure torch, differentiable).

Conventions follow gsplat 1.4.0's 2DGS kernels (fully_fused_projection_2dgs_fwd.cu):
the ray transform T = K [s0 * r0, s1 * r1, mu] (camera frame tangent axes and centre, K without skew)
maps splat-local homogeneous (u, v, 1) to z * (px, py, 1). Its rows are what gsplat stores as
`ray_transforms`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int, Bool
from torch import Tensor

from atlasgs_ns.render.device_values import small_constant

# Constants of gsplat's 2DGS rasterizer, used identically by the torch backend.
ALPHA_MAX = 0.999
ALPHA_MIN = 1.0 / 255.0
TRANSMITTANCE_MIN = 1e-4
FILTER_INV_SQUARE = 2.0
TILE_SIZE = 16


def quat_to_rotmat(quats: Float[Tensor, "N 4"]) -> Float[Tensor, "N 3 3"]:
    """wxyz quaternions (any norm) -> rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def intrinsics_without_skew(K: Float[Tensor, "3 3"]) -> Float[Tensor, "3 3"]:
    """gsplat's kernels read only fx, fy, cx, cy."""
    out = torch.zeros_like(K)
    out[0, 0], out[1, 1], out[0, 2], out[1, 2], out[2, 2] = K[0, 0], K[1, 1], K[0, 2], K[1, 2], 1.0
    return out


@dataclass
class ProjectedSurfels:
    ray_transforms: Float[Tensor, "N 3 3"]  # T, rows as gsplat stores them
    means2d: Float[Tensor, "N 2"]  # screen-space bounding-box centre (2D filter centre)
    depths: Float[Tensor, "N"]  # camera z of the splat centre
    normals: Float[Tensor, "N 3"]  # camera frame, unit, facing the camera
    radii: Int[Tensor, "N"]  # 0 = culled
    visible: Bool[Tensor, "N"]


def project_surfels(
    means: Float[Tensor, "N 3"],
    quats: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 2"],
    viewmat: Float[Tensor, "4 4"],
    K: Float[Tensor, "3 3"],
    width: int,
    height: int,
    near: float,
    far: float,
    radius_clip: float = 0.0,
) -> ProjectedSurfels:
    """Torch version of gsplat's 2DGS projection (same AABB, radius, culling and normal flip)."""
    R_cw, t_cw = viewmat[:3, :3], viewmat[:3, 3]
    means_c = means @ R_cw.T + t_cw
    R_c = R_cw @ quat_to_rotmat(quats)  # [N, 3, 3], columns: tangent u, tangent v, normal
    tangents = R_c[:, :, :2] * scales[:, None, :]
    frame = torch.cat([tangents, means_c[:, :, None]], dim=-1)  # [N, 3, 3]
    T = intrinsics_without_skew(K) @ frame

    # Bounding box of the 3-sigma ellipse (gsplat: "compute AABB").
    test = small_constant([1.0, 1.0, -1.0], T)
    M0, M1, M2 = T[:, 0], T[:, 1], T[:, 2]
    dist = (test * M2 * M2).sum(-1)
    ok = dist != 0
    f = test / torch.where(ok, dist, torch.ones_like(dist))[:, None]
    means2d = torch.stack([(f * M0 * M2).sum(-1), (f * M1 * M2).sum(-1)], dim=-1)
    depths = means_c[:, 2]
    with torch.no_grad():
        temp = torch.stack([(f * M0 * M0).sum(-1), (f * M1 * M1).sum(-1)], dim=-1)
        half = means2d * means2d - temp
        radius = torch.ceil(3.0 * torch.sqrt(half.max(dim=-1).values.clamp_min(1e-4)))
        mx, my = means2d[:, 0], means2d[:, 1]
        visible = (
            ok & (depths >= near) & (depths <= far) & (radius > radius_clip)
            & (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        )
        radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)

    normals = R_c[:, :, 2]
    facing = ((-normals * means_c).sum(-1) > 0).to(normals.dtype) * 2 - 1
    normals = normals * facing.detach()[:, None]
    return ProjectedSurfels(T, means2d, depths, normals, radii, visible)


def perturb_centre(
    ray_transforms: Float[Tensor, "N 3 3"], densify: Float[Tensor, "N 2"]
) -> Float[Tensor, "N 3 3"]:
    """Add `densify * z` to T[:, :2, 2]: moves each splat's centre by `densify` pixels.

    With densify = 0 the forward is unchanged and densify.grad = z * dL/dT[:, :2, 2], the same
    quantity gsplat 1.4.0 writes to meta["gradient_2dgs"].
    """
    z = ray_transforms[:, 2, 2].detach()
    delta = torch.zeros_like(ray_transforms)
    delta = delta + torch.nn.functional.pad((densify * z[:, None])[:, :, None], (2, 0, 0, 1))
    return ray_transforms + delta


def homography_and_inverse_depth(
    ray_transforms: Float[Tensor, "N 3 3"],
) -> tuple[Float[Tensor, "N 3 3"], Float[Tensor, "N 3"]]:
    """Per-pixel ray-splat intersection as linear maps of the pixel P = (px, py, 1).

    Returns W with rows (T1 x T2, T2 x T0, T0 x T1): P @ W = (a, b, c) with local (u, v) = (a/c, b/c)
    (this is gsplat's cross(px * T2 - T0, py * T2 - T1)), and r with 1 / z(P) = r . P, the inverse
    camera depth of the intersection (r = 0 for a splat whose plane passes through the camera).
    """
    T0, T1, T2 = ray_transforms.unbind(-2)
    W = torch.stack([torch.cross(T1, T2, dim=-1), torch.cross(T2, T0, dim=-1), torch.cross(T0, T1, dim=-1)], dim=-2)
    det = (T0 * W[:, 0]).sum(-1)
    ok = det.abs() > 1e-30
    inv_depth = W[:, :, 2] / torch.where(ok, det, torch.ones_like(det))[:, None]
    inv_depth = torch.where(ok[:, None], inv_depth, torch.zeros_like(inv_depth))
    return W, inv_depth


def pixel_grid(height: int, width: int, like: Tensor) -> Float[Tensor, "H W 3"]:
    """Homogeneous pixel centres (x + 0.5, y + 0.5, 1)."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=like.device, dtype=like.dtype) + 0.5,
        torch.arange(width, device=like.device, dtype=like.dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)
