"""Rendering a trained pipeline's training views as metric depth frames in the original COLMAP frame.

Works for any nerfstudio model whose `get_outputs_for_camera` renders a whole `Cameras` and returns
"rgb", "depth" (z-depth) and "accumulation": atlasgs and splatfacto alike.
"""

from __future__ import annotations

import copy
from pathlib import Path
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


def _scene(pipeline):
    """The atlasgs-data parser's SceneMetadata of the training split, or None for any other dataparser."""
    from atlasgs_ns.data.scene_metadata import SCENE_METADATA_KEY, SceneMetadata

    scene = pipeline.datamanager.train_dataparser_outputs.metadata.get(SCENE_METADATA_KEY)
    return scene if isinstance(scene, SceneMetadata) else None


def _to_original(pipeline, xyz: torch.Tensor) -> np.ndarray:
    from atlasgs_ns.data.dataparser import normalised_to_original

    outputs = pipeline.datamanager.train_dataparser_outputs
    return normalised_to_original(xyz.double().cpu(), outputs.dataparser_transform.double().cpu(),
                                  float(outputs.dataparser_scale)).numpy()


def sfm_points_original(pipeline) -> Optional[np.ndarray]:
    """float [N, 3] the run's SfM points in the original COLMAP frame, or None when its dataparser gives none
    (only the atlasgs-data parser's scene metadata holds them)."""
    scene = _scene(pipeline)
    if scene is None or len(scene.points.xyz) == 0:
        return None
    return _to_original(pipeline, scene.points.xyz)


def prior_points_original(pipeline, stride: int = 8) -> Optional[np.ndarray]:
    """float [N, 3] the surface the depth priors see, original frame: the run's depth-prior seeds when it was
    trained with them, else every `stride`-th pixel of the training views' priors back-projected with the
    dataparser's alignments (fitted once at load; fitted again here only where the metadata has none); None
    when the scene has no depth priors or none aligns."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.prior_seeds import aligned_prior_points, depth_prior_seed_points

    scene = _scene(pipeline)
    if scene is None:
        return None
    if scene.prior_seeds is not None and len(scene.prior_seeds.xyz):
        return _to_original(pipeline, scene.prior_seeds.xyz)
    if not scene.priors.has_depth:
        return None
    model = read_colmap_model(contract.find_sparse_dir(scene.scene_dir))
    by_stem = {Path(v.name).stem: v for v in model.views}
    views = [by_stem[stem] for stem in scene.image_stems]
    alignments = metric_prior_alignments(scene)
    if alignments is not None:
        xyz = aligned_prior_points(views, scene.priors.depth, alignments, scene.depth_prior_kind, stride)
    else:
        xyz, _, _ = depth_prior_seed_points(model, views, scene.priors.depth,
                                            pipeline.datamanager.train_dataparser_outputs.image_filenames,
                                            scene.depth_prior_kind, stride)
    return xyz if len(xyz) else None


def metric_prior_alignments(scene) -> Optional[list]:
    """Per training view, the dataparser's prior alignment back in the metric frame (a PriorAlignment; None where
    it was not usable), or None when the metadata holds no alignment of every view."""
    from atlasgs_ns.data.prior_seeds import PriorAlignment

    alignment = scene.prior_alignment
    if alignment is None or len(alignment.usable) != len(scene.image_stems):
        return None
    # the dataparser stores a * unit, b * unit with unit = scale (depth priors) or 1 / scale (disparity priors)
    scale = float(scene.dataparser_scale)
    unit = scale if scene.depth_prior_kind == "depth" else 1.0 / scale
    values = alignment.scale_shift.double().cpu().numpy() / unit
    return [PriorAlignment(float(a), float(b), 0, 0.0) if bool(ok) else None
            for (a, b), ok in zip(values, alignment.usable.tolist())]


def intrinsics(camera: Cameras) -> np.ndarray:
    K = np.eye(3)
    K[0, 0], K[1, 1] = float(camera.fx.reshape(())), float(camera.fy.reshape(()))
    K[0, 2], K[1, 2] = float(camera.cx.reshape(())), float(camera.cy.reshape(()))
    return K


@torch.no_grad()
def render_depth_frames(pipeline, depth_output: DepthOutput = "depth", min_accumulation: float = 0.5,
                        downscale: int = 1, progress=None, split: str = "train",
                        semantics: bool = False) -> Iterator[DepthFrame]:
    """Yields one DepthFrame per view of `split` ('train' or 'eval'), metric depth, original frame.

    Pixels whose accumulated opacity is below `min_accumulation` are marked invalid (depth 0).
    semantics: also carry the rendered class probabilities ("semantics_probs", renormalised per pixel;
    KeyError when the model renders none).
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
        probs = None
        if semantics:
            if "semantics_probs" not in out:
                raise KeyError(f"the model renders no 'semantics_probs' (it has: {sorted(out)})")
            blended = out["semantics_probs"].float()  # sum_i w_i p_i: sums to the accumulation
            probs = (blended / blended.sum(-1, keepdim=True).clamp_min(1e-6)).cpu().numpy()
        yield DepthFrame(
            depth=depth_m.cpu().numpy(),
            K=intrinsics(camera),
            viewmat=original_viewmat(camera.camera_to_worlds.reshape(3, 4), transform, scale),
            rgb=out["rgb"].clamp(0, 1).float().cpu().numpy(),
            semantics=probs,
        )
