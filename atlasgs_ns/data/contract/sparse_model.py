"""The COLMAP model of a scene: where it is, its format, and the one reader of it (pycolmap where installed,
nerfstudio's COLMAP parser otherwise: the GPU machine has no pycolmap), with every contract check.

The arrays keep the original world frame; the dataparser applies nerfstudio's normalisation afterwards."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Tuple

import numpy as np

from atlasgs_ns.data.contract.colmap_binary import check_colmap_binary
from atlasgs_ns.data.contract.constants import SPARSE_DIR_CANDIDATES, SPARSE_FILES, SUPPORTED_CAMERA_MODELS
from atlasgs_ns.data.contract.errors import SceneDataError


def sparse_model_format(sparse_dir: Path) -> Literal["bin", "txt"]:
    """'bin' or 'txt' for a folder holding cameras, images and points3D in one format (bin preferred)."""
    sparse_dir = Path(sparse_dir)
    for ext in ("bin", "txt"):
        if all((sparse_dir / f"{name}.{ext}").is_file() for name in SPARSE_FILES):
            return ext  # type: ignore[return-value]
    present = sorted(p.name for p in sparse_dir.iterdir() if p.stem in SPARSE_FILES) if sparse_dir.is_dir() else []
    raise SceneDataError(
        sparse_dir,
        "incomplete COLMAP model: needs cameras, images and points3D, all .bin or all .txt; "
        f"found {present or 'none of them'}",
    )


def find_sparse_dir(scene: Path) -> Path:
    """SCENE/sparse/0, else SCENE/colmap/sparse/0 (as ns-process-data writes); it must hold a full model."""
    scene = Path(scene)
    for candidate in SPARSE_DIR_CANDIDATES:
        folder = scene / candidate
        if folder.is_dir():
            sparse_model_format(folder)
            return folder
    tried = " or ".join(str(scene / c) for c in SPARSE_DIR_CANDIDATES)
    raise SceneDataError(scene, f"no COLMAP sparse model: expected {tried}")


@dataclass(frozen=True)
class ColmapCamera:
    """One camera of the model."""

    model_name: str
    width: int
    height: int
    params: np.ndarray
    """[N] float64 COLMAP parameters of `model_name`."""


@dataclass
class ColmapView:
    """One registered image of the model."""

    name: str
    """Image file name as stored in the model (may include sub-folders)."""
    camera_id: int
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
    cameras: Dict[int, ColmapCamera]
    views: List[ColmapView]
    """In image-id order."""
    point_ids: np.ndarray
    """[P] int64 COLMAP ids of the 3D points, ascending."""
    points_xyz: np.ndarray
    """[P, 3] float64 positions in the original world frame."""
    points_rgb: np.ndarray
    """[P, 3] uint8 colours."""
    points_error: np.ndarray
    """[P] float reprojection errors."""
    num_observations: int
    """Observations of 3D points counted over the points' tracks."""


# Raw records both parsers are turned into: cameras {id: ColmapCamera}, images {id: (name, camera_id,
# qvec [4] wxyz, tvec [3], xys [M, 2], point3D ids [M] with -1 for none)}, points {id: (xyz, rgb, error, track length)}.


def _parse_with_pycolmap(pycolmap, sparse_dir: Path, fmt: str):
    rec = pycolmap.Reconstruction()
    rec.read_binary(str(sparse_dir)) if fmt == "bin" else rec.read_text(str(sparse_dir))
    cameras = {int(i): ColmapCamera(c.model_name, int(c.width), int(c.height), np.asarray(c.params, np.float64))
               for i, c in rec.cameras.items()}
    images = {}
    for i, im in rec.images.items():
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        x, y, z, w = np.asarray(pose.rotation.quat, dtype=np.float64)
        points2d = im.points2D
        images[int(i)] = (
            im.name, int(im.camera_id), np.array([w, x, y, z]), np.asarray(pose.translation, dtype=np.float64),
            np.array([p.xy for p in points2d], dtype=np.float64).reshape(-1, 2),
            np.array([p.point3D_id if p.has_point3D() else -1 for p in points2d], dtype=np.int64).reshape(-1),
        )
    points = {int(i): (p.xyz, p.color, p.error, int(p.track.length())) for i, p in rec.points3D.items()}
    return cameras, images, points


def _parse_with_nerfstudio(sparse_dir: Path, fmt: str):
    from nerfstudio.data.utils import colmap_parsing_utils as colmap_io

    readers = {"bin": (colmap_io.read_cameras_binary, colmap_io.read_images_binary, colmap_io.read_points3D_binary),
               "txt": (colmap_io.read_cameras_text, colmap_io.read_images_text, colmap_io.read_points3D_text)}[fmt]
    cams, ims, pts = (read(str(sparse_dir / f"{name}.{fmt}")) for read, name in zip(readers, SPARSE_FILES))
    cameras = {int(i): ColmapCamera(c.model, int(c.width), int(c.height), np.asarray(c.params, np.float64))
               for i, c in cams.items()}
    images = {int(i): (im.name, int(im.camera_id), im.qvec, im.tvec,
                       np.asarray(im.xys, dtype=np.float64).reshape(-1, 2),
                       np.asarray(im.point3D_ids, dtype=np.int64).reshape(-1)) for i, im in ims.items()}
    points = {int(i): (p.xyz, p.rgb, p.error, len(p.image_ids)) for i, p in pts.items()}
    return cameras, images, points


def _world_to_camera(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """[4, 4] from COLMAP's wxyz quaternion and translation (nerfstudio's qvec2rotmat for both parsers)."""
    from nerfstudio.data.utils.colmap_parsing_utils import qvec2rotmat

    w2c = np.eye(4)
    w2c[:3, :3] = qvec2rotmat(qvec)
    w2c[:3, 3] = tvec
    return w2c


def _intrinsics(camera: ColmapCamera) -> np.ndarray:
    """[3, 3] of a SIMPLE_PINHOLE or PINHOLE camera."""
    if camera.model_name == "SIMPLE_PINHOLE":
        f, cx, cy = camera.params
        fx = fy = f
    else:
        fx, fy, cx, cy = camera.params
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_colmap_model(sparse_dir: Path, need_points: bool = True) -> ColmapModel:
    """Reads and checks the COLMAP model in `sparse_dir` (.bin preferred over .txt).

    Checks: files complete and not truncated, only SIMPLE_PINHOLE/PINHOLE cameras, at least one
    registered image, every image's camera known, finite point positions and, with `need_points`, at least one
    3D point and every observation listed in images.* backed by a 3D point in points3D.* (catches a text
    file cut at a line boundary). `need_points=False` serves readers of the cameras alone (mesh evaluation).
    """
    sparse_dir = Path(sparse_dir)
    fmt = sparse_model_format(sparse_dir)
    if fmt == "bin":
        check_colmap_binary(sparse_dir)
    try:
        import pycolmap
    except ImportError:
        pycolmap = None
    try:
        cameras, images, points = (_parse_with_nerfstudio(sparse_dir, fmt) if pycolmap is None
                                   else _parse_with_pycolmap(pycolmap, sparse_dir, fmt))
    except Exception as err:  # both parsers raise struct/Value/Index/Runtime errors on malformed files
        raise SceneDataError(sparse_dir, f"cannot read the COLMAP {fmt} model ({type(err).__name__}: {err})") from None
    point_ids = np.array(sorted(points), dtype=np.int64)
    model = ColmapModel(
        cameras=cameras,
        views=[],
        point_ids=point_ids,
        points_xyz=np.array([points[i][0] for i in point_ids], dtype=np.float64).reshape(-1, 3),
        points_rgb=np.array([points[i][1] for i in point_ids], dtype=np.uint8).reshape(-1, 3),
        points_error=np.array([points[i][2] for i in point_ids], dtype=np.float64).reshape(-1),
        num_observations=sum(points[i][3] for i in point_ids),
    )
    _check_model(sparse_dir, fmt, model, images, need_points)
    for image_id in sorted(images):
        name, camera_id, qvec, tvec, xys, ids = images[image_id]
        camera = cameras[camera_id]
        model.views.append(ColmapView(
            name=name, camera_id=camera_id, world_to_camera=_world_to_camera(qvec, tvec), K=_intrinsics(camera),
            width=camera.width, height=camera.height, keypoints_xy=xys, keypoint_point_ids=ids,
        ))
    return model


def _check_model(sparse_dir: Path, fmt: str, model: ColmapModel, images: Dict[int, tuple], need_points: bool) -> None:
    """`images`: the raw image records (name, camera id, qvec, tvec, xys, point3D ids) by image id."""
    cameras_file, images_file, points_file = (sparse_dir / f"{n}.{fmt}" for n in SPARSE_FILES)
    for camera_id, camera in model.cameras.items():
        if camera.model_name not in SUPPORTED_CAMERA_MODELS:
            raise SceneDataError(
                cameras_file,
                f"camera {camera_id} has model {camera.model_name}; only undistorted "
                f"{'/'.join(SUPPORTED_CAMERA_MODELS)} cameras are supported (run `colmap image_undistorter`)",
            )
    if not images:
        raise SceneDataError(images_file, "the model has no registered images")
    xyz = model.points_xyz
    if need_points and len(xyz) == 0:
        raise SceneDataError(points_file, "the model has no 3D points (SfM points seed the Gaussians)")
    if not np.isfinite(xyz).all():
        raise SceneDataError(points_file, f"{int((~np.isfinite(xyz)).any(1).sum())} 3D points have non-finite positions")
    for name, camera_id, *_ in images.values():
        if camera_id not in model.cameras:
            raise SceneDataError(images_file, f"image {name} refers to unknown camera {camera_id}")
    if not need_points:
        return
    seen_in_images = sum(int((record[5] != -1).sum()) for record in images.values())
    if seen_in_images != model.num_observations:
        raise SceneDataError(
            points_file,
            f"inconsistent with {images_file.name}: the images list {seen_in_images} observations of 3D points, "
            f"the tracks {model.num_observations} (truncated file?)",
        )


def check_model_against_images(model: ColmapModel, sparse_dir: Path, images: Dict[str, Path],
                               image_sizes: Dict[str, Tuple[int, int]]) -> List[SceneDataError]:
    """Every registered image must have a file in images/ whose size equals its camera's size."""
    problems: List[SceneDataError] = []
    images_file = Path(sparse_dir) / ("images.bin" if (Path(sparse_dir) / "images.bin").is_file() else "images.txt")
    for view in sorted(model.views, key=lambda v: v.name):
        stem = Path(view.name).stem
        if stem not in images:
            problems.append(SceneDataError(images_file, f"registered image '{view.name}' has no file in images/"))
            continue
        hw = image_sizes.get(stem)
        if hw is not None and hw != (view.height, view.width):
            problems.append(SceneDataError(
                images[stem],
                f"image is {hw[0]}x{hw[1]} (HxW) but its camera {view.camera_id} in {images_file.name} is "
                f"{view.height}x{view.width}; images must not be resized",
            ))
    return problems
