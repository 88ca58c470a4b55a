"""Semantic pseudo-labels with Mask2Former (transformers `Mask2FormerForUniversalSegmentation`).

Per-class scores follow Mask2Former's semantic inference (softmax over classes without the "no object"
class, times the sigmoid of each query's mask, summed over queries), computed at the network's input
resolution on the un-padded image region. They are normalised per pixel, summed into the groups of
`class_mapping`, and resized to the image. Hard labels are the argmax of the grouped probabilities
(so "wall 0.3 + door 0.3" beats "chair 0.4"), i.e. exactly the labels `contract.read_semantics`
derives from the soft maps.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from atlasgs_ns.priors.checkpoints import DEFAULT_SEMANTICS_REPO, MissingWeightsError, load_checked_model
from atlasgs_ns.priors.class_mapping import SceneKind, class_to_group, group_probabilities


def semantic_class_scores(class_logits: Float[Tensor, "B Q C1"], mask_logits: Float[Tensor, "B Q h w"]) -> Float[Tensor, "B C h w"]:
    """Mask2Former semantic scores (C = C1 - 1 classes; the last logit is "no object"), not normalised."""
    class_probs = class_logits.float().softmax(-1)[..., :-1]
    return torch.einsum("bqc,bqhw->bchw", class_probs, mask_logits.float().sigmoid())


def grouped_probabilities(class_logits: Float[Tensor, "B Q C1"], mask_logits: Float[Tensor, "B Q h w"],
                          groups: np.ndarray) -> Float[Tensor, "B 4 h w"]:
    """Probabilities of other / wall / floor / ceiling per pixel from the raw Mask2Former outputs."""
    return group_probabilities(semantic_class_scores(class_logits, mask_logits), groups)


def labels_from_probabilities(probs: Float[np.ndarray, "H W 4"]) -> Int[np.ndarray, "H W"]:
    """uint8 labels (argmax); pixels without probability mass are 255 (ignore)."""
    labels = probs.argmax(-1).astype(np.uint8)
    labels[probs.sum(-1) <= 0] = 255
    return labels


class Mask2FormerSegmenter:
    """Batched Mask2Former inference -> grouped probabilities at each image's size."""

    def __init__(self, model, processor, device: torch.device, name: str, scene_kind: SceneKind = "indoor"):
        self.model = model.to(device).eval()
        self.processor = processor
        self.device = device
        self.name = name
        self.groups = class_to_group(model.config.id2label, scene_kind)

    @classmethod
    def load(cls, folder: Path, device: torch.device, scene_kind: SceneKind = "indoor",
             option: str = "--semantics-model") -> "Mask2FormerSegmenter":
        from transformers import Mask2FormerForUniversalSegmentation

        folder, model, processor = load_checked_model(folder, DEFAULT_SEMANTICS_REPO, option, "mask2former",
                                                      "Mask2Former", Mask2FormerForUniversalSegmentation)
        try:
            return cls(model, processor, device, folder.name, scene_kind)
        except ValueError as err:
            raise MissingWeightsError(folder, str(err)) from None

    @torch.inference_mode()
    def predict(self, images: Sequence[np.ndarray]) -> List[np.ndarray]:
        """uint8 RGB images [H, W, 3] -> float32 probabilities [H, W, 4] (other, wall, floor, ceiling)."""
        inputs = self.processor(images=list(images), return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device)
        pixel_mask = inputs["pixel_mask"].to(self.device)
        out = self.model(pixel_values=pixel_values, pixel_mask=pixel_mask)
        masks = F.interpolate(out.masks_queries_logits.float(), size=pixel_values.shape[-2:], mode="bilinear",
                              align_corners=False)
        results = []
        for i, image in enumerate(images):
            rows = int(pixel_mask[i].any(1).sum())  # the processor pads at the bottom / right
            cols = int(pixel_mask[i].any(0).sum())
            probs = grouped_probabilities(out.class_queries_logits[i:i + 1], masks[i:i + 1, :, :rows, :cols], self.groups)
            probs = F.interpolate(probs, size=image.shape[:2], mode="bilinear", align_corners=False)[0]
            results.append(probs.permute(1, 2, 0).cpu().numpy().astype(np.float32))
        return results
