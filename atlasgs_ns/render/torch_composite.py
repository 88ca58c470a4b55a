"""Tile compositing of the pure-torch surfel rasterizer as one custom autograd Function.

Forward (no autograd graph): for chunk c of `chunk` surfels in every tile's front-to-back list,
evaluate all (pixel, surfel) pairs of all still-active tiles at once (in groups of at most
`max_pairs` pairs), exactly the math of gsplat 1.4.0's 2DGS kernels: ray-splat intersection,
low-pass filter, alpha clamp, skip (alpha < 1/255) and early stop (before T would fall to 1e-4).
It keeps only the per-pixel state at the start of every (chunk, tile group) step: log
transmittance, sum_j w_j d_j, done flags (a few floats per pixel and step).

Backward walks the steps back to front. Each step is recomputed from its saved start state (so
the same pairs are included as in the forward, bit for bit) and the suffix sums
S_k = sum_{j>k} w_j dL/dw_j come from a per-pixel running sum over later steps plus a reversed
cumsum inside the step: no division by (1 - alpha) to recover T, no cancellation against totals.
With w_k = alpha_k T_k, dL/dalpha_k = T_k dL/dw_k - S_k / (1 - alpha_k).

Distortion (gsplat's L1 form): dist = 2 sum_k w_k (d_k A_k - B_k), A_k = sum_{j<k} w_j = 1 - T_k,
B_k = sum_{j<k} w_j d_j; hence, with W = sum w and WD = sum w d per pixel,
d dist / d w_k = 2 (2 d_k A_k - 2 B_k + WD - d_k W) and d dist / d d_k = 2 w_k (2 A_k + w_k - W).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import torch
from jaxtyping import Float, Int
from torch import Tensor
from torch.autograd.function import once_differentiable

from .projection import ALPHA_MAX, ALPHA_MIN, FILTER_INV_SQUARE, TILE_SIZE, TRANSMITTANCE_MIN

if TYPE_CHECKING:
    from .torch_backend import TileBins

LOG_T_MIN = math.log(TRANSMITTANCE_MIN)
DEFAULT_MAX_PAIRS = 1 << 21  # (pixel, surfel) pairs per step: ~8 MB per float32 intermediate


@dataclass
class CompositeResult:
    channels: Float[Tensor, "H W D"]  # sum_i w_i * channel_i (includes a leading alpha channel)
    detached: Optional[Float[Tensor, "H W E"]]
    distortion: Optional[Float[Tensor, "H W 1"]]
    median_ids: Int[Tensor, "H W"]  # surfel id of the median-depth surfel, -1 = none


def tile_pixels(
    tiles_x: int, n_tiles: int, width: int, height: int, like: Tensor, tile_size: int = TILE_SIZE
) -> tuple[Float[Tensor, "T P 3"], Tensor]:
    """Homogeneous pixel centres of every tile ([n_tiles, tile_size^2, 3]) and which lie in the image."""
    dev, dt = like.device, like.dtype
    ly, lx = torch.meshgrid(torch.arange(tile_size, device=dev), torch.arange(tile_size, device=dev), indexing="ij")
    tid = torch.arange(n_tiles, device=dev)
    ox, oy = (tid % tiles_x) * tile_size, (tid // tiles_x) * tile_size
    px = (ox[:, None] + lx.reshape(1, -1)).to(dt) + 0.5
    py = (oy[:, None] + ly.reshape(1, -1)).to(dt) + 0.5
    inside = (px < width) & (py < height)
    return torch.stack([px, py, torch.ones_like(px)], dim=-1), inside


def untile(x: Tensor, tiles_x: int, tiles_y: int, width: int, height: int, tile_size: int = TILE_SIZE) -> Tensor:
    """[n_tiles, tile_size^2, ...] -> [height, width, ...]."""
    x = x.reshape(tiles_y, tiles_x, tile_size, tile_size, *x.shape[2:])
    x = x.transpose(1, 2).reshape(tiles_y * tile_size, tiles_x * tile_size, *x.shape[4:])
    return x[:height, :width]


@dataclass
class _Pairs:
    """Recomputed per-(pixel, surfel) quantities of one step; all [A, P, K]."""

    q0: Tensor
    q1: Tensor
    den: Tensor  # denominator with zeros replaced by 1
    s3d: Tensor
    s2d: Tensor
    dx: Tensor
    dy: Tensor
    vis: Tensor  # exp(-sigma)
    alpha: Tensor  # clamped and masked (0 where not valid)
    unclamped: Tensor  # bool: op * vis <= ALPHA_MAX
    la: Tensor  # log(1 - alpha)
    log_before: Tensor  # log T before each surfel
    valid: Tensor
    included: Tensor


def _pairs(
    P: Float[Tensor, "A P 3"],
    Hm: Float[Tensor, "A K 9"],
    xy: Float[Tensor, "A K 2"],
    op: Float[Tensor, "A K"],
    log_t: Float[Tensor, "A P"],
    done: Tensor,
) -> _Pairs:
    """Alpha and transmittance of one step, the same operations in forward and backward."""
    A, Pn, _ = P.shape
    K = Hm.shape[1]
    # P @ W for every surfel -> numerators of (u, v) and the common denominator.
    q = torch.bmm(P, Hm.reshape(A, K, 3, 3).permute(0, 2, 3, 1).reshape(A, 3, 3 * K)).reshape(A, Pn, 3, K)
    q0, q1, den = q.unbind(2)
    nonzero = den != 0
    den = torch.where(nonzero, den, torch.ones_like(den))
    s3d = (q0 * q0 + q1 * q1) / (den * den)
    dx = xy[:, None, :, 0] - P[:, :, 0, None]
    dy = xy[:, None, :, 1] - P[:, :, 1, None]
    s2d = FILTER_INV_SQUARE * (dx * dx + dy * dy)
    vis = torch.exp(-0.5 * torch.minimum(s3d, s2d))
    raw = op[:, None, :] * vis
    unclamped = raw <= ALPHA_MAX
    alpha = raw.clamp_max_(ALPHA_MAX)
    valid = nonzero & (alpha >= ALPHA_MIN) & ~done[:, :, None]
    alpha = alpha.masked_fill_(~valid, 0.0)
    la = torch.log1p(-alpha)
    log_before = torch.cumsum(la, dim=-1).sub_(la).add_(log_t[:, :, None])
    included = valid & (log_before + la > LOG_T_MIN)
    return _Pairs(q0, q1, den, s3d, s2d, dx, dy, vis, alpha, unclamped, la, log_before, valid, included)


def _reverse_exclusive_cumsum(x: Tensor) -> Tensor:
    """out[..., k] = sum_{j > k} x[..., j]."""
    return torch.flip(torch.cumsum(torch.flip(x, (-1,)), dim=-1), (-1,)) - x


def _steps(counts: Tensor, done: Tensor, L: int, chunk: int, n_px: int, max_pairs: int):
    """Yields (c0, c1, active tile ids) front to back; `done` is read when each step is reached."""
    for c0 in range(0, L, chunk):
        c1 = min(L, c0 + chunk)
        act = torch.nonzero((counts > c0) & ~done.all(dim=1)).squeeze(-1)
        if act.numel() == 0:
            return
        per = max(1, max_pairs // (n_px * (c1 - c0)))
        for g0 in range(0, act.numel(), per):
            yield c0, c1, act[g0 : g0 + per]


class _TileComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, H, xy, op, ch, dep, det, bins, width, height, need_distortion, chunk, max_pairs):
        N, D = ch.shape
        dev, dt = ch.device, ch.dtype
        table, counts = bins.table, bins.counts
        n_tiles, L = table.shape
        pix, inside = tile_pixels(bins.tiles_x, n_tiles, width, height, ch)
        n_px = pix.shape[1]
        H_all, xy_all, op_all, ch_all, dep_all, det_all = _with_null_surfel(H, xy, op, ch, dep, det)

        acc = torch.zeros(n_tiles, n_px, D, device=dev, dtype=dt)
        acc_det = None if det is None else torch.zeros(n_tiles, n_px, det.shape[1], device=dev, dtype=dt)
        dist = torch.zeros(n_tiles, n_px, device=dev, dtype=dt) if need_distortion else None
        wd_sum = torch.zeros(n_tiles, n_px, device=dev, dtype=dt)
        log_t = torch.zeros(n_tiles, n_px, device=dev, dtype=dt)
        done = ~inside
        median = torch.full((n_tiles, n_px), -1, dtype=torch.long, device=dev)
        saved = []  # per step: (c0, c1, act, log_t, wd_sum, done) at the step's start

        for c0, c1, act in _steps(counts, done, L, chunk, n_px, max_pairs):
            ids = table[act, c0:c1]  # [A, K]
            A, K = ids.shape
            P, lt0, dn0 = pix[act], log_t[act], done[act]
            wd0 = wd_sum[act]
            saved.append((c0, c1, act, lt0, wd0, dn0))
            pr = _pairs(P, H_all[ids], xy_all[ids], op_all[ids], lt0, dn0)
            t_before = torch.exp(pr.log_before)
            w = (pr.alpha * t_before).masked_fill_(~pr.included, 0.0)  # [A, P, K]

            acc.index_add_(0, act, torch.bmm(w, ch_all[ids]))
            if acc_det is not None:
                acc_det.index_add_(0, act, torch.bmm(w, det_all[ids]))
            if need_distortion:
                wd = w * dep_all[ids][:, None, :]
                wd_before = torch.cumsum(wd, dim=-1).sub_(wd).add_(wd0[:, :, None])
                dist_c = 2.0 * (wd * (1.0 - t_before) - w * wd_before).sum(-1)
                dist.index_add_(0, act, dist_c)
                wd_sum.index_add_(0, act, wd.sum(-1))
            log_t.index_add_(0, act, pr.la.masked_fill(~pr.included, 0.0).sum(-1))
            terminated = pr.valid & ~pr.included
            done[act] = dn0 | terminated.any(-1)
            med = pr.included & (t_before > 0.5)
            k_last = (med * torch.arange(1, K + 1, device=dev)).max(-1).values  # 0 = none in this step
            cand = ids.gather(1, (k_last - 1).clamp_min(0))
            median[act] = torch.where(k_last > 0, cand, median[act])

        ctx.mark_non_differentiable(median)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(H, xy, op, ch, dep, det)
        ctx.saved_steps = saved
        ctx.bins, ctx.width, ctx.height, ctx.need_distortion = bins, width, height, need_distortion
        ctx.w_total = acc[..., 0].clone() if need_distortion else None  # channel 0 is all ones
        ctx.wd_total = wd_sum if need_distortion else None
        return acc, acc_det, dist, median

    @staticmethod
    @once_differentiable
    def backward(ctx, g_acc, g_det, g_dist, _g_median):
        H, xy, op, ch, dep, det = ctx.saved_tensors
        bins, need_distortion = ctx.bins, ctx.need_distortion
        N, D = ch.shape
        dev, dt = ch.device, ch.dtype
        table = bins.table
        n_tiles = table.shape[0]
        pix, _ = tile_pixels(bins.tiles_x, n_tiles, ctx.width, ctx.height, ch)
        n_px = pix.shape[1]
        H_all, xy_all, op_all, ch_all, dep_all, det_all = _with_null_surfel(H, xy, op, ch, dep, det)
        if g_acc is None:
            g_acc = torch.zeros(n_tiles, n_px, D, device=dev, dtype=dt)
        use_dist = need_distortion and g_dist is not None
        use_det = det is not None and g_det is not None and ctx.needs_input_grad[5]

        gH = torch.zeros(N + 1, 9, device=dev, dtype=dt)
        gxy = torch.zeros(N + 1, 2, device=dev, dtype=dt)
        gop = torch.zeros(N + 1, device=dev, dtype=dt)
        gch = torch.zeros(N + 1, D, device=dev, dtype=dt)
        gdep = torch.zeros(N + 1, device=dev, dtype=dt) if use_dist else None
        gdet = torch.zeros(N + 1, det.shape[1], device=dev, dtype=dt) if use_det else None
        suffix = torch.zeros(n_tiles, n_px, device=dev, dtype=dt)  # sum over later steps of w_j dL/dw_j

        for c0, c1, act, lt0, wd0, dn0 in reversed(ctx.saved_steps):
            ids = table[act, c0:c1]
            A, K = ids.shape
            flat = ids.reshape(-1)
            P = pix[act]
            xy_k, op_k, ch_k = xy_all[ids], op_all[ids], ch_all[ids]
            pr = _pairs(P, H_all[ids], xy_k, op_k, lt0, dn0)
            t_before = torch.exp(pr.log_before)
            w = (pr.alpha * t_before).masked_fill_(~pr.included, 0.0)
            ga = g_acc[act]  # [A, P, D]
            gw = torch.bmm(ga, ch_k.transpose(1, 2))  # dL/dw [A, P, K]
            gch.index_add_(0, flat, torch.bmm(w.transpose(1, 2), ga).reshape(A * K, D))
            if use_det:
                gdet.index_add_(0, flat, torch.bmm(w.transpose(1, 2), g_det[act]).reshape(A * K, -1))
            if use_dist:
                gd = g_dist[act][:, :, None]
                d = dep_all[ids][:, None, :]
                W_tot = ctx.w_total[act][:, :, None]
                WD_tot = ctx.wd_total[act][:, :, None]
                wd = w * d
                b_before = torch.cumsum(wd, dim=-1).sub_(wd).add_(wd0[:, :, None])
                a_before = 1.0 - t_before
                gw += 2.0 * gd * (2.0 * (d * a_before - b_before) + WD_tot - d * W_tot)
                gdep.index_add_(0, flat, (2.0 * gd * w * (2.0 * a_before + w - W_tot)).sum(1).reshape(-1))
            wgw = w * gw
            s_after = _reverse_exclusive_cumsum(wgw).add_(suffix[act][:, :, None])
            suffix.index_add_(0, act, wgw.sum(-1))
            g_alpha = t_before * gw - s_after / (1.0 - pr.alpha)
            g_alpha.masked_fill_(~(pr.included & pr.unclamped), 0.0)

            gop.index_add_(0, flat, (g_alpha * pr.vis).sum(1).reshape(-1))
            g_sigma = -g_alpha * op_k[:, None, :] * pr.vis  # sigma = 0.5 min(s3d, s2d)
            use3 = pr.s3d < pr.s2d
            g_s3d = torch.where(use3, 0.5 * g_sigma, torch.zeros_like(g_sigma))
            g_s2d = 0.5 * g_sigma - g_s3d
            g2 = (2.0 * FILTER_INV_SQUARE) * g_s2d
            gxy.index_add_(0, flat, torch.stack([(g2 * pr.dx).sum(1), (g2 * pr.dy).sum(1)], -1).reshape(-1, 2))
            r = 2.0 * g_s3d / (pr.den * pr.den)
            gq = torch.stack([r * pr.q0, r * pr.q1, -r * pr.s3d * pr.den], dim=2)  # [A, P, 3, K]
            gW = torch.bmm(P.transpose(1, 2), gq.reshape(A, n_px, 3 * K))  # [A, 3 (row), 3 (col) * K]
            gH.index_add_(0, flat, gW.reshape(A, 3, 3, K).permute(0, 3, 1, 2).reshape(A * K, 9))

        return (gH[:N].reshape(N, 3, 3), gxy[:N], gop[:N], gch[:N], None if gdep is None else gdep[:N],
                None if gdet is None else gdet[:N], None, None, None, None, None, None)


def _with_null_surfel(H, xy, op, ch, dep, det):
    """Append surfel N with opacity 0 (the padding of the tile table; it never contributes)."""
    N = ch.shape[0]
    null_h = H.new_zeros(1, 3, 3)
    null_h[0, 2, 2] = 1.0
    H_all = torch.cat([H, null_h]).reshape(N + 1, 9)
    pad = lambda x: torch.cat([x, x.new_zeros(1, *x.shape[1:])])
    return H_all, pad(xy), pad(op), pad(ch), pad(dep), None if det is None else pad(det)


def composite_tiles_fused(
    homographies: Float[Tensor, "N 3 3"],
    means2d: Float[Tensor, "N 2"],
    opacities: Float[Tensor, "N"],
    channels: Float[Tensor, "N D"],
    depths: Float[Tensor, "N"],
    bins: "TileBins",
    width: int,
    height: int,
    detached_channels: Optional[Float[Tensor, "N E"]] = None,
    need_distortion: bool = True,
    chunk: int = 64,
    max_pairs: int = DEFAULT_MAX_PAIRS,
) -> CompositeResult:
    """Front-to-back alpha compositing of binned surfels with a recomputing backward (module doc).

    Gradients reach homographies, means2d, opacities, channels, depths (through the distortion) and
    detached_channels (their blending weights are constants). Memory: O(max_pairs) per step plus
    a few floats per pixel and step.
    """
    if chunk < 1 or max_pairs < 1:
        raise ValueError(f"composite_tiles_fused: chunk and max_pairs must be >= 1, got {chunk}, {max_pairs}")
    acc, acc_det, dist, median = _TileComposite.apply(
        homographies, means2d, opacities, channels, depths, detached_channels, bins, width, height, need_distortion,
        chunk, max_pairs,
    )
    ut = lambda x: untile(x, bins.tiles_x, bins.tiles_y, width, height)
    return CompositeResult(
        channels=ut(acc),
        detached=None if acc_det is None else ut(acc_det),
        distortion=None if dist is None else ut(dist)[..., None],
        median_ids=ut(median),
    )
