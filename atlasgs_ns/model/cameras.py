"""nerfstudio Cameras -> the rasterizer's SurfelCamera."""

from __future__ import annotations

from typing import Tuple

import torch
from nerfstudio.cameras.cameras import Cameras
from torch import Tensor

from atlasgs_ns.render.compiled import maybe_compiled

from atlasgs_ns.render.types import SurfelCamera

HOST_IMAGE_SIZE = "host_image_size"
"""Camera metadata key of (width, height) as Python ints, set by the training datamanager: the cameras'
own width and height live on the device, and reading them back would make the host wait for the GPU."""


def image_size(camera: Cameras) -> Tuple[int, int]:
    """(width, height) of a single camera, from its host-side metadata when it has them, else in one read."""
    size = (camera.metadata or {}).get(HOST_IMAGE_SIZE)
    if size is not None:
        return int(size[0]), int(size[1])
    width, height = torch.cat([camera.width.reshape(1), camera.height.reshape(1)]).tolist()
    return int(width), int(height)


def on_device_with_host_size(camera: Cameras, device) -> Cameras:
    """`camera` moved to `device`, its (width, height) kept in its metadata as Python ints (read before the
    move: free for a camera on the host), so that rendering it reads nothing back."""
    size = image_size(camera)
    moved = camera.to(device)
    moved.metadata = {**(moved.metadata or {}), HOST_IMAGE_SIZE: size}
    return moved


def camera_matrices(c2w: Tensor, fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor) -> Tuple[Tensor, Tensor]:
    """(OpenCV world->camera [4, 4], intrinsics [3, 3]) of an OpenGL camera-to-world [3, 4] and its pinhole
    parameters (any shape of one element); tensors only, so that training steps compile it."""
    c2w = c2w.reshape(3, 4)
    c2w_cv = torch.eye(4, device=c2w.device, dtype=c2w.dtype)
    c2w_cv[:3, :4] = c2w
    c2w_cv[:3, 1:3] = -c2w_cv[:3, 1:3]  # OpenGL (y up, z back) -> OpenCV (y down, z forward)
    viewmat = torch.linalg.inv_ex(c2w_cv).inverse  # linalg.inv would read its error code back from the device
    K = torch.eye(3, device=c2w.device, dtype=c2w.dtype)
    K[0, 0] = fx.reshape(())
    K[1, 1] = fy.reshape(())
    K[0, 2] = cx.reshape(())
    K[1, 2] = cy.reshape(())
    return viewmat, K


def to_surfel_camera(camera: Cameras, camera_to_world=None, compiled: bool = False) -> SurfelCamera:
    """One nerfstudio camera (OpenGL c2w, normalised frame) as an OpenCV world->camera SurfelCamera
    (`compiled`: its matrices through torch.compile in training steps)."""
    if camera.shape not in ((), (1,)):
        raise ValueError(f"expected a single camera, got shape {tuple(camera.shape)}")
    c2w = camera.camera_to_worlds if camera_to_world is None else camera_to_world
    matrices = maybe_compiled(camera_matrices, compiled, dynamic=False)
    viewmat, K = matrices(c2w, camera.fx, camera.fy, camera.cx, camera.cy)
    width, height = image_size(camera)
    return SurfelCamera(viewmat=viewmat, K=K, width=width, height=height)
