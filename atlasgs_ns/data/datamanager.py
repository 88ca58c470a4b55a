"""Full-image datamanager that moves every map of a batch (not only the image) to the model's device.

With `cache_images="gpu"` (nerfstudio's default) the priors and labels are cached on the GPU once,
next to the images, instead of being copied from pageable host memory at every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple, Type

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig

from atlasgs_ns import distributed
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
from atlasgs_ns.data.dataset import AtlasGSDataset


@dataclass
class AtlasGSDatamanagerConfig(FullImageDatamanagerConfig):
    _target: Type = field(default_factory=lambda: AtlasGSDatamanager)
    dataparser: AtlasGSDataParserConfig = field(default_factory=AtlasGSDataParserConfig)


def batch_to_device(batch: Dict, device) -> Dict:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


class AtlasGSDatamanager(FullImageDatamanager[AtlasGSDataset]):
    config: AtlasGSDatamanagerConfig

    @property
    def dataset_type(self) -> Type[AtlasGSDataset]:
        return AtlasGSDataset

    def sample_train_cameras(self):
        """nerfstudio's order (a fixed seed, the same on every rank); with several ranks each takes every
        world_size-th view of it, so ranks render different views at every step and share each epoch."""
        indices = super().sample_train_cameras()
        world = distributed.world_size()
        if world == 1 or len(indices) < world:
            return indices
        return indices[distributed.rank() :: world]

    def _load_images(self, split, cache_images_device):  # type: ignore[override]
        cached = super()._load_images(split, cache_images_device=cache_images_device)
        if cache_images_device == "gpu":
            cached = [batch_to_device(batch, self.device) for batch in cached]
        return cached

    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_train(step)
        return camera, batch_to_device(data, self.device)

    def next_eval(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval(step)
        return camera, batch_to_device(data, self.device)

    def next_eval_image(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval_image(step)
        return camera, batch_to_device(data, self.device)

    @property
    def fixed_indices_eval_dataloader(self):
        return [(camera, batch_to_device(data, self.device)) for camera, data in super().fixed_indices_eval_dataloader]
