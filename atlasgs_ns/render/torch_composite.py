"""Tile compositing of the pure-torch surfel rasterizer as one custom autograd Function.

Forward (no autograd graph), one step per chunk of `chunk` surfels of every still-active tile's
front-to-back list (tiles split into groups of at most `max_pairs` (pixel, surfel) pairs):
1. a cheap dense test on all pairs of the step (one bmm plus a few compares, with a small safety
   margin) keeps the candidates that can reach alpha >= 1/255 on pixels not yet terminated
   (typically 5-15 % of the pairs);
2. everything else runs on the flat list of candidates, ordered by (pixel, list position): exact
   gsplat 1.4.0 2DGS math (ray-splat intersection, low-pass filter, alpha clamp, skip below 1/255,
   stop before T would fall to 1e-4), transmittance as a segmented (per pixel) cumsum of
   log(1 - alpha), and index_add accumulation of the weighted channels.
Per included pair it saves the pixel, the surfel, T before it and sum_{j<k} w_j d_j (16 bytes in
float32): nothing of size pixels x list length.

Backward walks the steps back to front and recomputes alpha of the included pairs. The suffix sums
S_k = sum_{j>k} w_j dL/dw_j come from a per-pixel running sum over later steps plus a segmented
reverse cumsum inside the step (float64): no division by (1 - alpha) to recover T. With
w_k = alpha_k T_k, dL/dalpha_k = T_k dL/dw_k - S_k / (1 - alpha_k).

Distortion (gsplat's L1 form): dist = 2 sum_k w_k (d_k A_k - B_k), A_k = sum_{j<k} w_j = 1 - T_k,
B_k = sum_{j<k} w_j d_j; hence, with W = sum w and WD = sum w d per pixel,
d dist / d w_k = 2 (2 d_k A_k - 2 B_k + WD - d_k W) and d dist / d d_k = 2 w_k (2 A_k + w_k - W).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from jaxtyping import Float, Int
from torch import Tensor
from torch.autograd.function import once_differentiable

from .config import DEFAULT_MAX_PAIRS
from .projection import ALPHA_MAX, ALPHA_MIN, FILTER_INV_SQUARE, TILE_SIZE, TRANSMITTANCE_MIN


@dataclass
class TileBins:
    """Which surfels each screen tile composites, front to back."""

    table: Int[Tensor, "n_tiles L"]  # surfel ids front to back per tile; padding = N (a null surfel)
    counts: Int[Tensor, "n_tiles"]
    tiles_x: int
    tiles_y: int


LOG_T_MIN = math.log(TRANSMITTANCE_MIN)
# Relative + absolute slack of the candidate test (it runs on products, the exact test on quotients).
CANDIDATE_SLACK = 1e-3


@dataclass
class CompositeResult:
    channels: Float[Tensor, "H W D"]  # sum_i w_i * channel_i (includes a leading alpha channel)
    detached: Optional[Float[Tensor, "H W E"]]
    distortion: Optional[Float[Tensor, "H W 1"]]
    median_ids: Int[Tensor, "H W"]  # surfel id of the median-depth surfel, -1 = none


def tile_pixels(
    tiles_x: int, n_tiles: int, width: int, height: int, like: Tensor, tile_size: int = TILE_SIZE
) -> tuple[Float[Tensor, "T P 3"], Tensor]:
    """Homogeneous pixel centres of every tile ([n_tiles, tile_size^2, 3], row-major inside a tile)
    and which of them lie in the image."""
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


def segment_starts(seg: Int[Tensor, "M"]) -> Int[Tensor, "M"]:
    """For a sorted key, the position of the first element with the same key, per element."""
    M = seg.numel()
    first = torch.ones(M, dtype=torch.bool, device=seg.device)
    first[1:] = seg[1:] != seg[:-1]
    pos = torch.arange(M, device=seg.device) * first
    return torch.cummax(pos, dim=0).values


def segmented_exclusive_cumsum(x: Float[Tensor, "M"], starts: Int[Tensor, "M"]) -> Float[Tensor, "M"]:
    """sum of the earlier elements of the same segment (float64 inside: one cumsum over all segments)."""
    x64 = x.double()
    ex = torch.cumsum(x64, 0) - x64
    return (ex - ex[starts]).to(x.dtype)


@dataclass
class _Step:
    """Included (pixel, surfel) pairs of one step, ordered by pixel then list position."""

    pixel: Int[Tensor, "M"]  # flat pixel row in [n_tiles * tile_size^2]
    surfel: Int[Tensor, "M"]
    t_before: Float[Tensor, "M"]
    wd_before: Optional[Float[Tensor, "M"]]  # sum_{j<k} w_j d_j (distortion only)


@dataclass
class _Surfels:
    """Per-surfel tables, channel-major ([*, N + 1]) so that gathers and scatters run along dim 1;
    column N is a null surfel with opacity 0 (the padding of the tile table)."""

    W: Float[Tensor, "9 N1"]  # homography, row-major (r * 3 + c)
    xy: Float[Tensor, "2 N1"]
    op: Float[Tensor, "N1"]
    ch: Float[Tensor, "D N1"]
    dep: Float[Tensor, "N1"]
    det: Optional[Float[Tensor, "E N1"]]
    W_rows: Float[Tensor, "N1 9"]  # the same homographies row-major per surfel, for the dense test
    xy_rows: Float[Tensor, "N1 2"]

    @staticmethod
    def of(H, xy, op, ch, dep, det) -> "_Surfels":
        null_h = H.new_zeros(1, 3, 3)
        null_h[0, 2, 2] = 1.0
        W_rows = torch.cat([H, null_h]).reshape(-1, 9)
        pad = lambda x: torch.cat([x, x.new_zeros(1, *x.shape[1:])])
        xy_rows = pad(xy)
        return _Surfels(W_rows.t().contiguous(), xy_rows.t().contiguous(), pad(op), pad(ch).t().contiguous(),
                        pad(dep), None if det is None else pad(det).t().contiguous(), W_rows, xy_rows)


@dataclass
class _PairAlpha:
    q: Float[Tensor, "3 M"]  # P @ W: numerators of (u, v) and their denominator (0 replaced by 1)
    dx: Float[Tensor, "M"]  # surfel centre minus pixel centre
    dy: Float[Tensor, "M"]
    s3d: Float[Tensor, "M"]
    s2d: Float[Tensor, "M"]
    vis: Float[Tensor, "M"]  # exp(-sigma)
    raw: Float[Tensor, "M"]  # opacity * vis (before the clamp)
    alpha: Float[Tensor, "M"]  # clamped, 0 where invalid
    valid: Tensor


def _pair_alpha(sf: _Surfels, pix: Float[Tensor, "2 R"], gp: Tensor, sid: Tensor) -> _PairAlpha:
    """gsplat's per-pixel alpha for a flat list of (pixel row, surfel) pairs."""
    Ws = sf.W.index_select(1, sid)
    px, py = pix.index_select(1, gp).unbind(0)
    q = torch.addcmul(torch.addcmul(Ws[6:9], Ws[0:3], px), Ws[3:6], py)  # [3, M]
    den = q[2]
    nonzero = den != 0
    den = torch.where(nonzero, den, torch.ones_like(den))
    s3d = (q[0] * q[0] + q[1] * q[1]) / (den * den)
    cx, cy = sf.xy.index_select(1, sid).unbind(0)
    dx, dy = cx - px, cy - py
    s2d = FILTER_INV_SQUARE * (dx * dx + dy * dy)
    vis = torch.exp(-0.5 * torch.minimum(s3d, s2d))
    raw = sf.op.index_select(0, sid) * vis
    alpha = raw.clamp_max(ALPHA_MAX)
    valid = nonzero & (alpha >= ALPHA_MIN)
    alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
    return _PairAlpha(torch.stack([q[0], q[1], den]), dx, dy, s3d, s2d, vis, raw, alpha, valid)


def _candidates(P, Wm, xy, op, done, tile_size) -> Int[Tensor, "M"]:
    """Dense test of one step: flat indices into [A, P, K] of the pairs that may reach alpha >= 1/255.

    The exact test needs min(s3d, s2d) <= 2 log(255 opacity); here it runs on products instead of
    quotients (with CANDIDATE_SLACK), and s2d = 2 (dx^2 + dy^2) is separable over the tile's pixel
    columns and rows.
    """
    A, Pn, _ = P.shape
    K = Wm.shape[1]
    q = torch.bmm(P, Wm.reshape(A, K, 3, 3).permute(0, 2, 3, 1).reshape(A, 3, 3 * K)).reshape(A, Pn, 3, K)
    thr = 2.0 * torch.log(op * (1.0 / ALPHA_MIN))  # -inf for the null surfel
    thr = thr + CANDIDATE_SLACK * (1.0 + thr.abs())
    q0, q1, den = q.unbind(2)
    near3 = torch.addcmul(q0 * q0, q1, q1) <= (den * den) * thr[:, None, :]
    xs, ys = P[:, :tile_size, 0], P[:, ::tile_size, 1]  # pixel columns and rows of each tile: [A, ts]
    dx2 = (xy[:, None, :, 0] - xs[:, :, None]).square_()
    dy2 = (xy[:, None, :, 1] - ys[:, :, None]).square_()
    near2 = (dy2[:, :, None, :] + dx2[:, None, :, :]).reshape(A, Pn, K) <= (thr / FILTER_INV_SQUARE)[:, None, :]
    cand = (near3 | near2) & ~done[:, :, None]
    return torch.nonzero(cand.reshape(-1)).squeeze(1)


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
    def forward(ctx, H, xy, op, ch, dep, det, bins, width, height, need_distortion, chunk, max_pairs, state):
        # det (detached channels) comes in detached; _DetachedComposite gives it its gradient.
        N, D = ch.shape
        dev, dt = ch.device, ch.dtype
        table, counts = bins.table, bins.counts
        n_tiles, L = table.shape
        pix, inside = tile_pixels(bins.tiles_x, n_tiles, width, height, ch)
        n_px = pix.shape[1]
        ts = int(round(math.sqrt(n_px)))
        pixT = pix.reshape(-1, 3)[:, :2].t().contiguous()  # [2, R]
        sf = _Surfels.of(H, xy, op, ch, dep, det)

        R = n_tiles * n_px
        acc = torch.zeros(D, R, device=dev, dtype=dt)
        acc_det = None if det is None else torch.zeros(det.shape[1], R, device=dev, dtype=dt)
        dist = torch.zeros(R, device=dev, dtype=dt) if need_distortion else None
        wd_sum = torch.zeros(R, device=dev, dtype=dt)
        log_t = torch.zeros(R, device=dev, dtype=dt)
        done = ~inside  # [n_tiles, n_px]; done_flat is a view of it
        done_flat = done.view(-1)
        median = torch.full((R,), -1, dtype=torch.long, device=dev)
        last = torch.empty(R, dtype=torch.long, device=dev)
        stopped = torch.zeros(R + 1, dtype=torch.bool, device=dev)  # slot R: where pairs that go on write
        saved: list[_Step] = []

        for c0, c1, act in _steps(counts, done, L, chunk, n_px, max_pairs):
            ids = table[act, c0:c1]  # [A, K]
            K = ids.shape[1]
            f = _candidates(pix[act], sf.W_rows[ids], sf.xy_rows[ids], sf.op[ids], done[act], ts)
            k, ap = f % K, f // K
            a = ap // n_px
            sid = ids.reshape(-1).index_select(0, a * K + k)
            gp = act.index_select(0, a) * n_px + (ap - a * n_px)
            pr = _pair_alpha(sf, pixT, gp, sid)
            la = torch.log1p(-pr.alpha)
            starts = segment_starts(gp)
            log_before = log_t.index_select(0, gp) + segmented_exclusive_cumsum(la, starts)
            included = pr.valid & (log_before + la > LOG_T_MIN)
            t_before = torch.exp(log_before)
            w = torch.where(included, pr.alpha * t_before, torch.zeros_like(t_before))

            acc.index_add_(1, gp, sf.ch.index_select(1, sid) * w)
            if acc_det is not None:
                acc_det.index_add_(1, gp, sf.det.index_select(1, sid) * w)
            wd_before = None
            if need_distortion:
                wd = w * sf.dep.index_select(0, sid)
                wd_before = wd_sum.index_select(0, gp) + segmented_exclusive_cumsum(wd, starts)
                dist.index_add_(0, gp, 2.0 * (wd * (1.0 - t_before) - w * wd_before))
                wd_sum.index_add_(0, gp, wd)
            log_t.index_add_(0, gp, torch.where(included, la, torch.zeros_like(la)))
            # index writes, not boolean masks: a mask's size would have to be read back from the device
            stopped[torch.where(pr.valid & ~included, gp, R)] = True
            done_flat |= stopped[:R]
            # median: the last included pair entered with T > 0.5, per pixel
            med = included & (t_before > 0.5)
            order = torch.where(med, torch.arange(f.numel(), device=dev), torch.full_like(f, -1))
            last.fill_(-1).scatter_reduce_(0, gp, order, "amax")
            if f.numel() > 0:
                median = torch.where(last >= 0, sid.index_select(0, last.clamp_min(0)), median)

            if not state.keep:
                continue
            keep = included.nonzero().squeeze(1)
            sel = lambda x: x.index_select(0, keep)
            saved.append(_Step(sel(gp), sel(sid), sel(t_before), None if wd_before is None else sel(wd_before)))

        ctx.mark_non_differentiable(median)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(H, xy, op, ch, dep, det)
        ctx.steps = saved
        state.steps, state.surfels, state.pixels = saved, sf, pixT
        ctx.bins, ctx.width, ctx.height, ctx.need_distortion = bins, width, height, need_distortion
        ctx.w_total = acc[0].clone() if need_distortion else None  # channel 0 is all ones
        ctx.wd_total = wd_sum if need_distortion else None
        tiled = lambda x: x.t().reshape(n_tiles, n_px, -1)
        return (tiled(acc), None if acc_det is None else tiled(acc_det),
                None if dist is None else dist.reshape(n_tiles, n_px), median.reshape(n_tiles, n_px))

    @staticmethod
    @once_differentiable
    def backward(ctx, g_acc, g_det, g_dist, _g_median):
        H, xy, op, ch, dep, det = ctx.saved_tensors
        bins = ctx.bins
        N, D = ch.shape
        dev, dt = ch.device, ch.dtype
        n_tiles = bins.table.shape[0]
        pix, _ = tile_pixels(bins.tiles_x, n_tiles, ctx.width, ctx.height, ch)
        n_px = pix.shape[1]
        R = n_tiles * n_px
        pixT = pix.reshape(-1, 3)[:, :2].t().contiguous()
        sf = _Surfels.of(H, xy, op, ch, dep, det)
        g_acc = torch.zeros(D, R, device=dev, dtype=dt) if g_acc is None else g_acc.reshape(R, D).t().contiguous()
        use_dist = ctx.need_distortion and g_dist is not None
        g_dist = g_dist.reshape(R) if use_dist else None

        # per-surfel gradient rows: homography (9), centre (2), opacity (1), channels (D), depth (1)
        n_rows = 12 + D + (1 if use_dist else 0)
        grads = torch.zeros(n_rows, N + 1, device=dev, dtype=dt)
        later = torch.zeros(R, device=dev, dtype=torch.float64)  # sum over later steps of w_j dL/dw_j
        seg_total = torch.zeros(R, device=dev, dtype=torch.float64)

        for st in reversed(ctx.steps):
            gp, s, t = st.pixel, st.surfel, st.t_before
            if gp.numel() == 0:
                continue
            pr = _pair_alpha(sf, pixT, gp, s)
            alpha = pr.alpha
            w = alpha * t
            ga = g_acc.index_select(1, gp)  # [D, M]
            gw = (ga * sf.ch.index_select(1, s)).sum(0)  # dL/dw
            rows = [None, None, None, ga * w]
            if use_dist:
                gd, d = g_dist.index_select(0, gp), sf.dep.index_select(0, s)
                W_tot, WD_tot = ctx.w_total.index_select(0, gp), ctx.wd_total.index_select(0, gp)
                a_before = 1.0 - t
                gw = gw + 2.0 * gd * (2.0 * (d * a_before - st.wd_before) + WD_tot - d * W_tot)
                rows.append((2.0 * gd * w * (2.0 * a_before + w - W_tot))[None])
            wgw = (w * gw).double()
            starts = segment_starts(gp)
            seg_total.zero_().index_add_(0, gp, wgw)
            ex = torch.cumsum(wgw, 0) - wgw
            s_after = seg_total.index_select(0, gp) - (ex - ex[starts]) - wgw + later.index_select(0, gp)
            later += seg_total
            g_alpha = t * gw - (s_after / (1.0 - alpha)).to(dt)
            g_alpha = torch.where(pr.raw <= ALPHA_MAX, g_alpha, torch.zeros_like(g_alpha))

            g_sigma = -g_alpha * pr.raw  # sigma = 0.5 min(s3d, s2d), vis = exp(-sigma)
            g_s3d = torch.where(pr.s3d < pr.s2d, 0.5 * g_sigma, torch.zeros_like(g_sigma))
            g2 = (2.0 * FILTER_INV_SQUARE) * (0.5 * g_sigma - g_s3d)
            den = pr.q[2]
            r = 2.0 * g_s3d / (den * den)
            gq = torch.stack([r * pr.q[0], r * pr.q[1], -r * pr.s3d * den])  # [3, M]
            px, py = pixT.index_select(1, gp).unbind(0)
            rows[0] = torch.cat([gq * px, gq * py, gq])  # d W[r, c] = P_r dq_c
            rows[1] = torch.stack([g2 * pr.dx, g2 * pr.dy])
            rows[2] = (g_alpha * pr.vis)[None]
            grads.index_add_(1, s, torch.cat(rows))

        gH, gxy, gop, gch = grads[:9, :N], grads[9:11, :N], grads[11, :N], grads[12 : 12 + D, :N]
        gdep = grads[12 + D, :N] if use_dist else None
        return (gH.t().reshape(N, 3, 3), gxy.t(), gop, gch.t(), gdep) + (None,) * 8


class _CompositeState:
    """What _TileComposite's forward leaves for _DetachedComposite's backward."""

    keep: bool  # save the included pairs (a gradient will be asked for)
    steps: list
    surfels: "_Surfels"
    pixels: Tensor


class _DetachedComposite(torch.autograd.Function):
    """Identity on the already composited detached channels; backward: dL/d det = sum_pixels w g."""

    @staticmethod
    def forward(ctx, det, composited, state):
        ctx.state, ctx.n = state, det.shape[0]
        return composited.clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        st, N = ctx.state, ctx.n
        g = g.reshape(-1, g.shape[-1]).t().contiguous()  # [E, R]
        gdet = torch.zeros(g.shape[0], N + 1, device=g.device, dtype=g.dtype)
        for step in st.steps:
            if step.pixel.numel():
                w = _pair_alpha(st.surfels, st.pixels, step.pixel, step.surfel).alpha * step.t_before
                gdet.index_add_(1, step.surfel, g.index_select(1, step.pixel) * w)
        return gdet[:, :N].t(), None, None


def composite_tiles_fused(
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
    max_pairs: int = DEFAULT_MAX_PAIRS,
) -> CompositeResult:
    """Front-to-back alpha compositing of binned surfels with a recomputing backward (module doc).

    Gradients reach homographies, means2d, opacities, channels, depths (through the distortion) and
    detached_channels (their blending weights are constants). Memory: O(max_pairs) per step, plus
    16 bytes (float32) per included pair kept for backward when a gradient is needed.
    """
    if chunk < 1 or max_pairs < 1:
        raise ValueError(f"composite_tiles_fused: chunk and max_pairs must be >= 1, got {chunk}, {max_pairs}")
    state = _CompositeState()
    state.keep = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (homographies, means2d, opacities, channels, depths, detached_channels))
    det = None if detached_channels is None else detached_channels.detach()
    acc, acc_det, dist, median = _TileComposite.apply(
        homographies, means2d, opacities, channels, depths, det, bins, width, height, need_distortion,
        chunk, max_pairs, state,
    )
    if acc_det is not None and detached_channels.requires_grad:
        acc_det = _DetachedComposite.apply(detached_channels, acc_det, state)
    ut = lambda x: untile(x, bins.tiles_x, bins.tiles_y, width, height)
    return CompositeResult(
        channels=ut(acc),
        detached=None if acc_det is None else ut(acc_det),
        distortion=None if dist is None else ut(dist)[..., None],
        median_ids=ut(median),
    )
