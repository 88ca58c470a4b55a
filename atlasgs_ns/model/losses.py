"""Training losses of paper §3.4 (photometric, monocular priors, semantic, 2DGS regularisers)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Optional

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor


def photometric_loss(pred: Float[Tensor, "H W 3"], gt: Float[Tensor, "H W 3"], ssim_module, ssim_lambda: float) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), as in 3DGS."""
    l1 = (pred - gt).abs().mean()
    ssim = ssim_module(gt.permute(2, 0, 1)[None], pred.permute(2, 0, 1)[None])
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * (1.0 - ssim)


def fit_scale_shift(
    source: Float[Tensor, "M"], target: Float[Tensor, "M"], weights: Optional[Float[Tensor, "M"]] = None
) -> tuple[Tensor, Tensor]:
    """Least-squares a, b minimising sum w (a * source + b - target)^2 (closed form, no gradient).

    Written with weighted sums and torch.where, never boolean indexing or Python branches on tensor
    values, so it never waits for the GPU. Degenerate inputs (fewer than 2 samples, constant source)
    give a = 0, b = weighted mean of the target.
    """
    source, target = source.detach().double(), target.detach().double()
    w = torch.ones_like(source) if weights is None else weights.detach().double()
    n = w.sum()
    n_safe = n.clamp_min(1e-12)
    s_mean, t_mean = (w * source).sum() / n_safe, (w * target).sum() / n_safe
    var = (w * (source - s_mean) ** 2).sum()
    ok = (n >= 2) & (var > 1e-12)
    a = torch.where(ok, (w * (source - s_mean) * (target - t_mean)).sum() / var.clamp_min(1e-12), torch.zeros_like(var))
    b = t_mean - a * s_mean
    return a.float(), b.float()


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of values where mask, 0 where mask is empty (no host synchronisation)."""
    picked = torch.where(mask, values, torch.zeros_like(values))
    return picked.sum() / mask.sum().clamp_min(1).to(values.dtype)


def mono_depth_loss(
    rendered_depth: Float[Tensor, "H W 1"],
    prior: Float[Tensor, "H W 1"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
    prior_kind: str = "depth",
    min_pixels: int = 16,
    norm: str = "l2",
) -> Tensor:
    """Scale-and-shift invariant depth loss against an affine-invariant prior (`norm` "l2" squared or "l1"
    absolute relative residual).

    The prior is aligned to the render (not the render to the prior, as the paper writes it): the
    residual is then in the render's own units whatever the prior's arbitrary scale, so one weight
    works for every image. For "disparity" priors the alignment is done in inverse depth.
    Zero when fewer than `min_pixels` pixels are valid in both.
    """
    mask = (prior_valid & render_valid).reshape(-1)
    m = mask.to(rendered_depth.dtype)
    d = rendered_depth.reshape(-1)
    p = prior.reshape(-1).to(d.dtype)
    p = torch.where(mask, p, torch.zeros_like(p))  # priors may hold NaN where invalid
    if prior_kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    d = torch.where(mask, d, torch.zeros_like(d))  # invalid pixels must not reach the sums (1/0 there)
    a, b = fit_scale_shift(p, d, m)
    residual = d - (a * p + b)
    scale = _masked_mean(d.detach().abs(), mask).clamp_min(1e-6)  # relative error: disparity and depth alike
    relative = residual / scale
    loss = _masked_mean(relative.pow(2) if norm == "l2" else relative.abs(), mask)
    return torch.where(m.sum() >= min_pixels, loss, torch.zeros_like(loss))


def normal_prior_loss(
    normals: Float[Tensor, "H W 3"],
    depth_normals: Float[Tensor, "H W 3"],
    prior: Float[Tensor, "H W 3"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
    min_pixels: int = 16,
) -> Tensor:
    """(1 - N . N_prior) + (1 - N_d . N_prior), all in the OpenCV camera frame (paper eq. 7)."""
    mask = (prior_valid & render_valid)[..., 0]
    prior = torch.where(mask[..., None], prior, torch.zeros_like(prior))
    n = F.normalize(normals, dim=-1)
    nd = F.normalize(depth_normals, dim=-1)
    loss = _masked_mean(1.0 - (n * prior).sum(-1), mask) + _masked_mean(1.0 - (nd * prior).sum(-1), mask)
    return torch.where(mask.sum() >= min_pixels, loss, torch.zeros_like(loss))


def normal_consistency_loss(
    normals: Float[Tensor, "H W 3"], depth_normals: Float[Tensor, "H W 3"], alpha: Float[Tensor, "H W 1"]
) -> Tensor:
    """2DGS normal consistency: rendered normals agree with normals of the rendered depth."""
    n = F.normalize(normals, dim=-1)
    valid = depth_normals.norm(dim=-1) > 0.5
    cos = (n * depth_normals).sum(-1)
    return _masked_mean((1.0 - cos) * alpha[..., 0].detach(), valid)


def semantic_loss(
    rendered_probs: Float[Tensor, "H W C"],
    labels: Optional[Tensor] = None,
    soft_labels: Optional[Float[Tensor, "H W C"]] = None,
    ignore_label: int = 255,
) -> Tensor:
    """Cross-entropy between rendered class probabilities and pseudo-labels (paper eq. 4).

    Rendered probabilities are renormalised per pixel (they sum to alpha before that); a small
    uniform floor keeps empty pixels at log(C) instead of log(0).
    """
    eps = 1e-4
    probs = (rendered_probs + eps) / (rendered_probs.sum(-1, keepdim=True) + eps * rendered_probs.shape[-1])
    log_p = torch.log(probs)
    if soft_labels is not None:
        valid = soft_labels.sum(-1) > 0
        return _masked_mean(-(soft_labels * log_p).sum(-1), valid)
    assert labels is not None
    labels = labels.reshape(log_p.shape[:-1]).long()
    valid = labels != ignore_label
    picked = torch.gather(log_p, -1, torch.where(valid, labels, torch.zeros_like(labels))[..., None])[..., 0]
    return _masked_mean(-picked, valid)


def loss_functions(compiled: bool = False) -> SimpleNamespace:
    """The image-space losses, optionally wrapped in torch.compile (shapes are fixed per image size)."""
    fns = {f.__name__: f for f in (photometric_loss, mono_depth_loss, normal_prior_loss, semantic_loss,
                                   normal_consistency_loss)}
    if compiled:
        fns = {name: torch.compile(f, dynamic=False) for name, f in fns.items()}
    return SimpleNamespace(**fns)
