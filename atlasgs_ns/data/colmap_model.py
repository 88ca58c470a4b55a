"""Reading a COLMAP model (.bin or .txt) into plain arrays.

Uses nerfstudio's own COLMAP parser so the GPU machine needs no pycolmap. The arrays keep the
original world frame; the dataparser applies nerfstudio's normalisation afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import numpy as np
from nerfstudio.data.utils import colmap_parsing_utils as colmap_io

from atlasgs_ns.data.contract import SceneDataError

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass
class ColmapView:
    """One registered image of the model."""

    name: str
    """Image file name as stored in the model (may include sub-folders)."""
    world_to_camera: np.ndarray
    """[4, 4] OpenCV world->camera."""
    K: np.ndarray
    """[3, 3] pinhole intrinsics at the model's resolution."""
    width: int
    height: int
    keypoints_xy: np.ndarray
    """[M, 2] keypoint pixel positions (COLMAP convention: pixel centres at +0.5)."""
    keypoint_point_ids: np.ndarray
    """[M] int64 id of the triangulated 3D point per keypoint, -1 if none."""


@dataclass
class ColmapModel:
    views: List[ColmapView]
    point_ids: np.ndarray
    """[P] int64 COLMAP ids of the 3D points."""
    points_xyz: np.ndarray
    """[P, 3] float64 positions in the original world frame."""
    points_rgb: np.ndarray
    """[P, 3] uint8 colours."""
    points_error: np.ndarray
    """[P] float reprojection errors."""


def _intrinsics(camera, cameras_file: Path) -> np.ndarray:
    if camera.model not in PINHOLE_MODELS:
        raise SceneDataError(
            f"{cameras_file}: camera {camera.id} has model {camera.model}; only undistorted "
            f"{' / '.join(PINHOLE_MODELS)} cameras are supported (undistort the images first, e.g. with "
            "`colmap image_undistorter`)"
        )
    params = np.asarray(camera.params, dtype=np.float64)
    if camera.model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
    else:
        fx, fy, cx, cy = params
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_colmap_model(sparse_dir: Path) -> ColmapModel:
    """Reads cameras, images and points3D from `sparse_dir`, preferring .bin over .txt."""
    ext = ".bin" if (sparse_dir / "images.bin").exists() else ".txt"
    files = {name: sparse_dir / f"{name}{ext}" for name in ("cameras", "images", "points3D")}
    for path in files.values():
        if not path.exists():
            raise SceneDataError(f"{path}: missing (a COLMAP model needs cameras, images and points3D)")
    readers = {
        ".bin": (colmap_io.read_cameras_binary, colmap_io.read_images_binary, colmap_io.read_points3D_binary),
        ".txt": (colmap_io.read_cameras_text, colmap_io.read_images_text, colmap_io.read_points3D_text),
    }[ext]
    loaded: Dict[str, dict] = {}
    for (name, path), reader in zip(files.items(), readers):
        try:
            loaded[name] = reader(str(path))
        except Exception as err:  # the parsers raise struct/Value/Index errors on truncated files
            raise SceneDataError(f"{path}: cannot be parsed as a COLMAP {name} file ({type(err).__name__}: {err})")

    cameras, images, points = loaded["cameras"], loaded["images"], loaded["points3D"]
    if not images:
        raise SceneDataError(f"{files['images']}: the model has no registered images")
    views = []
    for image_id in sorted(images):
        image = images[image_id]
        if image.camera_id not in cameras:
            raise SceneDataError(f"{files['images']}: image {image.name} refers to unknown camera {image.camera_id}")
        camera = cameras[image.camera_id]
        w2c = np.eye(4)
        w2c[:3, :3] = colmap_io.qvec2rotmat(image.qvec)
        w2c[:3, 3] = image.tvec
        views.append(
            ColmapView(
                name=image.name,
                world_to_camera=w2c,
                K=_intrinsics(camera, files["cameras"]),
                width=int(camera.width),
                height=int(camera.height),
                keypoints_xy=np.asarray(image.xys, dtype=np.float64).reshape(-1, 2),
                keypoint_point_ids=np.asarray(image.point3D_ids, dtype=np.int64).reshape(-1),
            )
        )
    point_ids = np.array(sorted(points), dtype=np.int64)
    xyz = np.array([points[i].xyz for i in point_ids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([points[i].rgb for i in point_ids], dtype=np.uint8).reshape(-1, 3)
    err = np.array([points[i].error for i in point_ids], dtype=np.float64).reshape(-1)
    if len(xyz) and not np.isfinite(xyz).all():
        raise SceneDataError(f"{files['points3D']}: contains non-finite point positions")
    return ColmapModel(views=views, point_ids=point_ids, points_xyz=xyz, points_rgb=rgb, points_error=err)
