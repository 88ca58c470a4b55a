"""Scale and shift of each image's affine-invariant depth prior, judged by their conditioning, refined jointly over
all views (beyond the paper).

A least-squares scale and shift fitted to the few SfM points of one view over a narrow depth range is
ill-conditioned: a heavy-tailed point or two turns the line about the points' mean depth, and the fit, exact at
the points, is off by decimetres at the view's other depths. `fit_conditioned` therefore starts from the median
depth ratio, and keeps a shift only where the references' depth spread determines it to within
MAX_PREDICTED_ERROR over the view's whole prior range (else scale only). `refine_jointly` then fits all views'
scales and shifts at once: overlapping views must agree on the surface their priors back-project to (dense
correspondences over each view's whole depth range, which determine the shift) and every view on its SfM points
(which give the metric scale), both with a Cauchy loss, so that views with few or no SfM points are aligned
through their overlap with the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

MIN_RELATIVE_NOISE = 0.005
"""Floor on the references' relative scatter (0.5 % of the depth): an exact fit must not read as infinitely precise."""
MAX_PREDICTED_ERROR = 0.01
"""A fitted shift is kept only when the fit's standard error stays under this fraction of the depth over the
view's prior range (2nd-98th percentile); otherwise the references cannot tell the shift from the scale."""
F_SHIFT = 10.0
"""A shift the references cannot pin down over the view's range is still kept when it lowers their residual sum
by more than this many residual variances (an F statistic of 10: far beyond chance, a shift the data show)."""
ROBUST_SCALE = 0.02
"""Cauchy scale of the joint fit's relative depth residuals: a monocular prior's smooth error is a few per cent."""
OVERLAP_WEIGHT = 20.0
"""A view's cross-view term weighs as much as this many SfM points (shared by its overlapping views): more than the
handful of a sparse view, so its shift follows the wide-range overlap; fewer than the hundreds of a well-observed
view, whose metric scale stays its own points'."""
SAMPLES_PER_VIEW = 512
"""About this many pixels of each view (a regular grid) enter the joint fit, whatever the image size."""
MAX_PARTNERS = 6
"""Overlapping views per view in the joint fit (the most overlapping first)."""
MIN_OVERLAP = 0.1
"""A pair of views overlaps when at least this fraction of one's samples projects into the other."""


@dataclass
class ConditionedFit:
    scale: float
    shift: float
    keep: np.ndarray
    """[M] bool: the references within 3 robust deviations of the fit."""
    shift_fitted: bool
    """False: the references' depth spread could not determine a shift; scale only (shift 0)."""


def sample_bilinear(image: np.ndarray, valid: np.ndarray, xy: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Bilinear samples [M] of `image` at COLMAP pixel coordinates `xy` [M,2] (pixel centres at +0.5),
    and whether all four neighbours were valid and inside the image."""
    h, w = image.shape
    x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    fx, fy = x - x0, y - y0
    corners = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)),
               (y0 + 1, x0, (1 - fx) * fy), (y0 + 1, x0 + 1, fx * fy)]
    values = sum(weight * image[r, c].astype(np.float64) for r, c, weight in corners)
    ok = inside & np.logical_and.reduce([valid[r, c] for r, c, _ in corners])
    return values, ok


def _weighted_affine(source: np.ndarray, target: np.ndarray) -> Tuple[float, float, np.ndarray]:
    """(a, b, inverse normal matrix [2, 2]) minimising sum(((a s + b - t) / t)^2)."""
    design = np.stack([source / target, 1.0 / target], axis=1)
    normal = design.T @ design
    inverse = np.linalg.pinv(normal)
    a, b = inverse @ (design.T @ np.ones(len(target)))
    return float(a), float(b), inverse


def _scale_only(s: np.ndarray, t: np.ndarray, iterations: int) -> Tuple[float, np.ndarray]:
    """Median depth ratio and its inliers (relative residual within 3 robust deviations, at least 1 %)."""
    a = float(np.median(t / s))
    keep = np.ones(len(t), dtype=bool)
    for _ in range(iterations):
        residual = (a * s - t) / t
        sigma = max(1.4826 * float(np.median(np.abs(residual[keep]))), MIN_RELATIVE_NOISE)
        keep = np.abs(residual) <= max(3.0 * sigma, 0.01)
        if not keep.any():
            break
        a = float(np.median(t[keep] / s[keep]))
    return a, keep


def fit_conditioned(source: Float[np.ndarray, "m"], target: Float[np.ndarray, "m"],
                    source_range: Tuple[float, float], min_points: int = 8,
                    iterations: int = 4) -> Optional[ConditionedFit]:
    """target ~ a * source + b (relative residuals) on the inliers of the median depth ratio. The shift is kept when
    the references determine it: the fit's standard error over `source_range` (the view's prior values, low and
    high) stays under MAX_PREDICTED_ERROR of the depth, or the shift lowers the residuals significantly (F > F_SHIFT:
    a real shift, seen by references spread in depth). Otherwise a = the median ratio, b = 0. None with fewer than
    `min_points` positive references (or inliers) or a non-increasing fit."""
    ok = np.isfinite(source) & np.isfinite(target) & (source > 0) & (target > 0)
    if ok.sum() < min_points:
        return None
    s, t = source[ok].astype(np.float64), target[ok].astype(np.float64)
    ratio, keep = _scale_only(s, t, iterations)
    if keep.sum() < min_points:
        return None
    a, b, fitted = ratio, 0.0, False
    for _ in range(iterations):
        a2, b2, inverse = _weighted_affine(s[keep], t[keep])
        rss_affine = float(np.sum(((a2 * s[keep] + b2 - t[keep]) / t[keep]) ** 2))
        ratio_keep = float(np.median(t[keep] / s[keep]))
        rss_scale = float(np.sum(((ratio_keep * s[keep] - t[keep]) / t[keep]) ** 2))
        dof = max(int(keep.sum()) - 2, 1)
        scatter = max(np.sqrt(rss_affine / dof), MIN_RELATIVE_NOISE)
        ends = np.array([[source_range[0], 1.0], [source_range[1], 1.0]])
        predicted = ends @ np.array([a2, b2])
        spread = scatter * np.sqrt(np.einsum("ki,ij,kj->k", ends, inverse, ends))
        significant = (rss_scale - rss_affine) > F_SHIFT * scatter ** 2
        fitted = bool(a2 > 0 and np.all(predicted > 0) and (np.all(spread <= MAX_PREDICTED_ERROR * predicted) or significant))
        a, b = (a2, b2) if fitted else (ratio_keep, 0.0)
        residual = (a * s + b - t) / t
        sigma = max(1.4826 * float(np.median(np.abs(residual[keep]))), MIN_RELATIVE_NOISE)
        new_keep = np.abs(residual) <= max(3.0 * sigma, 0.01)
        if new_keep.sum() < min_points or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if a <= 0:
        return None
    full_keep = np.zeros(len(source), dtype=bool)
    full_keep[np.flatnonzero(ok)[keep]] = True
    return ConditionedFit(a, b, full_keep, fitted)


# ------------------------------------------------------------------------------------------- joint refinement
@dataclass
class JointView:
    """One view of the joint fit, in the original (metric, OpenCV-camera) frame."""

    world_to_camera: Float[np.ndarray, "4 4"]
    K: Float[np.ndarray, "3 3"]
    prior: Float[np.ndarray, "h w"]
    valid: np.ndarray
    """[h, w] bool."""
    reference_xy: Float[np.ndarray, "m 2"]
    """COLMAP pixel coordinates of the view's SfM references (pixel centres at +0.5)."""
    reference_z: Float[np.ndarray, "m"]
    init: Tuple[float, float]
    """(scale, shift) to start from."""


@dataclass
class JointResult:
    scale: float
    shift: float
    relative_error: float
    """Median |relative depth residual| over the view's SfM references (when it has at least min_points of them),
    else over its cross-view samples."""
    references: int
    """How many residuals relative_error is the median of."""


def _to_depth(scale: Tensor, shift: Tensor, prior: Tensor, prior_kind: str) -> Tensor:
    value = scale * prior + shift
    return value if prior_kind == "depth" else 1.0 / value.clamp_min(1e-6)


def _bilinear(maps: Float[Tensor, "n h w"], index: Tensor, x: Tensor, y: Tensor) -> Tuple[Tensor, Tensor]:
    """Bilinear samples of maps[index] at continuous pixel positions (x, y) (pixel centres at integers), and whether
    all four neighbours lie inside the map; positions outside read 0."""
    _, h, w = maps.shape
    x0, y0 = torch.floor(x), torch.floor(y)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 <= w - 1) & (y0 + 1 <= h - 1)
    fx, fy = x - x0, y - y0
    xi, yi = x0.long().clamp(0, w - 2), y0.long().clamp(0, h - 2)
    flat = maps.reshape(-1)
    base = index * (h * w)
    at = lambda r, c: flat[base + r * w + c]
    value = ((1 - fx) * (1 - fy) * at(yi, xi) + fx * (1 - fy) * at(yi, xi + 1)
             + (1 - fx) * fy * at(yi + 1, xi) + fx * fy * at(yi + 1, xi + 1))
    return torch.where(inside, value, torch.zeros_like(value)), inside


def _cauchy(residual: Tensor) -> Tensor:
    return ROBUST_SCALE ** 2 * torch.log1p((residual / ROBUST_SCALE) ** 2)


class _Problem:
    """Tensors of the joint fit: per-view samples, their overlapping partners, the SfM references."""

    def __init__(self, views: Sequence[JointView], prior_kind: str):
        self.kind = prior_kind
        n = len(views)
        h = max(v.prior.shape[0] for v in views)
        w = max(v.prior.shape[1] for v in views)
        f64 = torch.float64
        self.priors = torch.zeros(n, h, w, dtype=f64)
        self.valid = torch.zeros(n, h, w, dtype=f64)
        self.rotation = torch.tensor(np.stack([v.world_to_camera[:3, :3] for v in views]), dtype=f64)
        self.translation = torch.tensor(np.stack([v.world_to_camera[:3, 3] for v in views]), dtype=f64)
        self.K = torch.tensor(np.stack([v.K for v in views]), dtype=f64)
        self.size = torch.tensor([[v.prior.shape[1], v.prior.shape[0]] for v in views], dtype=f64)
        sample_view, sample_prior, sample_dir = [], [], []
        ref_view, ref_prior, ref_z = [], [], []
        for i, v in enumerate(views):
            hi, wi = v.prior.shape
            stride = max(1, int(round(math.sqrt(hi * wi / SAMPLES_PER_VIEW))))
            self.priors[i, :hi, :wi] = torch.from_numpy(np.where(v.valid, v.prior, 0.0).astype(np.float64))
            self.valid[i, :hi, :wi] = torch.from_numpy(v.valid.astype(np.float64))
            rows, cols = np.meshgrid(np.arange(stride // 2, hi, stride), np.arange(stride // 2, wi, stride), indexing="ij")
            rows, cols = rows.reshape(-1), cols.reshape(-1)
            chosen = v.valid[rows, cols] & np.isfinite(v.prior[rows, cols])
            rows, cols = rows[chosen], cols[chosen]
            pix = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], axis=1)
            rays = pix @ np.linalg.inv(v.K).T  # z = 1: the depth along it is the z-depth
            sample_view.append(np.full(len(rows), i))
            sample_prior.append(v.prior[rows, cols].astype(np.float64))
            sample_dir.append(rays @ v.world_to_camera[:3, :3])  # R^T ray, row-wise
            values, on_valid = sample_bilinear(v.prior, v.valid, np.asarray(v.reference_xy).reshape(-1, 2))
            good = on_valid & (np.asarray(v.reference_z) > 0)
            ref_view.append(np.full(int(good.sum()), i))
            ref_prior.append(values[good])
            ref_z.append(np.asarray(v.reference_z, dtype=np.float64)[good])
        cat = lambda parts: torch.from_numpy(np.concatenate(parts))
        self.sample_view, self.sample_prior, self.sample_dir = cat(sample_view).long(), cat(sample_prior), cat(sample_dir)
        self.centre = -torch.einsum("nji,nj->ni", self.rotation, self.translation)  # -R^T t
        self.ref_view, self.ref_prior, self.ref_z = cat(ref_view).long(), cat(ref_prior), cat(ref_z)
        self.n = n

    def points(self, scale: Tensor, shift: Tensor) -> Tensor:
        """[S, 3] world points of all samples under the given per-view scales and shifts."""
        v = self.sample_view
        depth = _to_depth(scale[v], shift[v], self.sample_prior, self.kind)
        return self.centre[v] + depth[:, None] * self.sample_dir

    def project(self, points: Tensor, into: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """(z-depth, x, y) of points [S, 3] in views `into` [S] (x, y: pixel-centre-at-integer coordinates)."""
        cam = torch.einsum("sij,sj->si", self.rotation[into], points) + self.translation[into]
        z = cam[:, 2]
        pix = torch.einsum("sij,sj->si", self.K[into], cam)
        safe = torch.where(z.abs() > 1e-9, z, torch.ones_like(z))
        return z, pix[:, 0] / safe - 0.5, pix[:, 1] / safe - 0.5

    def pairs(self, scale: Tensor, shift: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """(sample index, partner view, weight) of the cross-view residuals: each view's samples against its
        MAX_PARTNERS most overlapping views, weighted so that each view's cross-view term totals OVERLAP_WEIGHT."""
        with torch.no_grad():
            points = self.points(scale, shift)
            index_parts, partner_parts, weight_parts = [], [], []
            for i in range(self.n):
                mine = torch.nonzero(self.sample_view == i).reshape(-1)
                if len(mine) == 0:
                    continue
                partners = torch.tensor([j for j in range(self.n) if j != i], dtype=torch.long)
                if len(partners) == 0:
                    continue
                into = partners.repeat_interleave(len(mine))
                hit = self._lands(points[mine].repeat(len(partners), 1), into).reshape(len(partners), len(mine))
                overlaps = [(float(hit[k].float().mean()), int(j), mine[hit[k]]) for k, j in enumerate(partners)]
                overlaps = [o for o in sorted(overlaps, key=lambda o: -o[0]) if o[0] >= MIN_OVERLAP][:MAX_PARTNERS]
                total = sum(len(o[2]) for o in overlaps)
                for _, j, chosen in overlaps:
                    index_parts.append(chosen)
                    partner_parts.append(torch.full_like(chosen, j))
                    weight_parts.append(torch.full((len(chosen),), OVERLAP_WEIGHT / total, dtype=torch.float64))
            if not index_parts:
                empty = torch.zeros(0, dtype=torch.long)
                return empty, empty, torch.zeros(0, dtype=torch.float64)
            return torch.cat(index_parts), torch.cat(partner_parts), torch.cat(weight_parts)

    def _lands(self, points: Tensor, into: Tensor) -> Tensor:
        z, x, y = self.project(points, into)
        valid, inside = _bilinear(self.valid, into, x, y)
        return (z > 1e-6) & inside & (valid > 0.999)

    def residuals(self, scale: Tensor, shift: Tensor, index: Tensor, partner: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """(cross-view relative residuals [P], whether each is measurable [P], SfM relative residuals [R])."""
        v = self.sample_view[index]
        depth = _to_depth(scale[v], shift[v], self.sample_prior[index], self.kind)
        points = self.centre[v] + depth[:, None] * self.sample_dir[index]
        z, x, y = self.project(points, partner)
        prior, inside = _bilinear(self.priors, partner, x, y)
        valid, _ = _bilinear(self.valid, partner, x, y)
        seen = _to_depth(scale[partner], shift[partner], prior, self.kind)
        ok = inside & (valid > 0.999) & (z > 1e-6)
        cross = torch.where(ok, (seen - z) / torch.where(ok, z, torch.ones_like(z)), torch.zeros_like(z))
        ref = (_to_depth(scale[self.ref_view], shift[self.ref_view], self.ref_prior, self.kind) - self.ref_z) / self.ref_z
        return cross, ok, ref


def refine_jointly(views: Sequence[JointView], prior_kind: str, min_points: int = 8,
                   iterations: int = 100) -> List[JointResult]:
    """Scales and shifts of all `views` at once (see the module docstring), from their `init` values: L-BFGS on the
    Cauchy loss of the SfM residuals plus the OVERLAP_WEIGHT-weighted cross-view residuals (relative depth)."""
    if not views:
        return []
    problem = _Problem(views, prior_kind)
    init = torch.tensor([v.init for v in views], dtype=torch.float64)
    log_scale = torch.log(init[:, 0].clamp_min(1e-9)).clone().requires_grad_(True)
    shift = init[:, 1].clone().requires_grad_(True)
    index, partner, weight = problem.pairs(init[:, 0], init[:, 1])
    optimiser = torch.optim.LBFGS([log_scale, shift], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure() -> Tensor:
        optimiser.zero_grad()
        cross, ok, ref = problem.residuals(torch.exp(log_scale), shift, index, partner)
        loss = (weight * ok * _cauchy(cross)).sum() + _cauchy(ref).sum()
        loss.backward()
        return loss

    optimiser.step(closure)
    with torch.no_grad():
        scale, shift = torch.exp(log_scale), shift.detach()
        cross, ok, ref = problem.residuals(scale, shift, index, partner)
    results = []
    for i in range(len(views)):
        own = ref[problem.ref_view == i].abs()
        if len(own) < min_points:
            own = cross[(problem.sample_view[index] == i) & ok].abs()
        error = float(own.median()) if len(own) else math.inf
        results.append(JointResult(float(scale[i]), float(shift[i]), error, int(len(own))))
    return results
