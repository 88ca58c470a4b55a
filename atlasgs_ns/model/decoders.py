"""The four small MLPs that decode anchor features into K surfels each (paper eq. 2).

Geometry (opacity, scales, rotation) is view-independent; only colour sees the view direction.
Semantics have their own feature and decoder so they never share capacity with geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor, nn

from atlasgs_ns.data.contract import NUM_CLASSES


def mlp(in_dim: int, out_dim: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(inplace=True), nn.Linear(width, out_dim))


@dataclass
class DecodedAttributes:
    opacity: Float[Tensor, "A K"]
    """tanh output; surfels with opacity <= 0 are dropped before rendering."""
    scale_logits: Float[Tensor, "A K 2"]
    quats: Float[Tensor, "A K 4"]
    colors: Float[Tensor, "A K 3"]
    semantic_logits: Float[Tensor, "A K C"]


class SurfelDecoders(nn.Module):
    def __init__(self, feature_dim: int = 32, semantic_dim: int = 32, offsets_per_anchor: int = 10, width: int = 32):
        super().__init__()
        k = offsets_per_anchor
        self.k = k
        self.opacity = mlp(feature_dim, k, width)
        self.covariance = mlp(feature_dim, k * 6, width)
        self.color = mlp(feature_dim + 3, k * 3, width)
        self.semantics = mlp(semantic_dim, k * NUM_CLASSES, width)
        with torch.no_grad():  # start every surfel visible and faint (tanh ~ 0.1), like splatfacto's 0.1
            self.opacity[-1].bias.fill_(0.1)

    def forward(
        self,
        geometry_features: Float[Tensor, "A F"],
        semantic_features: Float[Tensor, "A S"],
        view_dirs: Float[Tensor, "A 3"],
        with_semantics: bool = True,
    ) -> DecodedAttributes:
        a, k = geometry_features.shape[0], self.k
        cov = self.covariance(geometry_features).view(a, k, 6)
        colors = torch.sigmoid(self.color(torch.cat([geometry_features, view_dirs], -1))).view(a, k, 3)
        if with_semantics:
            semantic_logits = self.semantics(semantic_features).view(a, k, NUM_CLASSES)
        else:
            semantic_logits = geometry_features.new_zeros((a, k, NUM_CLASSES))
        return DecodedAttributes(
            opacity=torch.tanh(self.opacity(geometry_features)).view(a, k),
            scale_logits=cov[..., :2],
            quats=cov[..., 2:],
            colors=colors,
            semantic_logits=semantic_logits,
        )
