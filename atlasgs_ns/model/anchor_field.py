"""The sparse voxel grid of anchors: positions, features, offsets and scaling (paper §3.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from atlasgs_ns.render.compiled import maybe_compiled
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
                        width: int, height: int, near: float, margin: float = 0.15,
                        compiled: bool = False) -> Bool[Tensor, "A"]:
    """Anchors in front of the camera whose projection lies in the image grown by `margin` per side
    (`compiled`: through torch.compile in training steps)."""
    mask = maybe_compiled(_in_frustum, compiled, dynamic=True)
    return mask(anchors, viewmat, K, float(width), float(height), float(near), float(margin))


def _in_frustum(anchors: Float[Tensor, "A 3"], viewmat: Float[Tensor, "4 4"], K: Float[Tensor, "3 3"],
                width: float, height: float, near: float, margin: float) -> Bool[Tensor, "A"]:
    cam = anchors @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    in_front = z > near
    zs = z.clamp_min(near)
    u = K[0, 0] * cam[:, 0] / zs + K[0, 2]
    v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
    mw, mh = margin * width, margin * height
    return in_front & (u > -mw) & (u < width + mw) & (v > -mh) & (v < height + mh)


def decode_packed(anchors: Float[Tensor, "A 3"], geometry_features: Float[Tensor, "A F"],
                  semantic_features: Float[Tensor, "A S"], offsets: Float[Tensor, "A K 3"], scaling: Float[Tensor, "A 5"],
                  decoders: SurfelDecoders, anchor_ids: Int[Tensor, "V"], camera_center: Float[Tensor, "3"],
                  with_semantics: bool = True) -> Float[Tensor, "V K D"]:
    """Every attribute of the K surfels of each anchor in `anchor_ids`, packed along the last axis in the
    order of PACKED_LAYOUT (one tensor, so the kept surfels are picked with one gather, forward and backward).
    Takes the parameter tensors themselves, not their ParameterDict: anchor refinement replaces them, and a
    compiled version must see new inputs, not new constants (which would recompile at every refinement)."""
    rows = anchors[anchor_ids]
    view = rows - camera_center
    view_dirs = view / view.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    attrs = decoders(geometry_features[anchor_ids], semantic_features[anchor_ids], view_dirs,
                     with_semantics=with_semantics)
    scale = torch.exp(scaling[anchor_ids])  # [V, 5]: 3 offset scales, 2 base surfel scales
    means = rows[:, None, :] + offsets[anchor_ids] * scale[:, None, :3]
    scales = scale[:, None, 3:] * torch.sigmoid(attrs.scale_logits)
    return torch.cat([means, attrs.quats, scales, attrs.opacity[..., None], attrs.colors, attrs.semantic_logits], -1)


PACKED_LAYOUT = (("means", 3), ("quats", 4), ("scales", 2), ("opacities", 1), ("colors", 3))
"""Channels of decode_packed before the semantic logits (the rest)."""
OPACITY_CHANNEL = sum(width for _, width in PACKED_LAYOUT[:3])


def decode_surfels(params: nn.ParameterDict, decoders: SurfelDecoders, camera_center: Float[Tensor, "3"],
                   selected: Optional[Bool[Tensor, "A"]] = None, with_semantics: bool = True,
                   compiled: bool = False) -> Surfels:
    """Decodes the surfels of the selected anchors for one viewpoint (`compiled`: the decoding of training
    steps through torch.compile, same values up to float rounding)."""
    anchor_ids = torch.arange(params["anchors"].shape[0], device=params["anchors"].device)
    if selected is not None:
        anchor_ids = anchor_ids[selected]
    decode = maybe_compiled(decode_packed, compiled, dynamic=True)
    packed = decode(params["anchors"], params["geometry_features"], params["semantic_features"], params["offsets"],
                    params["scaling"], decoders, anchor_ids, camera_center, with_semantics)
    k = decoders.k
    # Scaffold-GS: only surfels with positive opacity exist. One nonzero (one host sync) and one gather for
    # every attribute; same row-major (anchor, k) order as boolean indexing.
    flat = packed.reshape(-1, packed.shape[-1])
    kept = (flat[:, OPACITY_CHANNEL] > 0.0).nonzero().squeeze(1)
    picked = flat.index_select(0, kept)
    fields, start = {}, 0
    for name, width in PACKED_LAYOUT:
        fields[name] = picked[:, start : start + width]
        start += width
    kept_anchor = anchor_ids.index_select(0, kept // k)
    return Surfels(
        means=fields["means"],
        quats=fields["quats"],
        scales=fields["scales"],
        opacities=fields["opacities"][:, 0],
        colors=fields["colors"],
        semantic_logits=picked[:, start:],
        anchor_index=kept_anchor,
        slot_index=kept_anchor * k + kept % k,
        decoded_anchor_ids=anchor_ids,
    )
