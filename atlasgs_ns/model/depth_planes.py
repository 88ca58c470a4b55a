"""Per-surfel inverse-depth planes for the depth-prior loss, with the gradient of position only.

A surfel's ray-splat depth at pixel P is z(P) = (n . mu) / (n . K^-1 P) for its centre mu and normal n
(camera frame), so 1 / z(P) = r . P with r = K^-T n / (n . mu). The rasterizer computes the same planes
from its ray transforms, but there the derivative of z(P) with respect to the orientation grows with the
pixel's distance from the centre and with 1 / cos^2 of the viewing angle, so the depth loss would turn
surfels instead of moving them. Here n is detached:
the depth prior moves centres along their normals and fades or keeps surfels through their blending
weights; orientation stays the business of the normal prior and the photometric loss.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from atlasgs_ns.render.device_values import small_constant
from atlasgs_ns.render.projection import pixel_grid, quat_to_rotmat

MIN_GRAZING_COS = 0.05
"""Surfels seen closer to edge-on than this (|cos| of the angle between the normal and the ray to the
centre) get the fronto-parallel plane through their centre: their exact plane meets the pixel rays
anywhere, and its inverse depth divides by almost zero."""

PLANE_CHANNELS = 3
"""r (3), the inverse-depth plane the depth loss blends."""


def surfel_inverse_depth_planes(
    means: Float[Tensor, "N 3"], quats: Float[Tensor, "N 4"], viewmat: Float[Tensor, "4 4"], K: Float[Tensor, "3 3"]
) -> Float[Tensor, "N 3"]:
    """r per surfel (1 / z(P) = r . P), differentiable in `means` only."""
    R_cw, t = viewmat[:3, :3], viewmat[:3, 3]
    mu = means @ R_cw.T + t
    n = quat_to_rotmat(quats.detach())[:, :, 2] @ R_cw.T.detach()  # normals, camera frame
    facing = (n * mu.detach()).sum(-1, keepdim=True)
    edge_on = facing.abs() < MIN_GRAZING_COS * mu.detach().norm(dim=-1, keepdim=True)
    n = torch.where(edge_on, small_constant([0.0, 0.0, 1.0], n).expand_as(n), n)
    return (n @ torch.linalg.inv_ex(K.detach()).inverse.to(n)) / (n * mu).sum(-1, keepdim=True)


def surfel_channels(
    colors: Float[Tensor, "N 3"], semantic_logits: Float[Tensor, "N C"], means: Float[Tensor, "N 3"],
    quats: Float[Tensor, "N 4"], viewmat: Float[Tensor, "4 4"], K: Float[Tensor, "3 3"], with_planes: bool,
) -> tuple[Float[Tensor, "N D"], Float[Tensor, "N C"]]:
    """(the rasterized channels: colours, then the inverse-depth planes `with_planes`; class probabilities):
    the per-surfel math between decoding and rasterizing, tensors only, so that training steps compile it."""
    probs = torch.softmax(semantic_logits, dim=-1)
    if not with_planes:
        return colors, probs
    return torch.cat([colors, surfel_inverse_depth_planes(means, quats, viewmat, K)], -1), probs


def pixel_outputs(
    features: Float[Tensor, "H W D"], alpha: Float[Tensor, "H W 1"], with_planes: bool
) -> tuple[Float[Tensor, "H W 3"], Float[Tensor, "H W 1"] | None]:
    """(the image clamped to [0, 1]; the depth the prior supervises, alpha / sum_i w_i r_i . P from the blended
    planes, or None without planes): the per-pixel math after rasterizing, tensors only, so that training steps
    compile it. Its value is the rasterizer's depth, its gradient that of the planes."""
    rgb = features[..., :3]
    if not with_planes:
        return rgb.clamp(0.0, 1.0), None
    pixels = pixel_grid(rgb.shape[0], rgb.shape[1], rgb)
    inverse_depth = (features[..., 3:6] * pixels).sum(-1, keepdim=True)
    has = inverse_depth > 1e-12
    depth = torch.where(has, alpha / torch.where(has, inverse_depth, torch.ones_like(inverse_depth)),
                        torch.zeros_like(inverse_depth))
    return rgb.clamp(0.0, 1.0), depth
