"""The sparse voxel grid of anchors: positions, features, offsets and scaling (paper §3.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from atlasgs_ns.model.decoders import SurfelDecoders


@dataclass
class Surfels:
    """Decoded surfels of the selected anchors, flattened over (anchor, k); only opacity > 0 kept."""

    means: Float[Tensor, "N 3"]
    quats: Float[Tensor, "N 4"]
    scales: Float[Tensor, "N 2"]
    opacities: Float[Tensor, "N"]
    colors: Float[Tensor, "N 3"]
    semantic_logits: Float[Tensor, "N C"]
    anchor_index: Int[Tensor, "N"]
    """Index of each surfel's anchor in the full anchor set."""
    slot_index: Int[Tensor, "N"]
    """Flat index anchor * K + k of each surfel, for per-surfel statistics."""
    decoded_anchor_ids: Int[Tensor, "V"]
    """The anchors that were decoded (the selection), whether or not any of their surfels survived."""


def neighbour_spacing(points: Float[Tensor, "A 3"], k: int = 3) -> Float[Tensor, "A"]:
    """Mean distance to the k nearest other points (scipy KD-tree; CPU)."""
    from scipy.spatial import cKDTree

    xyz = points.detach().cpu().double().numpy()
    if len(xyz) <= 1:
        return torch.ones(len(xyz), dtype=points.dtype, device=points.device)
    k = min(k, len(xyz) - 1)
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1)
    return torch.from_numpy(dist[:, 1:].mean(-1)).to(points.device, points.dtype)


def init_anchor_params(anchors: Float[Tensor, "A 3"], voxel_size: float, feature_dim: int, semantic_dim: int,
                       offsets_per_anchor: int, seed: int = 0, max_scale_voxels: float = 0.0) -> nn.ParameterDict:
    """Parameters of a fresh anchor set.

    Offsets start at zero. Scaling starts at the anchors' neighbour spacing (at least one voxel), as
    in Scaffold-GS, so that sparse anchors on textureless walls still cover the gaps between them.
    `max_scale_voxels` > 0 caps that start at so many voxels.
    Features get small random values so the K surfels of different anchors are not all identical.
    """
    a = anchors.shape[0]
    spacing = neighbour_spacing(anchors).clamp_min(voxel_size)
    if max_scale_voxels > 0:  # very sparse SfM (textureless walls) would otherwise start with metre-sized surfels
        spacing = spacing.clamp_max(max_scale_voxels * voxel_size)
    log_scale = torch.log(spacing)[:, None].expand(a, 5).contiguous()
    generator = torch.Generator().manual_seed(seed)
    return nn.ParameterDict(
        {
            "anchors": nn.Parameter(anchors.float().clone(), requires_grad=False),
            "geometry_features": nn.Parameter(0.1 * torch.randn(a, feature_dim, generator=generator).to(anchors.device)),
            "semantic_features": nn.Parameter(0.1 * torch.randn(a, semantic_dim, generator=generator).to(anchors.device)),
            "offsets": nn.Parameter(torch.zeros(a, offsets_per_anchor, 3, device=anchors.device)),
            # 3 offset scales + 2 base surfel scales, log-space.
            "scaling": nn.Parameter(log_scale.float()),
        }
    )


def new_anchor_rows(anchors: Float[Tensor, "B 3"], like: nn.ParameterDict, size: Union[float, Tensor]) -> dict:
    """Rows to append for anchors grown at `anchors`, shaped like the existing parameters; their scaling
    starts at `size` (one value, or one per anchor [B])."""
    b = anchors.shape[0]
    rows = {}
    for name, param in like.items():
        rows[name] = param.data.new_zeros((b,) + tuple(param.shape[1:]))
    rows["anchors"] = anchors.to(like["anchors"].dtype)
    size = torch.as_tensor(size, dtype=rows["scaling"].dtype, device=rows["scaling"].device).expand(b)
    rows["scaling"] = torch.log(size)[:, None].expand_as(rows["scaling"]).clone()
    return rows


def frustum_anchor_mask(anchors: Float[Tensor, "A 3"], viewmat: Float[Tensor, "4 4"], K: Float[Tensor, "3 3"],
                        width: int, height: int, near: float, margin: float = 0.15) -> Bool[Tensor, "A"]:
    """Anchors in front of the camera whose projection lies in the image grown by `margin` per side."""
    cam = anchors @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    in_front = z > near
    zs = z.clamp_min(near)
    u = K[0, 0] * cam[:, 0] / zs + K[0, 2]
    v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
    mw, mh = margin * width, margin * height
    return in_front & (u > -mw) & (u < width + mw) & (v > -mh) & (v < height + mh)


def decode_surfels(params: nn.ParameterDict, decoders: SurfelDecoders, camera_center: Float[Tensor, "3"],
                   selected: Optional[Bool[Tensor, "A"]] = None, with_semantics: bool = True) -> Surfels:
    """Decodes the surfels of the selected anchors for one viewpoint."""
    anchor_ids = torch.arange(params["anchors"].shape[0], device=params["anchors"].device)
    if selected is not None:
        anchor_ids = anchor_ids[selected]
    anchors = params["anchors"][anchor_ids]
    features = params["geometry_features"][anchor_ids]
    view = anchors - camera_center
    view_dirs = view / view.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    attrs = decoders(features, params["semantic_features"][anchor_ids], view_dirs, with_semantics=with_semantics)

    scaling = torch.exp(params["scaling"][anchor_ids])  # [A', 5]
    k = decoders.k
    means = anchors[:, None, :] + params["offsets"][anchor_ids] * scaling[:, None, :3]
    scales = scaling[:, None, 3:] * torch.sigmoid(attrs.scale_logits)
    slot = anchor_ids[:, None] * k + torch.arange(k, device=anchor_ids.device)[None, :]
    # Scaffold-GS: only surfels with positive opacity exist. One nonzero (one host sync) for all eight
    # attributes, where boolean indexing each would sync eight times; same row-major order.
    kept = (attrs.opacity > 0.0).reshape(-1).nonzero().squeeze(1)

    def pick(values: Tensor) -> Tensor:  # [A', K, ...] -> [N, ...]
        return values.reshape(-1, *values.shape[2:]).index_select(0, kept)

    return Surfels(
        means=pick(means),
        quats=pick(attrs.quats),
        scales=pick(scales),
        opacities=pick(attrs.opacity),
        colors=pick(attrs.colors),
        semantic_logits=pick(attrs.semantic_logits),
        anchor_index=pick(anchor_ids[:, None].expand(-1, k)),
        slot_index=pick(slot),
        decoded_anchor_ids=anchor_ids,
    )
