"""Training losses of paper §3.4 (photometric, monocular priors, semantic, 2DGS regularisers)."""

from __future__ import annotations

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


def fit_scale_shift(source: Float[Tensor, "M"], target: Float[Tensor, "M"]) -> tuple[Tensor, Tensor]:
    """Least-squares a, b minimising ||a * source + b - target||^2 (closed form, no gradient)."""
    source, target = source.detach().double(), target.detach().double()
    n = source.numel()
    s_mean, t_mean = source.mean(), target.mean()
    var = ((source - s_mean) ** 2).sum()
    if n < 2 or var <= 1e-12:
        return source.new_tensor(0.0).float(), (t_mean - 0.0).float()
    a = ((source - s_mean) * (target - t_mean)).sum() / var
    b = t_mean - a * s_mean
    return a.float(), b.float()


def mono_depth_loss(
    rendered_depth: Float[Tensor, "H W 1"],
    prior: Float[Tensor, "H W 1"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
    prior_kind: str = "depth",
) -> Tensor:
    """Scale-and-shift invariant depth loss against an affine-invariant prior.

    The prior is aligned to the render (not the render to the prior, as the paper writes it): the
    residual is then in the render's own units whatever the prior's arbitrary scale, so one weight
    works for every image. For "disparity" priors the alignment is done in inverse depth.
    """
    mask = (prior_valid & render_valid).reshape(-1)
    if mask.sum() < 16:
        return rendered_depth.sum() * 0.0
    d = rendered_depth.reshape(-1)[mask]
    p = prior.reshape(-1)[mask]
    if prior_kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    a, b = fit_scale_shift(p, d)
    residual = d - (a * p + b)
    scale = d.detach().abs().mean().clamp_min(1e-6)  # relative error, so disparity and depth weigh alike
    return (residual / scale).pow(2).mean()


def normal_prior_loss(
    normals: Float[Tensor, "H W 3"],
    depth_normals: Float[Tensor, "H W 3"],
    prior: Float[Tensor, "H W 3"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
) -> Tensor:
    """(1 - N . N_prior) + (1 - N_d . N_prior), all in the OpenCV camera frame (paper eq. 7)."""
    mask = (prior_valid & render_valid)[..., 0]
    if mask.sum() < 16:
        return normals.sum() * 0.0
    n = F.normalize(normals[mask], dim=-1)
    nd = F.normalize(depth_normals[mask], dim=-1)
    p = prior[mask]
    return (1.0 - (n * p).sum(-1)).mean() + (1.0 - (nd * p).sum(-1)).mean()


def normal_consistency_loss(
    normals: Float[Tensor, "H W 3"], depth_normals: Float[Tensor, "H W 3"], alpha: Float[Tensor, "H W 1"]
) -> Tensor:
    """2DGS normal consistency: rendered normals agree with normals of the rendered depth."""
    n = F.normalize(normals, dim=-1)
    valid = depth_normals.norm(dim=-1) > 0.5
    if valid.sum() == 0:
        return normals.sum() * 0.0
    cos = (n * depth_normals).sum(-1)
    return ((1.0 - cos) * alpha[..., 0].detach())[valid].mean()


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
        if valid.sum() == 0:
            return rendered_probs.sum() * 0.0
        return -(soft_labels[valid] * log_p[valid]).sum(-1).mean()
    assert labels is not None
    valid = labels != ignore_label
    if valid.sum() == 0:
        return rendered_probs.sum() * 0.0
    return F.nll_loss(log_p[valid], labels[valid].long())
