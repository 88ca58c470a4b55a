"""Public entry point: `rasterize_surfels` and backend dispatch."""

from __future__ import annotations

from typing import Optional

import torch
from jaxtyping import Float
from torch import Tensor

from atlasgs_ns.render.compiled import maybe_compiled

from .config import Backend, RasterizerConfig
from .depth_normals import normals_from_depth
from .projection import pixel_grid
from .types import RawRender, SurfelCamera, SurfelRenderOutput


def _check_inputs(means, quats, scales, opacities, features, camera, background, detached_features):
    N = means.shape[0] if means.dim() == 2 else -1
    expected = {
        "means": (means, (N, 3)),
        "quats": (quats, (N, 4)),
        "scales": (scales, (N, 2)),
        "opacities": (opacities, (N,)),
    }
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"rasterize_surfels: means must be [N, 3], got {tuple(means.shape)}")
    for name, (t, shape) in expected.items():
        if tuple(t.shape) != shape:
            raise ValueError(f"rasterize_surfels: {name} must be {list(shape)}, got {list(t.shape)}")
    if features.dim() != 2 or features.shape[0] != N or features.shape[1] < 1:
        raise ValueError(f"rasterize_surfels: features must be [N={N}, C>=1], got {list(features.shape)}")
    if detached_features is not None and (detached_features.dim() != 2 or detached_features.shape[0] != N):
        raise ValueError(f"rasterize_surfels: detached_features must be [N={N}, D], got {list(detached_features.shape)}")
    if background is not None and tuple(background.shape) != (features.shape[1],):
        raise ValueError(
            f"rasterize_surfels: background must be [C={features.shape[1]}], got {list(background.shape)}"
        )
    camera.validate()
    dev = means.device
    for name, t in [("quats", quats), ("scales", scales), ("opacities", opacities), ("features", features),
                    ("camera.viewmat", camera.viewmat), ("camera.K", camera.K)]:
        if t.device != dev:
            raise ValueError(f"rasterize_surfels: {name} is on {t.device}, means on {dev}")


def resolve_backend(backend: Backend, device: torch.device) -> str:
    """'auto' follows the tensors: gsplat on CUDA (if importable), torch elsewhere."""
    if backend not in ("auto", "gsplat", "torch"):
        raise ValueError(f"rasterize_surfels: unknown backend {backend!r} (auto, gsplat, torch)")
    if backend == "auto":
        if device.type == "cuda":
            try:
                import gsplat  # noqa: F401

                return "gsplat"
            except ImportError:
                return "torch"
        return "torch"
    if backend == "gsplat" and device.type != "cuda":
        raise ValueError(f"rasterize_surfels: backend 'gsplat' needs CUDA tensors, got {device}")
    return backend


def finish_pixels(
    alpha: Float[Tensor, "H W 1"],
    inverse_depth_coeffs: Float[Tensor, "H W 3"],
    features: Float[Tensor, "H W C"],
    background: Optional[Float[Tensor, "C"]],
    K: Float[Tensor, "3 3"],
    need_normals_from_depth: bool,
) -> tuple:
    """Per-pixel (features + background, depth, inverse depth, normals from depth or None): the tensor math of
    finish_render, a function of tensors alone so that training steps can run it compiled."""
    H, W = alpha.shape[:2]
    P = pixel_grid(H, W, alpha)
    inv_sum = (inverse_depth_coeffs * P).sum(-1, keepdim=True)
    has = inv_sum > 1e-12
    depth = torch.where(has, alpha / torch.where(has, inv_sum, torch.ones_like(inv_sum)), torch.zeros_like(alpha))
    if background is not None:
        features = features + background.to(features) * (1.0 - alpha)
    n_depth = normals_from_depth(depth, K.to(alpha)) if need_normals_from_depth else None
    return features, depth, inv_sum, n_depth


def median_depth(raw: RawRender, like: Float[Tensor, "H W 1"]) -> Float[Tensor, "H W 1"]:
    """Intersection depth of each pixel's median surfel (0 where none; zeros without a median pass)."""
    median = torch.zeros_like(like)
    if raw.median_ids is None:
        return median
    ids = raw.median_ids
    hit = ids >= 0
    P = pixel_grid(like.shape[0], like.shape[1], like)
    r = raw.inverse_depth_per_surfel[ids.clamp_min(0)]  # [H, W, 3]
    inv = (r * P).sum(-1, keepdim=True)
    ok = hit[..., None] & (inv > 0)
    return torch.where(ok, 1.0 / torch.where(ok, inv, torch.ones_like(inv)), median)


def finish_render(
    raw: RawRender,
    camera: SurfelCamera,
    background: Optional[Float[Tensor, "C"]],
    need_normals_from_depth: bool,
    backend: str,
    compiled: bool = False,
) -> SurfelRenderOutput:
    """Per-pixel post-processing shared by both backends (so their outputs mean the same)."""
    finish = maybe_compiled(finish_pixels, compiled, dynamic=False)
    features, depth, inv_sum, n_depth = finish(raw.alpha, raw.inverse_depth_coeffs, raw.features, background,
                                               camera.K, need_normals_from_depth)
    return SurfelRenderOutput(
        features=features,
        alpha=raw.alpha,
        depth=depth,
        depth_median=median_depth(raw, raw.alpha),
        normals=raw.normals,
        normals_from_depth=n_depth,
        distortion=raw.distortion,
        means2d=raw.means2d,
        radii=raw.radii,
        visible=raw.radii > 0,
        detached_features=raw.detached_features,
        inverse_depth=inv_sum,
        backend=backend,
    )


def rasterize_surfels(
    means: Float[Tensor, "N 3"],
    quats: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 2"],
    opacities: Float[Tensor, "N"],
    features: Float[Tensor, "N C"],
    camera: SurfelCamera,
    *,
    near: float = 0.01,
    far: float = 1e10,
    background: Optional[Float[Tensor, "C"]] = None,
    detached_features: Optional[Float[Tensor, "N D"]] = None,
    need_normals_from_depth: bool = True,
    need_distortion: bool = True,
    need_median: bool = True,
    config: Optional[RasterizerConfig] = None,
) -> SurfelRenderOutput:
    """Render 2D Gaussian surfels from one camera; every output is differentiable w.r.t. every input.

    Args:
        means, quats (wxyz, any norm), scales (the two tangent scales), opacities (in [0, 1]),
        features (any channel count): the surfels.
        camera: world->camera viewmat (OpenCV) and pixel intrinsics.
        near, far: surfels whose centre camera z is outside [near, far] are culled.
        background: [C] added as background * (1 - alpha) to `features`.
        detached_features: [N, D] composited in the same pass with detached blending weights
            (gradient reaches only these features): `out.detached_features`, no background.
            On gsplat this costs a second, forward-cheap kernel call; on torch one extra matmul.
        need_normals_from_depth / need_distortion / need_median: skip outputs you do not use
            (they come back as None / None / zeros). On gsplat, the median needs a second forward-only pass and distortion is free; on torch distortion costs a little.
        config: backend ("auto": gsplat for CUDA tensors, torch otherwise), semantic pass, compile,
            chunking and clipping, in one RasterizerConfig (render/config.py; default: its defaults).

    Output semantics (frames, orientation, normalisation) are documented on SurfelRenderOutput.
    """
    config = config or RasterizerConfig()
    _check_inputs(means, quats, scales, opacities, features, camera, background, detached_features)
    name = resolve_backend(config.backend, means.device)
    dtype = means.dtype
    viewmat = camera.viewmat.to(dtype)
    K = camera.K.to(dtype)
    common = dict(
        means=means, quats=quats, scales=scales, opacities=opacities, features=features,
        viewmat=viewmat, K=K, width=int(camera.width), height=int(camera.height),
        near=near, far=far, detached_features=detached_features, need_distortion=need_distortion,
    )
    if name == "torch":
        from .torch_backend import rasterize_torch

        raw = rasterize_torch(**common, config=config)
    else:
        from .gsplat_backend import rasterize_gsplat

        raw = rasterize_gsplat(**common, need_median=need_median, config=config)
    if not need_median:
        raw.median_ids = None
    return finish_render(raw, camera, background, need_normals_from_depth, name, compiled=config.compile)
