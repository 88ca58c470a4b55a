"""Rendering a trained pipeline's training views as metric depth frames in the original COLMAP frame.

Works for any nerfstudio model whose `get_outputs_for_camera` renders a whole `Cameras` and returns
"rgb", "depth" (z-depth) and "accumulation": atlasgs and splatfacto alike.
"""

from __future__ import annotations

import copy
from typing import Iterator, Literal, Optional

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras

from atlasgs_ns.fusion.frames import DepthFrame

DepthOutput = Literal["auto", "depth", "depth_median"]


def original_viewmat(camera_to_world_ns: torch.Tensor, transform: torch.Tensor, scale: float) -> np.ndarray:
    """[3,4] nerfstudio c2w (OpenGL, normalised frame) -> [4,4] OpenCV world->camera in the original frame."""
    c2w = np.eye(4)
    c2w[:3, :4] = camera_to_world_ns.double().cpu().numpy()
    c2w[:3, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
    rotation = transform[:3, :3].double().cpu().numpy()
    translation = transform[:3, 3].double().cpu().numpy()
    original = np.eye(4)
    original[:3, :3] = rotation.T @ c2w[:3, :3]
    original[:3, 3] = rotation.T @ (c2w[:3, 3] / scale - translation)
    return np.linalg.inv(original)


def intrinsics(camera: Cameras) -> np.ndarray:
    K = np.eye(3)
    K[0, 0], K[1, 1] = float(camera.fx.reshape(())), float(camera.fy.reshape(()))
    K[0, 2], K[1, 2] = float(camera.cx.reshape(())), float(camera.cy.reshape(()))
    return K


@torch.no_grad()
def render_depth_frames(pipeline, depth_output: DepthOutput = "depth", min_accumulation: float = 0.5,
                        downscale: int = 1, progress=None, split: str = "train") -> Iterator[DepthFrame]:
    """Yields one DepthFrame per view of `split` ('train' or 'eval'), metric depth, original frame.

    Pixels whose accumulated opacity is below `min_accumulation` are marked invalid (depth 0).
    """
    model = pipeline.model
    manager = pipeline.datamanager
    outputs_meta = manager.train_dataparser_outputs
    transform, scale = outputs_meta.dataparser_transform, float(outputs_meta.dataparser_scale)
    dataset = manager.train_dataset if split == "train" else manager.eval_dataset
    cameras: Cameras = dataset.cameras
    model.eval()
    if hasattr(model, "set_background"):
        model.set_background(torch.zeros(3, device=model.device))
    indices = range(len(cameras))
    for index in (progress(indices) if progress is not None else indices):
        camera = cameras[index : index + 1]
        if downscale > 1:
            camera = copy.deepcopy(camera)
            camera.rescale_output_resolution(1.0 / downscale)
        out = model.get_outputs_for_camera(camera.to(model.device))
        key = ("depth_median" if "depth_median" in out else "depth") if depth_output == "auto" else depth_output
        if key not in out:
            raise KeyError(f"the model renders no '{key}' (it has: {sorted(out)})")
        depth = out[key][..., 0].float()
        valid = out["accumulation"][..., 0] >= min_accumulation
        depth_m = torch.where(valid & torch.isfinite(depth), depth / scale, torch.zeros_like(depth))
        yield DepthFrame(
            depth=depth_m.cpu().numpy(),
            K=intrinsics(camera),
            viewmat=original_viewmat(camera.camera_to_worlds.reshape(3, 4), transform, scale),
            rgb=out["rgb"].clamp(0, 1).float().cpu().numpy(),
        )
