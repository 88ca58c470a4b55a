"""Normal priors: from a user-provided estimator, or derived from a depth prior.

Both produce unit normals in the OpenCV camera frame (x right, y down, z forward), flipped to face
the camera (n . ray < 0); invalid pixels are all-zero (contract §2).

Derived normals: the depth prior is turned into z-depth (disparity -> 1 / disparity; an affine-invariant
disparity has an unknown shift, so this depth is only approximately an affine transform of the true
one, and the normals inherit that bias), back-projected with the image's pinhole intrinsics, and the
normal at each pixel is the cross product of the central differences to its 4 neighbours. Pixels on
the image border, next to an invalid depth, or seen at a grazing angle (|cos| < GRAZING_COS, which
is where depth discontinuities end up) are invalid.

Estimator: a TorchScript file (`torch.jit.save`, .pt/.ts) or a torch.export program (.pt2) taking
float RGB in [0, 1], [B, 3, H, W], and returning normals [B, 3, H, W] at the same size, in the OpenCV
camera frame or (`convention="opengl"`: x right, y up, z backward) in the OpenGL one.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Literal, Sequence, Tuple

import numpy as np
import torch
from jaxtyping import Bool, Float

from atlasgs_ns.priors.checkpoints import MissingWeightsError

GRAZING_COS = 0.05  # about 87 degrees between the normal and the viewing ray


def pixel_rays(K: np.ndarray, hw: Tuple[int, int]) -> Float[np.ndarray, "H W 3"]:
    """Camera-frame rays with z = 1 through the pixel centres (COLMAP convention: centre at +0.5)."""
    height, width = hw
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], -1)


def depth_from_prior(values: Float[np.ndarray, "H W"], valid: Bool[np.ndarray, "H W"],
                     kind: Literal["depth", "disparity"]) -> Float[np.ndarray, "H W"]:
    """z-depth (relative) from a depth prior map; invalid pixels are 0."""
    values = values.astype(np.float64)
    if kind == "disparity":
        with np.errstate(divide="ignore"):
            return np.where(valid, 1.0 / np.where(valid, values, 1.0), 0.0)
    return np.where(valid, values, 0.0)


def face_camera(normals: Float[np.ndarray, "H W 3"], rays: Float[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W 3"]:
    """Flips normals that point away from the camera (n . ray > 0)."""
    away = (normals * rays).sum(-1, keepdims=True) > 0
    return np.where(away, -normals, normals)


def normals_from_depth(depth: Float[np.ndarray, "H W"], K: np.ndarray) -> Tuple[Float[np.ndarray, "H W 3"], Bool[np.ndarray, "H W"]]:
    """Unit camera-frame normals of a z-depth map (0 = invalid) -> (normals float32 [H, W, 3], valid [H, W])."""
    rays = pixel_rays(K, depth.shape)
    points = rays * depth[..., None]
    valid_depth = depth > 0
    du = np.zeros_like(points)
    dv = np.zeros_like(points)
    du[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dv[1:-1] = points[2:] - points[:-2]
    normals = face_camera(np.cross(dv, du), rays)
    norm = np.linalg.norm(normals, axis=-1)
    valid = np.zeros_like(valid_depth)
    valid[1:-1, 1:-1] = (valid_depth[1:-1, 1:-1] & valid_depth[:-2, 1:-1] & valid_depth[2:, 1:-1]
                         & valid_depth[1:-1, :-2] & valid_depth[1:-1, 2:])
    valid &= norm > 1e-12
    unit = normals / np.maximum(norm, 1e-12)[..., None]
    cos = -(unit * rays).sum(-1) / np.linalg.norm(rays, axis=-1)
    valid &= cos >= GRAZING_COS
    return np.where(valid[..., None], unit, 0.0).astype(np.float32), valid


class TorchNormalEstimator:
    """A user's pretrained normal estimator saved as TorchScript (.pt/.ts) or torch.export (.pt2)."""

    def __init__(self, module, device: torch.device, convention: Literal["opencv", "opengl"], name: str):
        self.module = module
        self.device = device
        self.convention = convention
        self.name = name

    @classmethod
    def load(cls, path: Path, device: torch.device, convention: Literal["opencv", "opengl"] = "opencv",
             option: str = "--normal-model") -> "TorchNormalEstimator":
        path = Path(path).expanduser()
        if not path.is_file():
            raise MissingWeightsError(path, f"normal estimator not found: {option} expects a TorchScript (.pt, .ts) "
                                      "or torch.export (.pt2) file; leave it out to derive normals from the depth priors")
        try:
            if path.suffix == ".pt2":
                module = torch.export.load(str(path)).module()
                module.to(device)
            else:
                module = torch.jit.load(str(path), map_location=device)
                module.eval()
        except Exception as err:  # torch raises RuntimeError/ValueError/zip errors for foreign files
            raise MissingWeightsError(path, f"cannot be loaded as a TorchScript or torch.export model "
                                      f"({type(err).__name__}: {err})") from None
        return cls(module, device, convention, path.name)

    @torch.inference_mode()
    def predict(self, images: Sequence[np.ndarray], Ks: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, np.ndarray]]:
        """uint8 RGB images [H, W, 3] of one size, their intrinsics [3, 3] -> [(normals [H, W, 3], valid [H, W])]."""
        batch = torch.from_numpy(np.stack(images)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        out = self.module(batch)
        if out.shape != batch.shape:
            raise ValueError(f"normal estimator {self.name}: output shape {tuple(out.shape)}, expected "
                             f"{tuple(batch.shape)} ([B, 3, H, W] like its input)")
        normals = out.permute(0, 2, 3, 1).float().cpu().numpy().astype(np.float64)
        if self.convention == "opengl":
            normals = normals * np.array([1.0, -1.0, -1.0])
        results = []
        for n, K in zip(normals, Ks):
            norm = np.linalg.norm(n, axis=-1)
            valid = np.isfinite(norm) & (norm > 1e-6)
            unit = np.where(valid[..., None], n / np.where(valid, norm, 1.0)[..., None], 0.0)
            unit = face_camera(unit, pixel_rays(K, n.shape[:2]))
            results.append((unit.astype(np.float32), valid))
        return results
