"""Camera and output containers of the surfel rasterizer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from jaxtyping import Float, Int, Bool
from torch import Tensor


@dataclass
class SurfelCamera:
    """One pinhole camera.

    viewmat: world -> camera, OpenCV convention (x right, y down, z forward).
    K: pinhole intrinsics in pixels (skew ignored), for an image of `width` x `height`.
    """

    viewmat: Float[Tensor, "4 4"]
    K: Float[Tensor, "3 3"]
    width: int
    height: int

    def validate(self) -> None:
        if tuple(self.viewmat.shape) != (4, 4):
            raise ValueError(f"SurfelCamera.viewmat must be [4, 4], got {tuple(self.viewmat.shape)}")
        if tuple(self.K.shape) != (3, 3):
            raise ValueError(f"SurfelCamera.K must be [3, 3], got {tuple(self.K.shape)}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"SurfelCamera size must be positive, got {self.width}x{self.height}")


@dataclass
class SurfelRenderOutput:
    """Everything one rasterization pass produces (all [H, W, ...] maps, camera frame).

    features: composited features + background * (1 - alpha).
    alpha: accumulated opacity sum_i w_i, w_i = alpha_i * T_i.
    depth: expected ray-splat *intersection* depth (camera z), alpha-normalised, blended in inverse
        depth: depth = alpha / sum_i w_i / z_i(pixel). This harmonic form is what both backends compute
        exactly (1/z of a planar splat is affine in pixel coordinates); it equals the intersection depth
        wherever one surfel covers the pixel. 0 where nothing is hit.
    depth_median: intersection depth of the surfel at which the transmittance crosses 0.5
        (the last contributing surfel entered while T > 0.5); 0 where nothing is hit.
    normals: camera frame (OpenCV), blended sum_i w_i n_i of unit surfel normals, each oriented to
        face the camera (n . centre < 0). NOT normalised: its length is <= alpha.
    normals_from_depth: camera frame, unit length (0 on the 1-pixel border and where depth is 0),
        facing the camera, from central differences of the back-projected `depth`.
    distortion: sum_{i,j} w_i w_j |d_i - d_j| over contributing surfels, d = splat-centre camera
        depth (the L1 metric-depth form of gsplat 1.4.0, identical on both backends).
    means2d: [N, 2] zeros whose .grad after backward is the densification gradient: dL/d(pixel
        position of each surfel's centre as used by the ray-splat intersection), identical on both
        backends. Read `out.means2d.grad` (None if the pass ran without grad).
    radii: [N] int screen radius in pixels, 0 = not visible.
    visible: [N] bool, radii > 0.
    detached_features: [H, W, D] extra features composited with *detached* blending weights (no
        gradient to geometry or opacity, full gradient to the features), no background; or None.
    inverse_depth: sum_i w_i / z_i, [H, W, 1] (not normalised).
    """

    features: Float[Tensor, "H W C"]
    alpha: Float[Tensor, "H W 1"]
    depth: Float[Tensor, "H W 1"]
    depth_median: Float[Tensor, "H W 1"]
    normals: Float[Tensor, "H W 3"]
    normals_from_depth: Optional[Float[Tensor, "H W 3"]]
    distortion: Optional[Float[Tensor, "H W 1"]]
    means2d: Tensor
    radii: Int[Tensor, "N"]
    visible: Bool[Tensor, "N"]
    detached_features: Optional[Float[Tensor, "H W D"]] = None
    inverse_depth: Optional[Float[Tensor, "H W 1"]] = None
    backend: str = ""

    def normals_world(self, camera: SurfelCamera) -> Float[Tensor, "H W 3"]:
        """`normals` rotated to the world frame (same length, same orientation)."""
        R_cw = camera.viewmat[:3, :3].to(self.normals)
        return self.normals @ R_cw


@dataclass
class RawRender:
    """What a backend hands to the interface before the shared per-pixel post-processing."""

    features: Float[Tensor, "H W C"]  # sum_i w_i f_i (no background)
    alpha: Float[Tensor, "H W 1"]
    normals: Float[Tensor, "H W 3"]  # sum_i w_i n_i, camera frame
    inverse_depth_coeffs: Float[Tensor, "H W 3"]  # sum_i w_i r_i, 1/z_i(P) = r_i . P
    median_ids: Optional[Int[Tensor, "H W"]]  # -1 = none
    distortion: Optional[Float[Tensor, "H W 1"]]
    detached_features: Optional[Float[Tensor, "H W D"]]
    inverse_depth_per_surfel: Float[Tensor, "N 3"]  # r_i (differentiable)
    means2d: Tensor
    radii: Int[Tensor, "N"]
