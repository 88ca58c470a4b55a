"""gsplat 1.4.0 backend (CUDA): its fused 2DGS projection, tile binning and rasterization kernels.

We call the low-level kernels rather than `rasterization_2dgs`, which sidesteps its pitfalls (it pads odd
channel counts with uninitialised memory after the depth channel, rotates normals with camera 0 only,
squeezes surf_normals for one camera and blends splat-centre depth) and makes the outputs mean what the
torch backend computes:
- channel padding: we pad with zeros ourselves, *before* the depth channel, so the kernel's
  distortion and median (which read the last channel) see the splat depth, never garbage;
- normals: taken straight from the kernel, i.e. in the camera frame (no rotation with camera 0);
- no surf_normals squeeze: normals from depth are computed by depth_normals.py for both backends;
- splat-centre depth: gsplat only composites per-splat constants, so we composite the per-splat
  inverse-depth plane r_i (1/z_i(P) = r_i . P, exact for planar splats) as 3 extra channels and
  turn it into intersection depth per pixel (interface.finish_render); the median surfel's id
  comes from a second, forward-only 1-channel pass, and its intersection depth is evaluated in torch.
- detached features (semantics) cost a second kernel call; RasterizerConfig.semantic_pass="merged" moves their gradient
  into the main pass as zero-valued channels (x - x.detach()) and keeps only a forward-only call for the
  values, saving the second backward.
- densification gradient: our own zero perturbation of the ray transform (projection.perturb_centre),
  not gsplat's racy `gradient_2dgs` buffer.
Everything runs in float32 (gsplat's kernels are float32 only); float64 inputs are cast.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from jaxtyping import Float
from torch import Tensor

from atlasgs_ns.render.compiled import maybe_compiled

from .config import RasterizerConfig
from .projection import TILE_SIZE, homography_and_inverse_depth, perturb_centre
from .types import RawRender

GSPLAT_CHANNELS = (1, 2, 3, 4, 8, 16, 32, 64, 128, 256, 512)
MAX_EXACT_FLOAT_ID = 2**24


def supported_channel_count(n: int) -> int:
    """Smallest channel count gsplat's 2DGS kernel is compiled for that holds n channels."""
    for c in GSPLAT_CHANNELS:
        if c >= n:
            return c
    raise ValueError(f"gsplat backend: {n} channels exceed the 512 the 2DGS kernel supports")


def pack_channels(
    colors: Float[Tensor, "N C"], last: Optional[Float[Tensor, "N"]] = None
) -> Float[Tensor, "N P"]:
    """[colors, zero padding, last] with a supported width; `last` (the depth) stays the last channel."""
    n_last = 0 if last is None else 1
    total = supported_channel_count(colors.shape[1] + n_last)
    pad = colors.new_zeros(colors.shape[0], total - colors.shape[1] - n_last)
    parts = [colors, pad] + ([] if last is None else [last[:, None]])
    return torch.cat(parts, dim=-1)


def ids_from_median_channel(median: Float[Tensor, "H W 1"]) -> Tensor:
    """The id pass stores (surfel id + 1) as float; 0 means no contributing surfel -> -1."""
    return torch.round(median[..., 0]).long() - 1


def main_pass_inputs(
    ray_transforms: Float[Tensor, "N 3 3"],
    densify: Float[Tensor, "N 2"],
    features: Float[Tensor, "N C"],
    depths: Float[Tensor, "N"],
    merged_features: Optional[Float[Tensor, "N E"]],
) -> tuple:
    """(ray transforms carrying the densification perturbation, per-surfel inverse-depth planes, packed
    channels of the main pass: features, r (3), merged semantics): the per-surfel math between projection
    and rasterization, a function of tensors alone so that training steps can run it compiled."""
    T = perturb_centre(ray_transforms, densify)
    _, inv_depth = homography_and_inverse_depth(T)
    main = [features, inv_depth]
    if merged_features is not None:
        # Channels of value exactly 0 whose gradient is w_i * dL/dC: the detached-weight gradient of the
        # semantics, riding on the main pass's backward; with zero values they add nothing to the geometry.
        main.append(merged_features - merged_features.detach())
    return T, inv_depth, pack_channels(torch.cat(main, dim=-1), depths)


def rasterize_gsplat(
    means: Float[Tensor, "N 3"],
    quats: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 2"],
    opacities: Float[Tensor, "N"],
    features: Float[Tensor, "N C"],
    viewmat: Float[Tensor, "4 4"],
    K: Float[Tensor, "3 3"],
    width: int,
    height: int,
    near: float,
    far: float,
    detached_features: Optional[Float[Tensor, "N E"]] = None,
    need_distortion: bool = True,
    need_median: bool = True,
    config: Optional[RasterizerConfig] = None,
) -> RawRender:
    from gsplat.cuda._wrapper import (
        fully_fused_projection_2dgs,
        isect_offset_encode,
        isect_tiles,
        rasterize_to_pixels_2dgs,
    )

    config = config or RasterizerConfig()
    f32 = torch.float32
    means, quats, scales, opacities, features = (x.to(f32) for x in (means, quats, scales, opacities, features))
    viewmat, K = viewmat.to(f32), K.to(f32)
    N, C = features.shape
    scales3 = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=-1)  # third scale unused by 2DGS

    radii, means2d, depths, ray_transforms, normals = fully_fused_projection_2dgs(
        means, quats, scales3, viewmat[None], K[None], width, height,
        near_plane=near, far_plane=far, radius_clip=config.radius_clip, packed=False,
    )
    radii = torch.where(radii > 0, radii, torch.zeros_like(radii))  # [1, N]
    tiles_x, tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    _, isect_ids, flatten_ids = isect_tiles(
        means2d, radii, depths, TILE_SIZE, tiles_x, tiles_y, packed=False, n_cameras=1
    )
    offsets = isect_offset_encode(isect_ids, 1, tiles_x, tiles_y)

    densify = torch.zeros(N, 2, dtype=f32, device=means.device, requires_grad=torch.is_grad_enabled())
    dummy = torch.zeros(1, N, 2, dtype=f32, device=means.device)

    def run(colors: Tensor, geometry_grad: bool, distloss: bool):
        g = (lambda x: x) if geometry_grad else (lambda x: x.detach())
        return rasterize_to_pixels_2dgs(
            g(means2d), g(T)[None], colors[None].contiguous(), g(opacities)[None], g(normals),
            dummy, width, height, TILE_SIZE, offsets, flatten_ids, distloss=distloss,
        )

    if config.semantic_pass not in ("separate", "merged"):
        raise ValueError(f"gsplat backend: semantic_pass must be 'separate' or 'merged', got {config.semantic_pass!r}")
    merged = detached_features is not None and config.semantic_pass == "merged" and torch.is_grad_enabled()
    det = None if detached_features is None else detached_features.to(f32)
    prepare = maybe_compiled(main_pass_inputs, config.compile, dynamic=True)
    T, inv_depth, colors = prepare(ray_transforms[0], densify, features, depths[0], det if merged else None)
    render, alpha, render_normals, distort, _ = run(colors, True, need_distortion)
    render, alpha, render_normals = render[0], alpha[0], render_normals[0]

    median_ids = None
    if need_median:
        if N + 1 >= MAX_EXACT_FLOAT_ID:
            raise ValueError(f"gsplat backend: median depth needs N < {MAX_EXACT_FLOAT_ID - 1} surfels, got {N}")
        with torch.no_grad():
            id_channel = torch.arange(1, N + 1, device=means.device, dtype=f32)[:, None]
            _, _, _, _, median = run(id_channel, False, False)
        median_ids = ids_from_median_channel(median[0])

    detached = None
    if det is not None and merged:
        with torch.no_grad():
            values = run(pack_channels(det.detach()), False, False)[0][0, ..., : det.shape[1]]
        detached = values + render[..., C + 3 : C + 3 + det.shape[1]]
    elif det is not None:
        detached = run(pack_channels(det), False, False)[0][0, ..., : det.shape[1]]

    return RawRender(
        features=render[..., :C],
        alpha=alpha,
        normals=render_normals,
        inverse_depth_coeffs=render[..., C : C + 3],
        median_ids=median_ids,
        distortion=distort[0] if need_distortion else None,
        detached_features=detached,
        inverse_depth_per_surfel=inv_depth,
        means2d=densify,
        radii=radii[0],
    )
