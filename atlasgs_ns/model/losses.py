"""Training losses of paper §3.4 (photometric, monocular priors, semantic, 2DGS regularisers)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Optional

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from atlasgs_ns.render.compiled import compiled as compile_once


def photometric_loss(pred: Float[Tensor, "H W 3"], gt: Float[Tensor, "H W 3"], ssim_module, ssim_lambda: float) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), as in 3DGS."""
    l1 = (pred - gt).abs().mean()
    ssim = ssim_module(gt.permute(2, 0, 1)[None], pred.permute(2, 0, 1)[None])
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * (1.0 - ssim)


def move_ssim_window(ssim_module, like: Tensor) -> None:
    """Moves pytorch_msssim's Gaussian window to `like`'s device and dtype. The SSIM module keeps it as a
    plain attribute (not a buffer: model.to(device) leaves it on the CPU) and copies it to the image's
    device in every call, a blocking host->device copy; once moved, that copy is a no-op."""
    win = ssim_module.win
    if win.device != like.device or win.dtype != like.dtype:
        ssim_module.win = win.to(like.device, like.dtype)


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


def depth_prior_alignment(
    prior: Float[Tensor, "M"], render: Float[Tensor, "M"], weights: Float[Tensor, "M"],
    fixed_scale_shift: Optional[Float[Tensor, "2"]] = None, fixed_usable: Optional[Bool[Tensor, ""]] = None,
) -> tuple[Tensor, Tensor]:
    """a, b with a * prior + b the depth target of each pixel: the image's fixed metric alignment where it has a
    usable one, otherwise the least-squares fit to the detached render (per step)."""
    a, b = fit_scale_shift(prior, render, weights)
    if fixed_scale_shift is None or fixed_usable is None:
        return a, b
    fixed = fixed_scale_shift.to(a)
    return torch.where(fixed_usable, fixed[0], a), torch.where(fixed_usable, fixed[1], b)


def mono_depth_loss(
    depth: Float[Tensor, "H W 1"],
    prior: Float[Tensor, "H W 1"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
    prior_kind: str = "depth",
    min_pixels: int = 16,
    norm: str = "l2",
    fixed_scale_shift: Optional[Float[Tensor, "2"]] = None,
    fixed_usable: Optional[Bool[Tensor, ""]] = None,
) -> Tensor:
    """Relative error of the rendered `depth` against the image's aligned depth prior (paper eq. 8).

    The prior is mapped into the render's units by the image's fixed scale and shift (`fixed_scale_shift`),
    fitted once by the dataparser to the metric depths of the SfM points the image sees; where the image has
    none (`fixed_usable` False, or no alignment given) by the least-squares scale and shift to the detached
    render. Why fixed: a per-step fit to the render absorbs a plane's drift along its normal into the scale.
    "disparity" priors are compared in inverse depth. The penalty is the squared (`norm` "l2") or absolute
    ("l1") residual relative to the mean rendered depth; zero when fewer than `min_pixels` pixels are valid.
    """
    mask = prior_valid & render_valid
    flat = mask.reshape(-1)
    m = flat.to(depth.dtype)
    d = depth.reshape(-1)
    p = prior.reshape(-1).to(d.dtype)
    p = torch.where(flat, p, torch.zeros_like(p))  # priors may hold NaN where invalid
    if prior_kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    d = torch.where(flat, d, torch.zeros_like(d))  # invalid pixels must not reach the sums (1/0 there)
    a, b = depth_prior_alignment(p, d, m, fixed_scale_shift, fixed_usable)
    residual = d - (a * p + b)
    scale = _masked_mean(d.detach().abs(), flat).clamp_min(1e-6)  # relative error: disparity and depth alike
    relative = residual / scale
    loss = _masked_mean(relative.pow(2) if norm == "l2" else relative.abs(), flat)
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
    """The image-space losses, optionally through torch.compile (static: shapes are fixed per image size)."""
    fns = {f.__name__: f for f in (photometric_loss, mono_depth_loss, normal_prior_loss, semantic_loss,
                                   normal_consistency_loss)}
    if compiled:
        fns = {name: compile_once(f, dynamic=False) for name, f in fns.items()}
    return SimpleNamespace(**fns)
