"""Full-image datamanager that moves every map of a batch (not only the image) to the model's device.

With `cache_images="gpu"` (nerfstudio's default) the priors and labels are cached on the GPU once,
next to the images, instead of being copied from pageable host memory at every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Tuple, Type

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig

from atlasgs_ns.engine import distributed
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
from atlasgs_ns.data.dataset import AtlasGSDataset
from atlasgs_ns.model.cameras import HOST_IMAGE_SIZE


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
        camera.metadata[HOST_IMAGE_SIZE] = self._train_image_sizes()[camera.metadata["cam_idx"]]
        return camera, batch_to_device(data, self.device)

    def _train_image_sizes(self) -> List[Tuple[int, int]]:
        """(width, height) of every training camera, read once from the CPU copy of the cameras (after
        the images were cached, which may undistort them and change the sizes)."""
        if getattr(self, "_image_sizes", None) is None:
            cameras = self.train_dataset.cameras
            self._image_sizes = list(zip(cameras.width.reshape(-1).tolist(), cameras.height.reshape(-1).tolist()))
        return self._image_sizes

    def next_eval(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval(step)
        return camera, batch_to_device(data, self.device)

    def next_eval_image(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_eval_image(step)
        return camera, batch_to_device(data, self.device)

    @property
    def fixed_indices_eval_dataloader(self):
        return [(camera, batch_to_device(data, self.device)) for camera, data in super().fixed_indices_eval_dataloader]
