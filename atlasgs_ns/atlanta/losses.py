"""Atlanta-world structure losses: L_3D on surfels and L_2D on depth-derived normals (paper eqs. 7, 8), and
the floor / ceiling plane terms on the rendered surface that the plane offsets learn from (beyond the paper).

Membership: a surfel / pixel belongs to the set of its argmax class (M_perp: wall; M_par: floor or
ceiling; M_f: floor; M_c: ceiling) and is weighted by its probability (wall term: p_wall; parallel
terms: p_floor + p_ceiling, the p_{c,f} of eq. 8; plane terms: p_floor, p_ceiling).

Normalisation: each term is the paper's sum divided by the number of surfels passed in (L_3D) or of
valid pixels (L_2D), i.e. a mean over all elements with non-members counting zero. The value then does
not grow with the number of Gaussians or pixels, and a class with few members keeps a small share,
as in the paper's sum. Plane distances are divided by `length_unit` (pass dataparser_scale to measure
them in metres), so the weight does not depend on nerfstudio's normalisation either.

Probabilities are detached. If they carried gradients, the cheapest way to lower these terms would be
to lower p_wall / p_floor of exactly the surfels that break the prior, i.e. to relabel them 'other':
semantics would be learnt from geometry, and the regularisation would switch itself off where it is
needed. The paper likewise keeps semantics and geometry apart (stop-gradient in L_sem); here semantics
come from the pseudo-labels only, and the structure terms move geometry and the plane indicators only.

|n_g.n| uses abs: a surfel's normal sign is arbitrary.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
from jaxtyping import Float
from torch import Tensor

from .planes import PlaneIndicators

WALL, FLOOR, CEILING = 1, 2, 3


def _plane_terms(heights: Tensor, probs: Tensor, label: Tensor, member: Tensor, count, floor_offset: Optional[Tensor],
                 ceiling_offset: Optional[Tensor], length_unit: float, zero: Tensor) -> Dict[str, Tensor]:
    """floor_plane / ceiling_plane: sum over the `member` elements of their class, p_f |d_f + h| and
    p_c |d_c - h| (h: height along n_g, in length_unit), divided by `count`; None offsets are left out."""
    terms: Dict[str, Tensor] = {}
    if floor_offset is not None:
        dist = (floor_offset + heights).abs() / length_unit
        terms["floor_plane"] = torch.where(member & (label == FLOOR), probs[..., FLOOR] * dist, zero).sum() / count
    if ceiling_offset is not None:
        dist = (ceiling_offset - heights).abs() / length_unit
        terms["ceiling_plane"] = torch.where(member & (label == CEILING), probs[..., CEILING] * dist, zero).sum() / count
    return terms


def structure_loss_3d(
    gravity: Float[Tensor, "3"],
    floor_offset: Optional[Tensor],
    ceiling_offset: Optional[Tensor],
    means: Float[Tensor, "N 3"],
    normals: Float[Tensor, "N 3"],
    probs: Float[Tensor, "N 4"],
    *,
    length_unit: float = 1.0,
) -> Dict[str, Tensor]:
    """Terms of L_3D (each a mean over the N surfels) and their sum 'total'. gravity must be unit;
    normals unit (world frame); pass None for an offset whose plane is invalid (its term is left out).
    Gradients flow to means, normals, gravity and offsets, not to probs."""
    if means.shape != normals.shape or means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"structure_loss_3d: means {tuple(means.shape)} and normals {tuple(normals.shape)} must be [N, 3]")
    if probs.shape != (means.shape[0], 4):
        raise ValueError(f"structure_loss_3d: probs must be [{means.shape[0]}, 4], got {tuple(probs.shape)}")
    n = max(means.shape[0], 1)
    p = probs.detach()
    label = p.argmax(-1)
    zero = means.sum() * 0.0  # keeps device, dtype and the graph
    cos = (normals @ gravity).abs()
    is_wall, is_floor, is_ceiling = label == WALL, label == FLOOR, label == CEILING
    horizontal = is_floor | is_ceiling
    terms: Dict[str, Tensor] = {
        "wall_normal": (torch.where(is_wall, p[:, WALL] * cos, zero)).sum() / n,
        "horizontal_normal": (torch.where(horizontal, (p[:, FLOOR] + p[:, CEILING]) * (1.0 - cos), zero)).sum() / n,
    }
    terms.update(_plane_terms(means @ gravity, p, label, torch.ones_like(is_wall), n, floor_offset, ceiling_offset,
                              length_unit, zero))
    terms["total"] = sum(terms.values(), zero)
    return terms


def structure_loss_2d(
    gravity: Float[Tensor, "3"],
    world_to_camera_rotation: Float[Tensor, "3 3"],
    depth_normals: Float[Tensor, "H W 3"],
    probs: Float[Tensor, "H W 4"],
    valid: Optional[Tensor] = None,
) -> Dict[str, Tensor]:
    """L_2D of one image: depth-derived camera-frame normals (unit; all-zero = invalid) against n_g
    rotated into the camera. Wall pixels: p_w |N.n_g|; floor/ceiling pixels: p_cf (1 - |N.n_g|); mean
    over valid pixels. valid [H, W] bool optionally restricts the pixels further."""
    if depth_normals.ndim != 3 or depth_normals.shape[-1] != 3:
        raise ValueError(f"structure_loss_2d: depth_normals must be [H, W, 3], got {tuple(depth_normals.shape)}")
    if probs.shape != depth_normals.shape[:2] + (4,):
        raise ValueError(f"structure_loss_2d: probs must be [H, W, 4] like the normals, got {tuple(probs.shape)}")
    g_cam = world_to_camera_rotation.to(gravity) @ gravity
    ok = depth_normals.detach().norm(dim=-1) > 0.5
    if valid is not None:
        ok = ok & valid.bool()
    p = probs.detach()
    label = p.argmax(-1)
    cos = (depth_normals @ g_cam).abs()
    zero = depth_normals.sum() * 0.0
    count = ok.sum().clamp_min(1)
    wall = torch.where(ok & (label == WALL), p[..., WALL] * cos, zero).sum() / count
    horizontal_set = ok & ((label == FLOOR) | (label == CEILING))
    horizontal = torch.where(horizontal_set, (p[..., FLOOR] + p[..., CEILING]) * (1.0 - cos), zero).sum() / count
    return {"wall_normal": wall, "horizontal_normal": horizontal, "total": wall + horizontal}


def plane_offset_loss_2d(
    gravity: Float[Tensor, "3"],
    floor_offset: Optional[Tensor],
    ceiling_offset: Optional[Tensor],
    points: Float[Tensor, "H W 3"],
    probs: Float[Tensor, "H W 4"],
    valid: Tensor,
    *,
    length_unit: float = 1.0,
    pixel_weights: Optional[Float[Tensor, "H W"]] = None,
) -> Dict[str, Tensor]:
    """Plane terms of one image on its rendered surface: floor pixels p_f |d_f + n_g.x|, ceiling pixels
    p_c |d_c - n_g.x| (x: the pixel's rendered point, world frame), each a mean over the valid [H, W]
    pixels like structure_loss_2d. Pass points and gravity detached to let only the offsets learn from
    it (the indicators then sit on the surface the model renders); None offsets leave their term out.
    pixel_weights (detached) scale each pixel's term, e.g. `footprint_weights` so that every square metre of
    floor counts alike instead of every pixel; the offsets then settle on the weighted median."""
    if points.ndim != 3 or points.shape[-1] != 3 or probs.shape != points.shape[:2] + (4,):
        raise ValueError(f"plane_offset_loss_2d: points {tuple(points.shape)} must be [H, W, 3] and probs "
                         f"{tuple(probs.shape)} [H, W, 4]")
    if pixel_weights is not None and pixel_weights.shape != points.shape[:2]:
        raise ValueError(f"plane_offset_loss_2d: pixel_weights {tuple(pixel_weights.shape)} must be [H, W]")
    p = probs.detach()
    label = p.argmax(-1)
    if pixel_weights is not None:
        p = p * pixel_weights.detach()[..., None]
    ok = valid.bool()
    count = ok.sum().clamp_min(1)
    heights = points @ gravity
    zero = heights.sum() * 0.0
    terms = _plane_terms(heights, p, label, ok, count, floor_offset, ceiling_offset, length_unit, zero)
    terms["total"] = sum(terms.values(), zero)
    return terms


def footprint_weights(camera_points: Float[Tensor, "H W 3"], valid: Tensor) -> Float[Tensor, "H W"]:
    """Per pixel, the squared distance of its rendered point from the camera, divided by its mean over the
    `valid` [H, W] pixels (0 elsewhere): proportional to the surface area one pixel covers (up to the
    obliquity, left out since it diverges at grazing angles)."""
    squared = camera_points.detach().square().sum(-1)
    ok = valid.bool()
    mean = torch.where(ok, squared, torch.zeros_like(squared)).sum() / ok.sum().clamp_min(1)
    return torch.where(ok, squared / mean.clamp_min(1e-12), torch.zeros_like(squared))


def indicator_structure_loss_3d(
    indicators: PlaneIndicators,
    means: Float[Tensor, "N 3"],
    normals: Float[Tensor, "N 3"],
    probs: Float[Tensor, "N 4"],
    *,
    length_unit: float = 1.0,
) -> Optional[Dict[str, Tensor]]:
    """structure_loss_3d with the indicators' current planes; None while gravity is invalid, and the
    floor / ceiling plane terms left out while their planes are invalid."""
    if not indicators.gravity_ok:
        return None
    return structure_loss_3d(indicators.gravity, *indicators.valid_offsets(), means, normals, probs, length_unit=length_unit)
