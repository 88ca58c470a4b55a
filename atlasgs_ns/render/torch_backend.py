"""Pure-torch 2DGS rasterizer (CPU or any device), same math as gsplat 1.4.0's CUDA kernels.

Pipeline: project (projection.py) -> bin surfels into 16x16 tiles by their screen radius, sorted
front to back by centre depth inside each tile -> for chunks of `chunk` surfels per tile, evaluate
the ray-splat intersection for all 256 pixels x chunk surfels at once, alpha with the screen-space
low-pass filter, log-space transmittance with gsplat's skip (alpha < 1/255) and early termination
(stop before T would fall to 1e-4), and accumulate weighted channels with one batched matmul.
Tiles whose pixels are all terminated drop out of later chunks.

Two compositors compute the same thing: `composite="fused"` (default, torch_composite.py: a custom
autograd Function that recomputes in backward, memory bounded per step) and `composite="autograd"`
(`composite_tiles_autograd` below: plain autograd through every intermediate; slow, kept as the
reference the fused backward is tested against).
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from jaxtyping import Float, Int
from torch import Tensor

from atlasgs_ns.render.compiled import maybe_compiled

from .projection import (
    ALPHA_MAX,
    ALPHA_MIN,
    FILTER_INV_SQUARE,
    TILE_SIZE,
    TRANSMITTANCE_MIN,
    homography_and_inverse_depth,
    perturb_centre,
)
from .config import RasterizerConfig
from .torch_composite import CompositeResult, TileBins, composite_tiles_fused


def bin_surfels_to_tiles(
    means2d: Float[Tensor, "N 2"],
    radii: Int[Tensor, "N"],
    depths: Float[Tensor, "N"],
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> TileBins:
    """Tile rectangles exactly as gsplat's isect_tiles, each tile's list sorted by centre depth."""
    N = means2d.shape[0]
    dev = means2d.device
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    n_tiles = tiles_x * tiles_y
    with torch.no_grad():
        ids = torch.nonzero(radii > 0).squeeze(-1)
        ids = ids[torch.sort(depths[ids], stable=True).indices]
        r = radii[ids].to(torch.float32) / tile_size
        c = means2d[ids].to(torch.float32) / tile_size
        x0 = torch.floor(c[:, 0] - r).clamp(0, tiles_x).long()
        x1 = torch.ceil(c[:, 0] + r).clamp(0, tiles_x).long()
        y0 = torch.floor(c[:, 1] - r).clamp(0, tiles_y).long()
        y1 = torch.ceil(c[:, 1] + r).clamp(0, tiles_y).long()
        w = x1 - x0
        n_per = w * (y1 - y0)
        total = int(n_per.sum())
        owner = torch.repeat_interleave(torch.arange(ids.numel(), device=dev), n_per, output_size=total)
        start = torch.cumsum(n_per, 0) - n_per
        local = torch.arange(total, device=dev) - start[owner]
        tx = x0[owner] + local % w[owner]
        ty = y0[owner] + local // w[owner]
        tile = ty * tiles_x + tx
        order = torch.sort(tile, stable=True).indices  # keeps the depth order inside a tile
        tile, surfel = tile[order], ids[owner[order]]
        counts = torch.bincount(tile, minlength=n_tiles)
        L = int(counts.max()) if total > 0 else 0
        tile_start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(total, device=dev) - tile_start[tile]
        table = torch.full((n_tiles, max(L, 1)), N, dtype=torch.long, device=dev)
        table[tile, slot] = surfel
    return TileBins(table, counts, tiles_x, tiles_y)


def composite_tiles_autograd(
    homographies: Float[Tensor, "N 3 3"],
    means2d: Float[Tensor, "N 2"],
    opacities: Float[Tensor, "N"],
    channels: Float[Tensor, "N D"],
    depths: Float[Tensor, "N"],
    bins: TileBins,
    width: int,
    height: int,
    detached_channels: Optional[Float[Tensor, "N E"]] = None,
    need_distortion: bool = True,
    chunk: int = 64,
    tile_size: int = TILE_SIZE,
) -> CompositeResult:
    """Reference compositor: plain autograd through every per-pair intermediate (slow, memory-hungry)."""
    N, D = channels.shape
    dev, dt = channels.device, channels.dtype
    n_tiles, L = bins.table.shape
    P_px = tile_size * tile_size

    # Per-surfel parameters, plus a null surfel at index N (opacity 0 -> never contributes).
    null_h = torch.zeros(1, 3, 3, device=dev, dtype=dt)
    null_h[0, 2, 2] = 1.0
    H_all = torch.cat([homographies, null_h]).reshape(N + 1, 9)
    xy_all = torch.cat([means2d, means2d.new_zeros(1, 2)])
    op_all = torch.cat([opacities, opacities.new_zeros(1)])
    ch_all = torch.cat([channels, channels.new_zeros(1, D)])
    dep_all = torch.cat([depths, depths.new_zeros(1)])
    det_all = None
    if detached_channels is not None:
        det_all = torch.cat([detached_channels, detached_channels.new_zeros(1, detached_channels.shape[1])])

    # Pixel centres of every tile: [n_tiles, 256, 3].
    ly, lx = torch.meshgrid(torch.arange(tile_size, device=dev), torch.arange(tile_size, device=dev), indexing="ij")
    tid = torch.arange(n_tiles, device=dev)
    ox, oy = (tid % bins.tiles_x) * tile_size, (tid // bins.tiles_x) * tile_size
    px = (ox[:, None] + lx.reshape(1, -1)).to(dt) + 0.5
    py = (oy[:, None] + ly.reshape(1, -1)).to(dt) + 0.5
    pix = torch.stack([px, py, torch.ones_like(px)], dim=-1)
    inside = (px < width) & (py < height)

    log_t_min = math.log(TRANSMITTANCE_MIN)
    acc = torch.zeros(n_tiles, P_px, D, device=dev, dtype=dt)
    acc_det = None if det_all is None else torch.zeros(n_tiles, P_px, det_all.shape[1], device=dev, dtype=dt)
    dist = torch.zeros(n_tiles, P_px, device=dev, dtype=dt) if need_distortion else None
    wd_sum = torch.zeros(n_tiles, P_px, device=dev, dtype=dt)  # sum_j w_j d_j so far
    log_t = torch.zeros(n_tiles, P_px, device=dev, dtype=dt)
    done = ~inside
    median = torch.full((n_tiles, P_px), -1, dtype=torch.long, device=dev)

    for c0 in range(0, L, chunk):
        c1 = min(L, c0 + chunk)
        act = torch.nonzero((bins.counts > c0) & ~done.all(dim=1)).squeeze(-1)
        if act.numel() == 0:
            break
        ids = bins.table[act, c0:c1]  # [A, K]
        A, K = ids.shape
        P = pix[act]  # [A, 256, 3]
        Hm = H_all[ids].reshape(A, K, 3, 3)
        # P @ W for every surfel: [A, 256, 3, K] -> numerators of (u, v) and the common denominator.
        q = torch.matmul(P, Hm.permute(0, 2, 3, 1).reshape(A, 3, 3 * K)).reshape(A, P_px, 3, K)
        den = q[:, :, 2]
        nonzero = den != 0
        den = torch.where(nonzero, den, torch.ones_like(den))
        s3d = (q[:, :, 0] ** 2 + q[:, :, 1] ** 2) / den**2
        xy = xy_all[ids]  # [A, K, 2]
        dx = xy[:, None, :, 0] - P[:, :, 0, None]
        dy = xy[:, None, :, 1] - P[:, :, 1, None]
        s2d = FILTER_INV_SQUARE * (dx * dx + dy * dy)
        sigma = 0.5 * torch.minimum(s3d, s2d)
        alpha = (op_all[ids][:, None, :] * torch.exp(-sigma)).clamp_max(ALPHA_MAX)
        valid = nonzero & (alpha >= ALPHA_MIN) & ~done[act][:, :, None]
        alpha = torch.where(valid, alpha, torch.zeros_like(alpha))

        la = torch.log1p(-alpha)
        cs = torch.cumsum(la, dim=-1)
        log_before = log_t[act][:, :, None] + cs - la
        included = valid & (log_before + la > log_t_min)
        t_before = torch.exp(log_before)
        w = torch.where(included, alpha * t_before, torch.zeros_like(alpha))  # [A, 256, K]

        acc = acc.index_add(0, act, torch.bmm(w, ch_all[ids]))
        if acc_det is not None:
            acc_det = acc_det.index_add(0, act, torch.bmm(w.detach(), det_all[ids]))
        d = dep_all[ids][:, None, :]
        if need_distortion:
            wd = w * d
            wd_before = wd_sum[act][:, :, None] + torch.cumsum(wd, dim=-1) - wd
            dist_c = 2.0 * (wd * (1.0 - t_before) - w * wd_before).sum(-1)
            dist = dist.index_add(0, act, dist_c)
            wd_sum = wd_sum.index_add(0, act, wd.sum(-1))
        log_t = log_t.index_add(0, act, torch.where(included, la, torch.zeros_like(la)).sum(-1))
        with torch.no_grad():
            terminated = valid & ~included
            done = done.index_put((act,), done[act] | terminated.any(-1))
            med = included & (t_before > 0.5)
            k_last = (med * torch.arange(1, K + 1, device=dev)).max(-1).values  # 0 = none in chunk
            cand = ids[:, None, :].expand(A, P_px, K).gather(2, (k_last - 1).clamp_min(0)[:, :, None]).squeeze(-1)
            median = median.index_put((act,), torch.where(k_last > 0, cand, median[act]))

    def untile(x: Tensor) -> Tensor:
        x = x.reshape(bins.tiles_y, bins.tiles_x, tile_size, tile_size, *x.shape[2:])
        x = x.transpose(1, 2).reshape(bins.tiles_y * tile_size, bins.tiles_x * tile_size, *x.shape[4:])
        return x[:height, :width]

    return CompositeResult(
        channels=untile(acc),
        detached=None if acc_det is None else untile(acc_det),
        distortion=None if dist is None else untile(dist)[..., None],
        median_ids=untile(median),
    )


def composite_inputs(
    ray_transforms: Float[Tensor, "N 3 3"], densify: Float[Tensor, "N 2"], features: Float[Tensor, "N C"],
    normals: Float[Tensor, "N 3"],
) -> tuple[Float[Tensor, "N 3 3"], Float[Tensor, "N 3"], Float[Tensor, "N D"]]:
    """(homographies carrying the densification perturbation, inverse-depth planes, composited channels:
    ones, features, normals, planes): the per-surfel math between projection and compositing, tensors only,
    so that training steps compile it."""
    T = perturb_centre(ray_transforms, densify)
    W, inv_depth = homography_and_inverse_depth(T)
    ones = features.new_ones(features.shape[0], 1)
    return W, inv_depth, torch.cat([ones, features, normals, inv_depth], dim=-1)


def rasterize_torch(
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
    config: Optional[RasterizerConfig] = None,
) -> "RawRender":
    """Torch backend of `rasterize_surfels` (reads config.chunk, radius_clip, composite, max_pairs)."""
    from .projection import project_surfels
    from .types import RawRender

    config = config or RasterizerConfig()
    chunk, composite = config.chunk, config.composite
    proj = project_surfels(means, quats, scales, viewmat, K, width, height, near, far, config.radius_clip)
    densify = torch.zeros(means.shape[0], 2, dtype=means.dtype, device=means.device,
                          requires_grad=torch.is_grad_enabled())
    prepare = maybe_compiled(composite_inputs, config.compile, dynamic=True)
    W, inv_depth, channels = prepare(proj.ray_transforms, densify, features, proj.normals)
    bins = bin_surfels_to_tiles(proj.means2d.detach(), proj.radii, proj.depths.detach(), width, height)
    C = features.shape[1]
    args = (W, proj.means2d, opacities, channels, proj.depths, bins, width, height)
    if composite == "fused":
        comp = composite_tiles_fused(*args, detached_channels=detached_features,
                                     need_distortion=need_distortion, chunk=chunk, max_pairs=config.max_pairs)
    elif composite == "autograd":
        comp = composite_tiles_autograd(*args, detached_channels=detached_features,
                                        need_distortion=need_distortion, chunk=chunk)
    else:
        raise ValueError(f"rasterize_torch: unknown composite {composite!r} (fused, autograd)")
    ch = comp.channels
    return RawRender(
        features=ch[..., 1 : 1 + C],
        alpha=ch[..., :1],
        normals=ch[..., 1 + C : 4 + C],
        inverse_depth_coeffs=ch[..., 4 + C : 7 + C],
        median_ids=comp.median_ids,
        distortion=comp.distortion,
        detached_features=comp.detached,
        inverse_depth_per_surfel=inv_depth,
        means2d=densify,
        radii=proj.radii,
    )
