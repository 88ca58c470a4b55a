"""Export settings that follow the scene instead of indoor constants.

From the rendered training views (metric DepthFrames) and the scene's SfM points:
- the scene box: SfM points and aligned depth-prior points (0.5-99.5th percentile per axis) and camera
  centres, grown by max(0.5, 5 % of its largest side) per side. The priors are needed: a bare ceiling may get
  two SfM points, and a box of those alone ends under the ceiling;
- background exclusion: pixels whose rendered point falls outside that box are not fused (far floaters);
- sky exclusion (urban scenes): pixels whose rendered point is farther than one support cell (largest box
  side / 64) from every SfM point and aligned depth-prior point are not fused. The
  model paints the sky with surfels 10-20 m away, inside the box; neither SfM nor the priors put surface there;
- crop box: the rendered depth points (0.5-99.5th percentile per axis), grown by max(0.5, 10 % of its
  largest side) per side. The percentiles trim the far ends of the outermost buildings of a city block,
  which few pixels see (a fixed 0.5 m margin cuts their facades); the margin gives
  them back at any scale while floaters far outside still stay out;
- depth truncation: the 99.9th percentile of the remaining rendered depth, plus 10 %;
- voxel size: the largest side of the scene box / 1024, never below 1 cm: a room stays at 1 cm, a city block
  gets a few cm, so the mesh stays a few million faces at any image resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional, Sequence

import numpy as np
from jaxtyping import Float
from scipy.spatial import cKDTree

from atlasgs_ns.fusion.frames import DepthFrame

MIN_VOXEL_M = 0.01
CELLS_ACROSS = 1024
DEPTH_PERCENTILE = 99.9
DEPTH_MARGIN = 1.1
BOX_PERCENTILE = 0.5
BOX_MARGIN_FRACTION = 0.05
MIN_BOX_MARGIN = 0.5
CROP_MARGIN_FRACTION = 0.10
SUPPORT_CELLS_ACROSS = 64
SUPPORT_RADIUS_CELLS = 1.0


@dataclass(frozen=True)
class SceneBox:
    lo: Float[np.ndarray, "3"]
    hi: Float[np.ndarray, "3"]

    @property
    def largest_side(self) -> float:
        return float(np.max(self.hi - self.lo))

    def contains(self, points: Float[np.ndarray, "N 3"]) -> np.ndarray:
        """bool [N]."""
        return np.all((points >= self.lo) & (points <= self.hi), axis=1)


def sfm_scene_box(points: Float[np.ndarray, "N 3"], camera_centres: Float[np.ndarray, "M 3"],
                  margin: Optional[float] = None) -> SceneBox:
    """Box of the input points (SfM, and aligned depth-prior points where there are any;
    BOX_PERCENTILE..100-BOX_PERCENTILE per axis) and the camera centres, grown by
    `margin` per side (default max(MIN_BOX_MARGIN, BOX_MARGIN_FRACTION x its largest side))."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centres = np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        raise ValueError("the scene box needs at least one finite SfM point")
    lo = np.percentile(points, BOX_PERCENTILE, axis=0)
    hi = np.percentile(points, 100.0 - BOX_PERCENTILE, axis=0)
    if len(centres):
        lo, hi = np.minimum(lo, centres.min(0)), np.maximum(hi, centres.max(0))
    if margin is None:
        margin = max(MIN_BOX_MARGIN, BOX_MARGIN_FRACTION * float(np.max(hi - lo)))
    return SceneBox(lo - margin, hi + margin)


def input_scene_box(sfm_points: Float[np.ndarray, "N 3"], prior_points: Optional[Float[np.ndarray, "P 3"]],
                    camera_centres: Float[np.ndarray, "M 3"]) -> SceneBox:
    """sfm_scene_box of the SfM points together with the aligned depth-prior points (None: SfM alone): the
    priors reach the textureless surfaces SfM hardly triangulates (a bare ceiling with 2 SfM points)."""
    points = np.asarray(sfm_points, dtype=np.float64).reshape(-1, 3)
    if prior_points is not None and len(prior_points):
        points = np.concatenate([points, np.asarray(prior_points, dtype=np.float64).reshape(-1, 3)])
    return sfm_scene_box(points, camera_centres)


def default_crop_margin(box_side: float) -> float:
    """max(MIN_BOX_MARGIN, CROP_MARGIN_FRACTION x box_side): the crop box's growth per side, for a box of the
    rendered depth whose largest side is `box_side`."""
    if not box_side >= 0:
        raise ValueError(f"the scene box side must be non-negative, got {box_side}")
    return float(max(MIN_BOX_MARGIN, CROP_MARGIN_FRACTION * box_side))


def exclude_points(frame: DepthFrame, reject: Callable[[np.ndarray], np.ndarray]) -> tuple[DepthFrame, int]:
    """The frame with depth 0 where `reject` (world points [N, 3] -> bool [N]) holds for the rendered point,
    and how many pixels that removed."""
    depth = frame.clean_depth(np.inf)
    rows, cols = np.nonzero(depth > 0)
    bad = np.asarray(reject(frame.pixel_points(rows, cols, depth[rows, cols])), dtype=bool)
    depth[rows[bad], cols[bad]] = 0.0
    return replace(frame, depth=depth), int(bad.sum())


def exclude_outside_box(frame: DepthFrame, box: SceneBox) -> tuple[DepthFrame, int]:
    """Pixels whose rendered point lies outside `box` removed (see exclude_points)."""
    return exclude_points(frame, lambda points: ~box.contains(points))


def support_radius(box: SceneBox) -> float:
    """SUPPORT_RADIUS_CELLS x the support cell (largest box side / SUPPORT_CELLS_ACROSS)."""
    return SUPPORT_RADIUS_CELLS * box.largest_side / SUPPORT_CELLS_ACROSS


def exclude_unsupported(frame: DepthFrame, support: cKDTree, radius: float) -> tuple[DepthFrame, int]:
    """Pixels whose rendered point is farther than `radius` from every support point (SfM points and the
    aligned depth priors: what the inputs say is surface) removed. The sky has no SfM points and no prior
    depth, so the surfels the model paints it with, floating 10-20 m away, are dropped."""
    if not radius > 0:
        raise ValueError(f"the support radius must be positive, got {radius}")
    return exclude_points(frame, lambda points: support.query(points, distance_upper_bound=radius)[0] > radius)


def valid_depths(frames: Sequence[DepthFrame]) -> np.ndarray:
    """float [N]: every valid (finite, positive) depth of the frames."""
    values = [d[d > 0] for d in (f.clean_depth(np.inf) for f in frames)]
    return np.concatenate(values) if values else np.zeros(0, dtype=np.float32)


def default_depth_trunc(frames: Sequence[DepthFrame]) -> float:
    """DEPTH_MARGIN x the DEPTH_PERCENTILE-th percentile of the frames' valid depth."""
    depths = valid_depths(frames)
    if len(depths) == 0:
        raise ValueError("no rendered pixel has a valid depth: nothing to fuse (is the run trained?)")
    return float(DEPTH_MARGIN * np.percentile(depths, DEPTH_PERCENTILE))


def default_voxel_size(box_side: float) -> float:
    """max(MIN_VOXEL_M, box_side / CELLS_ACROSS)."""
    if not box_side > 0:
        raise ValueError(f"the scene box side must be positive, got {box_side}")
    return float(max(MIN_VOXEL_M, box_side / CELLS_ACROSS))
