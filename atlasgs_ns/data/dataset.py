"""Dataset delivering, per image, the RGB image and the prior maps of the scene contract.

Keys added to each batch (all at the image's own, possibly downscaled, resolution):
  semantics          uint8 [H,W] labels, 255 = ignore (argmax of soft labels when given as probabilities)
  semantics_probs    float32 [H,W,4], only for soft pseudo-labels
  mono_depth         float32 [H,W,1] affine-invariant depth (or disparity: SceneMetadata.depth_prior_kind)
  mono_depth_valid   bool [H,W,1]
  mono_normal        float32 [H,W,3] unit normals, OpenCV camera frame, facing the camera
  mono_normal_valid  bool [H,W,1]
A key is absent when its folder is absent (its loss is then off).
"""

from __future__ import annotations

from typing import Dict, Tuple

import cv2
import numpy as np
import numpy.typing as npt
import torch
from nerfstudio.data.datasets.base_dataset import InputDataset

from atlasgs_ns.data import contract
from atlasgs_ns.data.scene_metadata import scene_metadata
from atlasgs_ns.data.resize import resize_image, resize_labels, resize_masked, resize_normals, resize_probabilities


class AtlasGSDataset(InputDataset):
    exclude_batch_keys_from_device = []

    def _camera_hw(self, image_idx: int) -> Tuple[int, int]:
        return int(self.cameras.height[image_idx].item()), int(self.cameras.width[image_idx].item())

    def get_numpy_image(self, image_idx: int) -> npt.NDArray[np.uint8]:
        """[H,W,3] uint8 RGB, resized to the camera's (downscaled) resolution."""
        path = self._dataparser_outputs.image_filenames[image_idx]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise contract.SceneDataError(f"{path}: cannot be read as an image")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return resize_image(image, self._camera_hw(image_idx))

    def _original_hw(self, image_idx: int) -> Tuple[int, int]:
        # Maps are validated against the image file's own size, before any downscaling.
        path = self._dataparser_outputs.image_filenames[image_idx]
        return contract.image_size(path)

    def get_metadata(self, data: Dict) -> Dict[str, torch.Tensor]:
        image_idx = int(data["image_idx"])
        hw = self._camera_hw(image_idx)
        original_hw = self._original_hw(image_idx)
        out: Dict[str, torch.Tensor] = {}
        priors = scene_metadata(self.metadata).priors

        semantics_files = priors.semantics
        if semantics_files is not None:
            labels, probs = contract.read_semantics(semantics_files[image_idx], original_hw)
            if probs is not None:
                probs = resize_probabilities(probs, hw)
                out["semantics_probs"] = torch.from_numpy(probs)
                labels = np.where(probs.max(-1) > 0, probs.argmax(-1), contract.IGNORE_LABEL).astype(np.uint8)
            else:
                labels = resize_labels(labels, hw)
            out["semantics"] = torch.from_numpy(labels)

        depth_files = priors.depth
        if depth_files is not None:
            depth, valid = contract.read_depth_prior(depth_files[image_idx], original_hw)
            depth, valid = resize_masked(depth, valid, hw)
            out["mono_depth"] = torch.from_numpy(depth)[..., None]
            out["mono_depth_valid"] = torch.from_numpy(valid)[..., None]

        normal_files = priors.normals
        if normal_files is not None:
            normals, valid = contract.read_normal_prior(normal_files[image_idx], original_hw)
            normals, valid = resize_normals(normals, valid, hw)
            out["mono_normal"] = torch.from_numpy(normals)
            out["mono_normal_valid"] = torch.from_numpy(valid)[..., None]
        return out
