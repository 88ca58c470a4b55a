"""The COLMAP model of a scene: where it is, its format, and reading it with every check (pycolmap, lazily;
nerfstudio's own parser where pycolmap is not installed)."""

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
class CameraSummary:
    model_name: str
    width: int
    height: int


@dataclass(frozen=True)
class ImageSummary:
    name: str
    camera_id: int


@dataclass
class SparseModelSummary:
    """What the checks need of a model read without pycolmap: the same attribute names as a
    pycolmap.Reconstruction's `cameras` and `images`."""

    cameras: Dict[int, CameraSummary]
    images: Dict[int, ImageSummary]


def read_sparse_model(sparse_dir: Path):
    """Reads and checks the COLMAP model in `sparse_dir` -> pycolmap.Reconstruction, or, where pycolmap is not
    installed (a GPU machine that only trains), a SparseModelSummary read with nerfstudio's COLMAP parser.

    Checks: files complete and not truncated, only SIMPLE_PINHOLE/PINHOLE cameras, at least one
    registered image and one 3D point, finite positions, and every observation listed in images.*
    backed by a 3D point in points3D.* (catches a text file cut at a line boundary).
    """
    sparse_dir = Path(sparse_dir)
    fmt = sparse_model_format(sparse_dir)
    if fmt == "bin":
        check_colmap_binary(sparse_dir)
    try:
        import pycolmap
    except ImportError:
        return _read_with_nerfstudio(sparse_dir, fmt)
    rec = pycolmap.Reconstruction()
    try:
        rec.read_binary(str(sparse_dir)) if fmt == "bin" else rec.read_text(str(sparse_dir))
    except Exception as err:  # pycolmap raises ValueError/IndexError/RuntimeError on malformed files
        raise SceneDataError(sparse_dir, f"cannot read the COLMAP {fmt} model ({type(err).__name__}: {err})") from None
    _check_model(
        sparse_dir, fmt,
        camera_models={camera_id: camera.model_name for camera_id, camera in rec.cameras.items()},
        num_images=rec.num_reg_images(),
        xyz=np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3),
        seen_in_images=sum(int(im.num_points3D) for im in rec.images.values()),
        in_tracks=sum(int(p.track.length()) for p in rec.points3D.values()),
    )
    return rec


def _read_with_nerfstudio(sparse_dir: Path, fmt: str) -> SparseModelSummary:
    from nerfstudio.data.utils import colmap_parsing_utils as colmap_io

    readers = {"bin": (colmap_io.read_cameras_binary, colmap_io.read_images_binary, colmap_io.read_points3D_binary),
               "txt": (colmap_io.read_cameras_text, colmap_io.read_images_text, colmap_io.read_points3D_text)}[fmt]
    try:
        cameras, images, points = (read(str(sparse_dir / f"{name}.{fmt}")) for read, name in zip(readers, SPARSE_FILES))
    except Exception as err:  # the parsers raise struct/Value/Index errors on malformed files
        raise SceneDataError(sparse_dir, f"cannot read the COLMAP {fmt} model ({type(err).__name__}: {err})") from None
    _check_model(
        sparse_dir, fmt,
        camera_models={camera_id: camera.model for camera_id, camera in cameras.items()},
        num_images=len(images),
        xyz=np.array([p.xyz for p in points.values()], dtype=np.float64).reshape(-1, 3),
        seen_in_images=sum(int((np.asarray(im.point3D_ids) != -1).sum()) for im in images.values()),
        in_tracks=sum(len(p.image_ids) for p in points.values()),
    )
    return SparseModelSummary(
        cameras={i: CameraSummary(c.model, int(c.width), int(c.height)) for i, c in cameras.items()},
        images={i: ImageSummary(im.name, int(im.camera_id)) for i, im in images.items()},
    )


def _check_model(sparse_dir: Path, fmt: str, camera_models: Dict[int, str], num_images: int, xyz: np.ndarray,
                 seen_in_images: int, in_tracks: int) -> None:
    """xyz: [P, 3] the 3D points' positions; seen_in_images / in_tracks: observations counted both ways."""
    cameras_file, images_file, points_file = (sparse_dir / f"{n}.{fmt}" for n in SPARSE_FILES)
    for camera_id, model_name in camera_models.items():
        if model_name not in SUPPORTED_CAMERA_MODELS:
            raise SceneDataError(
                cameras_file,
                f"camera {camera_id} has model {model_name}; only undistorted "
                f"{'/'.join(SUPPORTED_CAMERA_MODELS)} cameras are supported (run `colmap image_undistorter`)",
            )
    if num_images == 0:
        raise SceneDataError(images_file, "the model has no registered images")
    if len(xyz) == 0:
        raise SceneDataError(points_file, "the model has no 3D points (SfM points seed the Gaussians)")
    if not np.isfinite(xyz).all():
        raise SceneDataError(points_file, f"{int((~np.isfinite(xyz)).any(1).sum())} 3D points have non-finite positions")
    if seen_in_images != in_tracks:
        raise SceneDataError(
            points_file,
            f"inconsistent with {images_file.name}: the images list {seen_in_images} observations of 3D points, "
            f"the tracks {in_tracks} (truncated file?)",
        )


def check_model_against_images(rec, sparse_dir: Path, images: Dict[str, Path],
                               image_sizes: Dict[str, Tuple[int, int]]) -> List[SceneDataError]:
    """Every registered image must have a file in images/ whose size equals its camera's size."""
    problems: List[SceneDataError] = []
    images_file = Path(sparse_dir) / ("images.bin" if (Path(sparse_dir) / "images.bin").is_file() else "images.txt")
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        stem = Path(image.name).stem
        if stem not in images:
            problems.append(SceneDataError(images_file, f"registered image '{image.name}' has no file in images/"))
            continue
        camera = rec.cameras[image.camera_id]
        hw = image_sizes.get(stem)
        if hw is not None and hw != (camera.height, camera.width):
            problems.append(SceneDataError(
                images[stem],
                f"image is {hw[0]}x{hw[1]} (HxW) but its camera {image.camera_id} in {images_file.name} is "
                f"{camera.height}x{camera.width}; images must not be resized",
            ))
    return problems

