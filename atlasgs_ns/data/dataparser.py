"""The `atlasgs-data` dataparser: a scene folder in the v1 contract -> nerfstudio DataparserOutputs.

Poses and SfM points are oriented, centred and scaled the way nerfstudio's COLMAP parser does it;
the transform back to the original (metric, `sparse/0`) frame is kept in `dataparser_transform` and
`dataparser_scale`. Everything else the model and the dataset need is one typed `SceneMetadata`
(data/scene_metadata.py), the SfM points' semantic labels already voted along their tracks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type

import numpy as np
import torch
from nerfstudio.cameras import camera_utils
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.utils.rich_utils import CONSOLE

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract.sparse_model import ColmapModel, read_colmap_model
from atlasgs_ns.data.resize import resize_labels
from atlasgs_ns.data.scene_metadata import (
    SCENE_METADATA_KEY, PriorDepthAlignment, PriorFiles, PriorPlanePoints, PriorSeeds, SceneMetadata, SfMPoints,
    TrackObservations)
from atlasgs_ns.data.tracks import vote_point_labels_from_views

MAP_FOLDERS = {"semantics": contract.SEMANTICS_DIR, "depth": contract.DEPTH_DIR, "normals": contract.NORMALS_DIR}
"""PriorFiles field -> the contract's folder."""
ALIGNMENT_REFERENCE_STRIDE = 16
"""Pixel stride of the aligned priors that serve as references for views with too few SfM points, when the
anchors are not seeded from them (depth_seed_stride 0)."""


@dataclass
class AtlasGSDataParserConfig(DataParserConfig):
    """Reads a scene folder laid out as in the atlasgs_ns scene contract (docs/data.md)."""

    _target: Type = field(default_factory=lambda: AtlasGSDataParser)
    data: Path = Path()
    downscale_factor: int = 1
    """Integer factor by which images and every per-image map are downscaled on load."""
    orientation_method: Literal["pca", "up", "vertical", "none"] = "up"
    center_method: Literal["poses", "focus", "none"] = "poses"
    auto_scale_poses: bool = True
    """Scale the scene so camera centres fit in [-1, 1], as nerfstudio's COLMAP parser does."""
    scene_scale: float = 1.0
    """Size of the scene box relative to the camera bounds (in the normalised frame)."""
    eval_mode: Literal["interval", "all"] = "interval"
    """'interval': every `eval_interval`-th image is held out for evaluation; 'all': train and eval on all."""
    eval_interval: int = 8
    load_semantics: bool = True
    load_depth_priors: bool = True
    load_normal_priors: bool = True
    depth_seed_stride: int = 0
    """Also seed anchors from the depth priors: every N-th pixel of each training image, back-projected after
    aligning its prior to the SfM points it observes (0 = off; SfM points only, as in the paper)."""
    depth_seed_cell_m: float = 0.05
    """Keep one depth-prior seed per cell of this size (scene units) so seeds do not outnumber the surface."""
    depth_seed_max_error: float = 0.1
    """Skip an image whose aligned prior misses its own SfM depths by more than this (median, relative): it
    gives no seeds, and the depth loss fits its scale and shift to the render instead."""
    prior_alignment_cache: Optional[Path] = None
    """File (data/alignment_cache.py) holding the training split's prior alignment, seeds and plane points: read
    when made from the same inputs, else computed and written. ns-train sets it beside the run's config.yml, so
    the run's later loads (ns-export) skip the joint alignment. None: always computed."""


def skip_folders(config: AtlasGSDataParserConfig) -> List[str]:
    """The optional map folders that `config` does not load (so they are not checked either)."""
    wanted = {"semantics": config.load_semantics, "depth": config.load_depth_priors,
              "normals": config.load_normal_priors}
    return [MAP_FOLDERS[key] for key, load in wanted.items() if not load]


def _stem(name: str) -> str:
    return Path(name).stem


def split_indices(num_images: int, eval_mode: str, eval_interval: int) -> Dict[str, np.ndarray]:
    """Train/eval indices; with 'interval', image i is held out when i % eval_interval == 0."""
    all_idx = np.arange(num_images)
    if eval_mode == "all" or num_images < 2:
        return {"train": all_idx, "val": all_idx, "test": all_idx}
    if eval_interval < 2:
        raise ValueError(f"eval_interval must be >= 2, got {eval_interval}")
    eval_idx = all_idx[all_idx % eval_interval == 0]
    train_idx = all_idx[all_idx % eval_interval != 0]
    return {"train": train_idx, "val": eval_idx, "test": eval_idx}


class AtlasGSDataParser(DataParser):
    config: AtlasGSDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        scene = Path(self.config.data)
        if not scene.is_dir():
            raise contract.SceneDataError(f"{scene}: scene folder does not exist")
        if not getattr(self, "_scene_checked", False):  # once for all splits: held-out views' files too
            contract.check_scene_files(scene, skip_folders(self.config))
            self._scene_checked = True
        meta = contract.read_scene_json(scene)
        sparse_dir = contract.find_sparse_dir(scene)
        model = read_colmap_model(sparse_dir)
        images_on_disk = contract.list_images(scene)

        views = sorted(model.views, key=lambda v: v.name)
        for view in views:
            if _stem(view.name) not in images_on_disk:
                raise contract.SceneDataError(
                    f"{sparse_dir}: registered image '{view.name}' has no file images/{_stem(view.name)}.png|jpg"
                )
        unregistered = set(images_on_disk) - {_stem(v.name) for v in views}
        if unregistered:
            CONSOLE.print(f"[yellow]{len(unregistered)} image(s) in {scene / 'images'} are not in the COLMAP model and are ignored")

        c2w_opengl = torch.from_numpy(np.stack([_opencv_w2c_to_opengl_c2w(v.world_to_camera) for v in views])).float()
        _, transform = camera_utils.auto_orient_and_center_poses(
            c2w_opengl, method=self.config.orientation_method, center_method=self.config.center_method
        )
        # Apply the returned transform ourselves: nerfstudio 1.1.5's "pca" branch flips the wrong slice of
        # its oriented poses (cameras 1 and 2 instead of rows 1:3), so its poses and transform disagree.
        poses = transform @ c2w_opengl
        scale = 1.0
        if self.config.auto_scale_poses:
            scale = 1.0 / float(torch.max(torch.abs(poses[:, :3, 3])).clamp_min(1e-8))
        poses[:, :3, 3] *= scale

        indices = split_indices(len(views), self.config.eval_mode, self.config.eval_interval)[split]
        chosen = [views[i] for i in indices]
        cameras = Cameras(
            camera_to_worlds=poses[indices, :3, :4],
            fx=torch.tensor([v.K[0, 0] for v in chosen], dtype=torch.float32)[:, None],
            fy=torch.tensor([v.K[1, 1] for v in chosen], dtype=torch.float32)[:, None],
            cx=torch.tensor([v.K[0, 2] for v in chosen], dtype=torch.float32)[:, None],
            cy=torch.tensor([v.K[1, 2] for v in chosen], dtype=torch.float32)[:, None],
            width=torch.tensor([v.width for v in chosen], dtype=torch.int32)[:, None],
            height=torch.tensor([v.height for v in chosen], dtype=torch.int32)[:, None],
            camera_type=CameraType.PERSPECTIVE,
        )
        factor = int(self.config.downscale_factor)
        if factor < 1:
            raise ValueError(f"downscale_factor must be >= 1, got {factor}")
        if factor > 1:
            cameras.rescale_output_resolution(scaling_factor=1.0 / factor, scale_rounding_mode="floor")

        stems = [_stem(v.name) for v in chosen]
        priors = self._find_map_files(scene, stems)
        aabb_half = self.config.scene_scale
        observations = _observations(model, views, indices, factor)
        seeds = alignment = plane_points = None
        if split == "train" and priors.depth is not None:
            alignment, seeds, plane_points = self._cached_alignment(model, chosen, priors, images_on_disk, stems, meta,
                                                                    transform, scale)
        elif split == "train" and self.config.depth_seed_stride > 0:
            raise contract.SceneDataError(
                f"{Path(self.config.data) / contract.DEPTH_DIR}: depth_seed_stride > 0 needs the depth priors"
            )
        labels = None
        if split == "train" and priors.semantics is not None:  # only the training split initialises the model
            labels = _voted_labels(model, chosen, priors.semantics, factor)
        xyz = torch.from_numpy(model.points_xyz).float()
        points = SfMPoints(
            xyz=original_to_normalised(xyz, transform, scale),
            rgb=torch.from_numpy(model.points_rgb),
            ids=torch.from_numpy(model.point_ids),
            error=torch.from_numpy(model.points_error).float(),
            observations=observations,
            labels=labels,
        )
        scene_metadata = SceneMetadata(
            scene_dir=scene, scene_json=scene / contract.SCENE_JSON,
            scene_kind=meta.declared_kind, units=meta.units,
            depth_prior_kind=meta.depth_prior, downscale_factor=factor, dataparser_scale=scale,
            dataparser_transform=transform, camera_centres=poses[indices, :3, 3].clone(), image_stems=stems,
            points=points, priors=priors, prior_seeds=seeds, prior_alignment=alignment, prior_plane_points=plane_points,
        )
        return DataparserOutputs(
            image_filenames=[images_on_disk[s] for s in stems],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-aabb_half] * 3, [aabb_half] * 3], dtype=torch.float32)),
            # points3D_*: nerfstudio's keys, which its pipeline passes to the model as seed points (splatfacto too)
            metadata={SCENE_METADATA_KEY: scene_metadata, "points3D_xyz": points.xyz, "points3D_rgb": points.rgb},
            dataparser_transform=transform,
            dataparser_scale=scale,
        )

    def _cached_alignment(self, model: ColmapModel, views, priors: PriorFiles, images_on_disk, stems, meta,
                          transform: torch.Tensor, scale: float
                          ) -> Tuple[PriorDepthAlignment, Optional[PriorSeeds], Optional[PriorPlanePoints]]:
        """_align_depth_priors, read from / written to `prior_alignment_cache` when one is set."""
        from atlasgs_ns.data.alignment_cache import cache_key, load_aligned, save_aligned

        path = self.config.prior_alignment_cache
        if path is None:
            return self._align_depth_priors(model, views, priors, images_on_disk, stems, meta, transform, scale)
        settings = {"depth_seed_stride": self.config.depth_seed_stride, "depth_seed_cell_m": self.config.depth_seed_cell_m,
                    "depth_seed_max_error": self.config.depth_seed_max_error, "depth_prior": meta.depth_prior,
                    "downscale_factor": int(self.config.downscale_factor), "semantics": priors.semantics is not None,
                    "reference_stride": ALIGNMENT_REFERENCE_STRIDE}
        files = (list(priors.depth) + list(priors.semantics or [])
                 + ([images_on_disk[s] for s in stems] if self.config.depth_seed_stride > 0 else [])
                 + sorted(f for f in contract.find_sparse_dir(Path(self.config.data)).iterdir() if f.is_file()))
        key = cache_key(stems, files, settings, transform, scale)
        cached = load_aligned(path, key)
        if cached is not None:
            CONSOLE.print(f"depth-prior alignment read from {path}")
            return cached
        aligned = self._align_depth_priors(model, views, priors, images_on_disk, stems, meta, transform, scale)
        try:
            save_aligned(path, key, aligned)
        except OSError as error:  # a read-only run folder: the alignment is only recomputed next time
            CONSOLE.print(f"[yellow]could not write the depth-prior alignment cache {path}: {error}")
        return aligned

    def _align_depth_priors(self, model: ColmapModel, views, priors: PriorFiles, images_on_disk, stems, meta,
                            transform: torch.Tensor, scale: float
                            ) -> Tuple[PriorDepthAlignment, Optional[PriorSeeds], Optional[PriorPlanePoints]]:
        """Each training image's prior aligned to the SfM depths (the depth loss's metric targets), with
        depth_seed_stride > 0 the anchor seeds back-projected from the aligned priors, and with semantics the
        aligned priors' floor and ceiling pixels (PriorPlanePoints)."""
        from atlasgs_ns.data.prior_seeds import depth_prior_seed_points, labelled_prior_points, thin_to_cells, usable

        stride = self.config.depth_seed_stride
        seeding = stride > 0
        xyz, rgb, alignments = depth_prior_seed_points(
            model, views, priors.depth, [images_on_disk[s] for s in stems] if seeding else None, meta.depth_prior,
            stride if seeding else ALIGNMENT_REFERENCE_STRIDE, max_relative_error=self.config.depth_seed_max_error,
        )
        ok = [usable(a, self.config.depth_seed_max_error) for a in alignments]
        # metric z = a p + b -> normalised z = scale (a p + b); metric 1/z = a p + b -> normalised 1/z = (a p + b) / scale
        unit = scale if meta.depth_prior == "depth" else 1.0 / scale
        scale_shift = torch.tensor([[a.scale * unit, a.shift * unit] if good else [0.0, 0.0]
                                    for a, good in zip(alignments, ok)], dtype=torch.float32).reshape(-1, 2)
        alignment = PriorDepthAlignment(scale_shift=scale_shift, usable=torch.tensor(ok, dtype=torch.bool))
        errors = [a.relative_error for a, good in zip(alignments, ok) if good]
        CONSOLE.print(f"depth priors aligned to SfM: {sum(ok)}/{len(views)} images "
                      f"(median error {100 * float(np.median(errors)) if errors else float('nan'):.1f} %)")
        plane_points = None
        if priors.semantics is not None:
            plane_xyz, plane_labels = labelled_prior_points(
                views, priors.depth, priors.semantics, alignments, meta.depth_prior, ALIGNMENT_REFERENCE_STRIDE,
                self.config.depth_seed_max_error, classes=(2, 3))
            plane_points = PriorPlanePoints(
                xyz=original_to_normalised(torch.from_numpy(plane_xyz).float(), transform, scale),
                labels=torch.from_numpy(plane_labels))
        if not seeding:
            return alignment, None, plane_points
        xyz, rgb = thin_to_cells(xyz, rgb, self.config.depth_seed_cell_m)
        CONSOLE.print(f"depth-prior seeds: {len(xyz)} points")
        xyz_normalised = original_to_normalised(torch.from_numpy(xyz).float(), transform, scale)
        return alignment, PriorSeeds(xyz=xyz_normalised, rgb=torch.from_numpy(rgb)), plane_points

    def _find_map_files(self, scene: Path, stems: List[str]) -> PriorFiles:
        skipped = skip_folders(self.config)
        found: Dict[str, Optional[List[Path]]] = {}
        for key, folder_name in MAP_FOLDERS.items():
            folder = scene / folder_name
            found[key] = None
            if folder_name in skipped:
                continue
            if not folder.is_dir():
                contract.warn_missing_folder(folder)
                continue
            files = contract.list_map_files(folder)
            missing = [s for s in stems if s not in files]
            if missing:
                raise contract.SceneDataError(
                    f"{folder}: incomplete, no file for {len(missing)} image(s), e.g. '{missing[0]}'"
                )
            found[key] = [files[s] for s in stems]
        return PriorFiles(**found)


def _opencv_w2c_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    c2w = np.linalg.inv(w2c)
    c2w[0:3, 1:3] *= -1  # OpenCV (y down, z forward) -> OpenGL (y up, z backward) camera axes
    return c2w


def _observations(model: ColmapModel, views, indices: np.ndarray, factor: int) -> TrackObservations:
    """SfM track observations of the chosen views: which point is seen where, in the split's image indices.

    Pixel coordinates are scaled by 1/factor so they index the downscaled maps.
    """
    id_to_index = {int(pid): i for i, pid in enumerate(model.point_ids)}
    point_index, image_index, xy = [], [], []
    for local_index, view_index in enumerate(indices):
        view = views[view_index]
        valid = view.keypoint_point_ids >= 0
        pids = view.keypoint_point_ids[valid]
        known = np.array([int(p) in id_to_index for p in pids], dtype=bool)
        point_index.append(np.array([id_to_index[int(p)] for p in pids[known]], dtype=np.int64))
        image_index.append(np.full(int(known.sum()), local_index, dtype=np.int64))
        xy.append(view.keypoints_xy[valid][known] / factor)
    cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)
    return TrackObservations(
        point_index=torch.from_numpy(cat(point_index, (0,)).astype(np.int64)),
        image_index=torch.from_numpy(cat(image_index, (0,)).astype(np.int64)),
        xy=torch.from_numpy(cat(xy, (0, 2)).astype(np.float32)),
    )


def _voted_labels(model: ColmapModel, views, semantics_files: List[Path], factor: int) -> torch.Tensor:
    """int64 [P] majority label of each SfM point over the observations in `views` (-1: no vote), from the
    semantic maps downscaled by `factor` as the dataset's labels are (nearest neighbour)."""
    files = {_stem(v.name): path for v, path in zip(views, semantics_files)}

    def label_map(stem: str) -> np.ndarray:
        hw = contract.peek_map_hw(files[stem])
        labels, _ = contract.read_semantics(files[stem], hw)
        return resize_labels(labels, (hw[0] // factor, hw[1] // factor)) if factor > 1 else labels

    observed = [(_stem(v.name), v.keypoints_xy / factor, v.keypoint_point_ids) for v in views]
    voted = vote_point_labels_from_views(model.point_ids, model.points_xyz, observed, label_map)
    return torch.from_numpy(voted.labels)


def normalised_to_original(points: torch.Tensor, transform: torch.Tensor, scale: float) -> torch.Tensor:
    """[N,3] points in nerfstudio's normalised frame -> the original `sparse/0` frame."""
    rotation, translation = transform[:3, :3], transform[:3, 3]
    return (points / scale - translation) @ rotation


def original_to_normalised(points: torch.Tensor, transform: torch.Tensor, scale: float) -> torch.Tensor:
    """[N,3] points in the original frame -> nerfstudio's normalised frame."""
    return (points @ transform[:3, :3].T + transform[:3, 3]) * scale


def metric_length_to_normalised(length_m: float, scale: float) -> float:
    """A length in scene units (metres) expressed in the normalised frame."""
    if not math.isfinite(length_m) or length_m <= 0:
        raise ValueError(f"length must be positive, got {length_m}")
    return length_m * scale
