"""Monocular depth priors with Depth Anything V2 (transformers `DepthAnythingForDepthEstimation`).

The relative checkpoints (e.g. depth-anything/Depth-Anything-V2-Small-hf) predict affine-invariant
*inverse* depth: the maps are written as they come and scene.json says "depth_prior": "disparity".
Metric checkpoints (config.depth_estimation_type == "metric", e.g. Depth-Anything-V2-Metric-Indoor-*)
predict depth, recorded as "depth". Values <= 0 (the relative head is a ReLU) are invalid pixels (0).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from atlasgs_ns.priors.checkpoints import DEFAULT_DEPTH_REPO, load_checked_model


class DepthAnythingPredictor:
    """Batched Depth Anything inference at the checkpoint's resolution, resized back to each image."""

    def __init__(self, model, processor, device: torch.device, name: str):
        self.model = model.to(device).eval()
        self.processor = processor
        self.device = device
        self.name = name

    @classmethod
    def load(cls, folder: Path, device: torch.device, option: str = "--depth-model") -> "DepthAnythingPredictor":
        from transformers import DepthAnythingForDepthEstimation

        folder, model, processor = load_checked_model(folder, DEFAULT_DEPTH_REPO, option, "depth_anything",
                                                      "Depth Anything", DepthAnythingForDepthEstimation)
        processor.do_pad = False  # Depth Anything resizes to multiples of the patch size; padding would shift the map
        return cls(model, processor, device, folder.name)

    @property
    def kind(self) -> Literal["depth", "disparity"]:
        """What the maps hold, in scene.json's terms."""
        return "depth" if self.model.config.depth_estimation_type == "metric" else "disparity"

    @torch.inference_mode()
    def predict(self, images: Sequence[np.ndarray]) -> List[np.ndarray]:
        """uint8 RGB images [H, W, 3] (any sizes) -> float32 maps [H, W], 0 = invalid."""
        inputs = self.processor(images=list(images), return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device)
        predicted = self.model(pixel_values=pixel_values).predicted_depth  # [B, h, w]
        maps = []
        for image, pred in zip(images, predicted):
            resized = F.interpolate(pred[None, None].float(), size=image.shape[:2], mode="bilinear", align_corners=False)
            value = resized[0, 0].cpu().numpy()
            maps.append(np.where(np.isfinite(value) & (value > 0), value, 0.0).astype(np.float32))
        return maps
