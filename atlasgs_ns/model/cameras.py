"""nerfstudio Cameras -> the rasterizer's SurfelCamera."""

from __future__ import annotations

import torch
from nerfstudio.cameras.cameras import Cameras

from atlasgs_ns.render.types import SurfelCamera


def to_surfel_camera(camera: Cameras, camera_to_world=None) -> SurfelCamera:
    """One nerfstudio camera (OpenGL c2w, normalised frame) as an OpenCV world->camera SurfelCamera."""
    if camera.shape not in ((), (1,)):
        raise ValueError(f"expected a single camera, got shape {tuple(camera.shape)}")
    c2w = (camera.camera_to_worlds if camera_to_world is None else camera_to_world).reshape(3, 4)
    c2w_cv = torch.eye(4, device=c2w.device, dtype=c2w.dtype)
    c2w_cv[:3, :4] = c2w
    c2w_cv[:3, 1:3] = -c2w_cv[:3, 1:3]  # OpenGL (y up, z back) -> OpenCV (y down, z forward)
    viewmat = torch.linalg.inv(c2w_cv)
    K = torch.eye(3, device=c2w.device, dtype=c2w.dtype)
    K[0, 0] = camera.fx.reshape(())
    K[1, 1] = camera.fy.reshape(())
    K[0, 2] = camera.cx.reshape(())
    K[1, 2] = camera.cy.reshape(())
    return SurfelCamera(viewmat=viewmat, K=K, width=int(camera.width.reshape(())), height=int(camera.height.reshape(())))
