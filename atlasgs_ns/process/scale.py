"""Metric scale of an SfM model (which has none): from metric depth maps, from a known distance
between two image points, or given.

Metric depth: for every registered image, the ratio of the metric depth at each triangulated keypoint
to that keypoint's SfM depth (z in the camera frame); the scale is the median over images of the
per-image medians, and the spread of the per-image medians is reported (a bad prior shows up there).
Two points "IMG1:x,y IMG2:x,y METRES": each pixel (of the image as SfM saw it, in OUT/_work/images) is lifted to 3D along
its camera ray at the median SfM depth of the triangulated keypoints within `radius_px` of it; the
scale is METRES over the distance of the two 3D points.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import pycolmap

from atlasgs_ns.data.contract import MAP_EXTENSIONS, DEPTH_DIR, SceneDataError, read_depth_prior

MIN_RATIOS_PER_IMAGE = 10
_POINT = re.compile(r"^(?P<name>.+):(?P<x>[-+0-9.eE]+),(?P<y>[-+0-9.eE]+)$")


@dataclass
class ScaleEstimate:
    scale: Optional[float]
    """Metres per SfM unit, None when unknown."""
    source: str
    details: Dict[str, object] = field(default_factory=dict)

    def lines(self) -> List[str]:
        if self.scale is None:
            return ["scale: UNKNOWN. Sizes are in arbitrary SfM units, not metres: voxel sizes, the TSDF and every "
                    "metric (5 cm F1) will be wrong. Pass --scale-from metric-depth --metric-depth DIR, "
                    "--scale-from \"IMG1:x,y IMG2:x,y METRES\" or --scale FACTOR"]
        text = f"scale: {self.scale:.6g} m per SfM unit ({self.source})"
        if "relative_spread" in self.details:
            d = self.details
            text += (f"; per-image ratios over {d['images_used']} images: 10-90 % range "
                     f"{d['p10']:.4g}-{d['p90']:.4g} (+-{100 * d['relative_spread']:.1f} %)")
        return [text]


@dataclass(frozen=True)
class ImagePoint:
    name: str
    xy: Tuple[float, float]


def parse_points(spec: str) -> Tuple[ImagePoint, ImagePoint, float]:
    """"IMG1:x,y IMG2:x,y METRES" -> (point 1, point 2, distance in metres); a clear error otherwise."""
    parts = spec.split()
    usage = '--scale-from expects "metric-depth" or "IMG1:x,y IMG2:x,y METRES" (e.g. "a.jpg:120,88 b.jpg:300,95 0.9")'
    if len(parts) != 3:
        raise ValueError(f"{usage}; got {spec!r}")
    points = []
    for part in parts[:2]:
        match = _POINT.match(part)
        if match is None:
            raise ValueError(f"{usage}; {part!r} is not IMG:x,y")
        points.append(ImagePoint(match["name"], (float(match["x"]), float(match["y"]))))
    try:
        metres = float(parts[2])
    except ValueError:
        raise ValueError(f"{usage}; {parts[2]!r} is not a distance in metres") from None
    if not metres > 0:
        raise ValueError(f"{usage}; the distance must be positive, got {metres}")
    return points[0], points[1], metres


def _registered(rec: pycolmap.Reconstruction) -> Dict[str, pycolmap.Image]:
    return {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}


def _observations(rec: pycolmap.Reconstruction, image: pycolmap.Image) -> Tuple[np.ndarray, np.ndarray]:
    """Triangulated keypoints of `image`: pixel xy [M, 2] (COLMAP: pixel centres at +0.5) and SfM z-depth [M]."""
    xy, xyz = [], []
    for point in image.points2D:
        if point.has_point3D():
            xy.append(point.xy)
            xyz.append(rec.points3D[point.point3D_id].xyz)
    if not xy:
        return np.zeros((0, 2)), np.zeros(0)
    cam = image.cam_from_world().matrix()
    depth = np.asarray(xyz) @ cam[:3, :3].T + cam[:3, 3]
    return np.asarray(xy, dtype=np.float64), depth[:, 2]


def find_depth_map(folder: Path, name: str) -> Optional[Path]:
    for ext in MAP_EXTENSIONS[DEPTH_DIR]:
        path = folder / f"{Path(name).stem}{ext}"
        if path.is_file():
            return path
    return None


def scale_from_metric_depth(rec: pycolmap.Reconstruction, folder: Path,
                            original_hw: Dict[str, Tuple[int, int]]) -> ScaleEstimate:
    """See the module docstring. folder/<stem>.npy|npz: metric z-depth [H, W] of each input image at its
    original size (0 or non-finite = unknown); images without a map are skipped."""
    per_image: Dict[str, float] = {}
    missing = []
    for name, image in sorted(_registered(rec).items()):
        path = find_depth_map(folder, name)
        if path is None:
            missing.append(name)
            continue
        depth, valid = read_depth_prior(path, original_hw[name])
        camera = rec.cameras[image.camera_id]
        xy, z_sfm = _observations(rec, image)
        sx, sy = depth.shape[1] / camera.width, depth.shape[0] / camera.height
        col = np.clip((xy[:, 0] * sx).astype(int), 0, depth.shape[1] - 1)
        row = np.clip((xy[:, 1] * sy).astype(int), 0, depth.shape[0] - 1)
        ok = valid[row, col] & (z_sfm > 0)
        if ok.sum() >= MIN_RATIOS_PER_IMAGE:
            per_image[name] = float(np.median(depth[row[ok], col[ok]] / z_sfm[ok]))
    if not per_image:
        raise SceneDataError(folder, f"no usable metric depth: need a map <stem>.npy|npz per input image with at least "
                             f"{MIN_RATIOS_PER_IMAGE} valid pixels under SfM keypoints (maps missing for "
                             f"{len(missing)} of {rec.num_reg_images()} registered images)")
    values = np.array(list(per_image.values()))
    scale = float(np.median(values))
    p10, p90 = np.percentile(values, [10, 90])
    return ScaleEstimate(scale, f"metric depth in {folder}", {
        "images_used": len(per_image), "images_without_map": len(missing), "p10": float(p10), "p90": float(p90),
        "relative_spread": float((p90 - p10) / 2 / scale), "per_image": per_image})


def lift_point(rec: pycolmap.Reconstruction, point: ImagePoint, radius_px: float = 20.0) -> Tuple[np.ndarray, int]:
    """3D position [3] (SfM frame) of an image point (pixels of the SfM image), and the keypoints used."""
    images = _registered(rec)
    if point.name not in images:
        known = ", ".join(sorted(images)[:5])
        raise SceneDataError(f"--scale-from: image {point.name!r} is not registered in the SfM model (registered: {known}, ...)")
    image = images[point.name]
    camera = rec.cameras[image.camera_id]
    xy = np.array(point.xy, dtype=np.float64)
    if not (0 <= xy[0] <= camera.width and 0 <= xy[1] <= camera.height):
        raise SceneDataError(f"--scale-from: point {point.xy} lies outside {point.name} ({camera.width}x{camera.height} "
                             "pixels, the size in OUT/_work/images)")
    key_xy, key_z = _observations(rec, image)
    near = np.linalg.norm(key_xy - xy, axis=1) <= radius_px if len(key_xy) else np.zeros(0, bool)
    if not near.any():
        raise SceneDataError(f"--scale-from: no triangulated keypoint within {radius_px:g} px of {point.xy} in "
                             f"{point.name}; pick a textured spot (a corner, a print) that SfM could match")
    z = float(np.median(key_z[near]))
    ray = np.append(camera.cam_from_img(xy), 1.0)  # normalised camera coordinates, distortion removed
    world_from_cam = np.linalg.inv(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
    return world_from_cam[:3, :3] @ (ray * z) + world_from_cam[:3, 3], int(near.sum())


def scale_from_points(rec: pycolmap.Reconstruction, spec: str) -> ScaleEstimate:
    a, b, metres = parse_points(spec)
    pa, na = lift_point(rec, a)
    pb, nb = lift_point(rec, b)
    distance = float(np.linalg.norm(pa - pb))
    if distance <= 0:
        raise SceneDataError(f"--scale-from: both points land on the same 3D point; pick two points {metres} m apart")
    return ScaleEstimate(metres / distance, f"{metres} m between two image points", {
        "sfm_distance": distance, "metres": metres, "keypoints_used": [na, nb]})
