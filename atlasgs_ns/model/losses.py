"""Training losses of paper §3.4 (photometric, monocular priors, semantic, 2DGS regularisers)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Literal, Optional

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor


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


def fit_scale_shift_robust(
    source: Float[Tensor, "M"], target: Float[Tensor, "M"], weights: Float[Tensor, "M"], iterations: int = 3
) -> tuple[Tensor, Tensor]:
    """`fit_scale_shift` reweighted `iterations` times with Cauchy weights 1 / (1 + (r / 2.385 s)^2), s the
    median absolute residual (x 1.4826): pixels that disagree with the rest of the image (a floater in front
    of the surface, a wrong patch of the prior) stop setting the scale and shift of all the others."""
    a, b = fit_scale_shift(source, target, weights)
    w0 = weights.detach()
    for _ in range(iterations):
        r = (a * source.detach() + b - target.detach()).abs()
        used = w0 > 0
        sigma = 1.4826 * torch.where(used, r, torch.full_like(r, float("nan"))).nanmedian().clamp_min(1e-9)
        w = w0 / (1.0 + (r / (2.385 * sigma)) ** 2)
        a, b = fit_scale_shift(source, target, w)
    return a, b


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of values where mask, 0 where mask is empty (no host synchronisation)."""
    picked = torch.where(mask, values, torch.zeros_like(values))
    return picked.sum() / mask.sum().clamp_min(1).to(values.dtype)


DepthForm = Literal["surfel", "blended", "median"]
DepthFit = Literal["prior_to_render", "render_to_prior", "sfm"]


def prior_to_render_fit(
    prior: Float[Tensor, "M"], render: Float[Tensor, "M"], weights: Float[Tensor, "M"], iterations: int,
    fixed_scale_shift: Optional[Float[Tensor, "2"]] = None, fixed_usable: Optional[Bool[Tensor, ""]] = None,
) -> tuple[Tensor, Tensor]:
    """a, b with a * prior + b the depth target of each pixel: the image's fixed metric alignment where it has a
    usable one (`fit` "sfm"), otherwise the least-squares fit to the detached render (per step)."""
    a, b = fit_scale_shift_robust(prior, render, weights, iterations)
    if fixed_scale_shift is None or fixed_usable is None:
        return a, b
    fixed = fixed_scale_shift.to(a)
    return torch.where(fixed_usable, fixed[0], a), torch.where(fixed_usable, fixed[1], b)


def with_gain(target: Float[Tensor, "M"], gain: Optional[Tensor], usable: Optional[Bool[Tensor, ""]],
              prior_kind: str) -> Float[Tensor, "M"]:
    """The fixed-aligned depth target times the image's smooth gain (data/prior_gain.py), a disparity target
    divided by it; unchanged without a gain or where the image has no fixed alignment."""
    if gain is None or usable is None:
        return target
    g = gain.reshape(-1).to(target)
    return torch.where(usable, target * g if prior_kind == "depth" else target / g, target)


def aligned_prior_inverse_depth(
    depth: Float[Tensor, "H W 1"], prior: Float[Tensor, "H W 1"], mask: Bool[Tensor, "H W 1"], prior_kind: str,
    robust_iterations: int = 3, fixed_scale_shift: Optional[Float[Tensor, "2"]] = None,
    fixed_usable: Optional[Bool[Tensor, ""]] = None, fixed_gain: Optional[Float[Tensor, "H W 1"]] = None,
) -> tuple[Float[Tensor, "H W 1"], Bool[Tensor, "H W 1"]]:
    """(1 / t, where t > 0): the affine-invariant prior mapped into the render's units by the least-squares
    scale and shift that best explain the (detached) rendered `depth` (or by the image's fixed alignment, see
    `prior_to_render_fit`), in depth or inverse depth as the prior is; the pixels where the aligned prior is
    not a positive depth drop out of the mask."""
    d = depth.detach()
    if prior_kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    flat = mask.reshape(-1)
    d_flat = torch.where(flat, d.reshape(-1), torch.zeros_like(d.reshape(-1)))
    p_flat = torch.where(flat, prior.reshape(-1).to(d.dtype), torch.zeros_like(d_flat))  # NaN where invalid
    a, b = prior_to_render_fit(p_flat, d_flat, flat.to(d.dtype), robust_iterations, fixed_scale_shift, fixed_usable)
    aligned = with_gain(a * p_flat + b, fixed_gain, fixed_usable, prior_kind).reshape(d.shape)
    ok = mask & (aligned > 1e-6)
    safe = torch.where(ok, aligned, torch.ones_like(aligned))
    return torch.where(ok, safe if prior_kind == "disparity" else 1.0 / safe, torch.zeros_like(safe)), ok


def surfel_depth_error(
    alpha: Float[Tensor, "H W 1"],
    inverse_depth: Float[Tensor, "H W 1"],
    inverse_depth_square: Float[Tensor, "H W 1"],
    target_inverse_depth: Float[Tensor, "H W 1"],
) -> Float[Tensor, "H W 1"]:
    """sum_i w_i ((1/z_i - tau) / tau)^2 / alpha: the blending-weighted relative error of every surfel's own
    ray-splat depth z_i against the target 1/tau, from the blended sums of w, w/z and w/z^2.

    Unlike an error of the blended depth, a surfel that already lies on the target gets no gradient, and a
    semi-transparent one in front of it is pulled onto the target or faded out, never compensated by
    pushing the correct surface back."""
    dtype = alpha.dtype
    tau = target_inverse_depth.detach().double()  # the three sums nearly cancel: float64 keeps the difference
    sq = inverse_depth_square.double() - 2.0 * tau * inverse_depth.double() + tau * tau * alpha.double()
    tau_safe = torch.where(tau > 0, tau, torch.ones_like(tau))
    return ((sq.clamp_min(0.0) / (tau_safe * tau_safe)) / alpha.detach().double().clamp_min(1e-6)).to(dtype)


def mono_depth_loss(
    depth: Float[Tensor, "H W 1"],
    prior: Float[Tensor, "H W 1"],
    prior_valid: Bool[Tensor, "H W 1"],
    render_valid: Bool[Tensor, "H W 1"],
    prior_kind: str = "depth",
    min_pixels: int = 16,
    norm: str = "l2",
    form: DepthForm = "blended",
    fit: DepthFit = "prior_to_render",
    robust_fit: bool = False,
    alpha: Optional[Float[Tensor, "H W 1"]] = None,
    inverse_depth: Optional[Float[Tensor, "H W 1"]] = None,
    inverse_depth_square: Optional[Float[Tensor, "H W 1"]] = None,
    fixed_scale_shift: Optional[Float[Tensor, "2"]] = None,
    fixed_usable: Optional[Bool[Tensor, ""]] = None,
    fixed_gain: Optional[Float[Tensor, "H W 1"]] = None,
) -> Tensor:
    """Depth loss against an affine-invariant prior (paper eq. 8).

    The prior is mapped onto the render by the least-squares scale and shift that best explain the rendered
    `depth` (detached), so residuals are relative errors in the render's own units whatever the prior's
    arbitrary scale; for "disparity" priors in inverse depth. What it supervises is the rendered depth the
    caller passes: the model passes a depth whose gradient moves surfels but never turns them
    (model/depth_planes.py); through the rasterizer's own depth the loss turned surfels and hurt the mesh.
    Forms:
      "blended" (default) / "median": squared (`norm` "l2") or absolute ("l1") relative residual of `depth`.
      "surfel": `surfel_depth_error` (needs alpha, inverse_depth, inverse_depth_square): every surfel on a
        pixel's ray is held to the prior, weighted by its blending weight (a floater is pulled onto the
        surface or faded, the surface behind it is left alone). Measured worse for the mesh than "blended".
    `fit` "sfm" maps the prior with the image's fixed scale and shift (`fixed_scale_shift`), fitted once to the
    metric depth of the SfM points the image sees (the dataparser's alignment), and falls back to the per-step
    fit where the image has none (`fixed_usable` False). A per-image fit to the render cannot see a plane that
    sits in front of its true place: moving a plane along its normal scales its depth map by one factor, which
    the fitted scale absorbs, so on views dominated by a textureless wall or ceiling the per-step forms leave
    the surface wherever it drifted; the fixed alignment does not. `fixed_gain` (with "sfm") multiplies the
    fixed-aligned depth target by the image's smooth gain (`with_gain`).
    `fit` "render_to_prior" (blended / median only) aligns the render to the prior as the paper writes it,
    ((w D + q) - D_prior) relative to the prior's mean. `robust_fit` reweights the fit (see
    `fit_scale_shift_robust`) so that a floater's pixels do not shift the target of the whole image.
    Zero when fewer than `min_pixels` pixels are valid.
    """
    mask = prior_valid & render_valid
    iterations = 3 if robust_fit else 0
    fixed = fixed_scale_shift if fit == "sfm" else None
    gain = fixed_gain if fixed is not None else None
    if form == "surfel":
        tau, ok = aligned_prior_inverse_depth(depth, prior, mask, prior_kind, iterations, fixed, fixed_usable, gain)
        if alpha is None or inverse_depth is None or inverse_depth_square is None:
            raise ValueError("mono_depth_loss form 'surfel' needs alpha, inverse_depth and inverse_depth_square")
        error = surfel_depth_error(alpha, inverse_depth, inverse_depth_square, tau)
        per_pixel = error if norm == "l2" else error.clamp_min(1e-12).sqrt()
        loss = _masked_mean(torch.where(ok, per_pixel, torch.zeros_like(per_pixel)), ok)
        return torch.where(ok.sum() >= min_pixels, loss, torch.zeros_like(loss))
    flat = mask.reshape(-1)
    m = flat.to(depth.dtype)
    d = depth.reshape(-1)
    p = prior.reshape(-1).to(d.dtype)
    p = torch.where(flat, p, torch.zeros_like(p))  # priors may hold NaN where invalid
    if prior_kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    d = torch.where(flat, d, torch.zeros_like(d))  # invalid pixels must not reach the sums (1/0 there)
    if fit == "render_to_prior":
        a, b = fit_scale_shift_robust(d, p, m, iterations)
        residual = (a * d + b) - p
        scale = _masked_mean(p.abs(), flat).clamp_min(1e-6)
    else:
        a, b = prior_to_render_fit(p, d, m, iterations, fixed, fixed_usable)
        residual = d - with_gain(a * p + b, gain, fixed_usable, prior_kind)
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
    """The image-space losses, optionally wrapped in torch.compile (shapes are fixed per image size)."""
    fns = {f.__name__: f for f in (photometric_loss, mono_depth_loss, normal_prior_loss, semantic_loss,
                                   normal_consistency_loss)}
    if compiled:
        fns = {name: torch.compile(f, dynamic=False) for name, f in fns.items()}
    return SimpleNamespace(**fns)
