"""Initialisation of the plane indicators from labelled points (semantically lifted SfM points or
semantic Gaussians), and the re-initialisation check.

Floor: RANSAC plane of the floor points (`fit_plane_ransac`), n_g = its normal with the sign that
points from the floor towards the cameras, d_f from the least-squares refit of the inliers.
Ceiling: d_c = mean of n_g.p over the ceiling points (paper), restricted to the ceiling points that
agree with the dominant ceiling height within the RANSAC threshold: the plain mean is pulled by any
wall point mislabelled as ceiling, the consensus mean is not. If the floor has too few points but the
ceiling has enough, gravity comes from a RANSAC fit of the ceiling instead (the floor term stays off).

All lengths in `PlaneInitConfig` are metres; `scale` (nerfstudio's dataparser_scale, units per
metre) converts them to the frame of the points.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Callable, Dict, Optional, Sequence, Union

import numpy as np
import torch

from atlasgs_ns.data.contract import IGNORE_LABEL, NUM_CLASSES
from atlasgs_ns.data.tracks import labels_at_keypoints, majority_labels

from .frames import PlaneEstimate, planes_to_original
from .planes import PlaneIndicators
from .ransac import fit_plane_ransac

WALL, FLOOR, CEILING = 1, 2, 3


class PlaneInitWarning(UserWarning):
    """A plane could not be estimated (too few points, inconsistent planes); its terms stay off."""


@dataclass
class PlaneInitConfig:
    ransac_threshold_m: float = 0.02
    ransac_iterations: int = 1000
    ransac_backend: str = "auto"
    seed: int = 0
    min_floor_points: int = 30
    min_ceiling_points: int = 15
    min_inlier_fraction: float = 0.2
    """A plane fit whose inliers are fewer than this fraction of its class's points is rejected."""
    min_gaussian_probability: float = 0.5
    """Semantic Gaussians count as a class when its probability is at least this (and it is the argmax)."""
    max_points_per_class: int = 100_000
    """Random subsample above this (Gaussians can number millions; RANSAC cost is linear in points)."""
    reinit_angle_deg: float = 30.0
    reinit_offset_m: float = 0.1
    """Re-initialise from the semantic Gaussians when gravity differs by more than reinit_angle_deg or an
    offset by more than reinit_offset_m (the authors' values: 30 degrees and 0.1)."""


def _as_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _warn(est: PlaneEstimate, message: str) -> None:
    est.warnings.append(message)
    warnings.warn(message, PlaneInitWarning, stacklevel=3)


def _subsample(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[rng.choice(len(points), limit, replace=False)]


def consensus_height(heights: np.ndarray, threshold: float) -> tuple[float, int]:
    """Mean of the largest cluster of heights [M] within +-threshold of its mean (a 1D RANSAC over all
    windows of width 2*threshold). Returns (height, inlier count)."""
    h = np.sort(np.asarray(heights, dtype=np.float64))
    ends = np.searchsorted(h, h + 2 * threshold, side="right")
    start = int(np.argmax(ends - np.arange(len(h))))
    centre = h[start:ends[start]].mean()
    for _ in range(2):
        inliers = np.abs(h - centre) <= threshold
        centre = h[inliers].mean()
    return float(centre), int((np.abs(h - centre) <= threshold).sum())


def _reference_points(camera_centres, points: np.ndarray) -> np.ndarray:
    if camera_centres is not None and len(camera_centres) > 0:
        return np.asarray(_as_numpy(camera_centres), dtype=np.float64).reshape(-1, 3)
    return points


def estimate_planes(
    xyz,
    labels,
    camera_centres=None,
    *,
    has_ceiling: bool = True,
    scale: float = 1.0,
    config: Optional[PlaneInitConfig] = None,
    source: str = "sfm",
) -> PlaneEstimate:
    """Plane indicators from points xyz [P, 3] with class labels [P] (0 other, 1 wall, 2 floor,
    3 ceiling, negative = none), in the frame of xyz. camera_centres [C, 3] fix the sign of gravity
    (without them the median of all points is taken to lie above the floor). `scale` = units of xyz
    per metre. Parts that cannot be estimated are None, with a PlaneInitWarning."""
    cfg = config or PlaneInitConfig()
    xyz = np.asarray(_as_numpy(xyz), dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(_as_numpy(labels)).reshape(-1)
    if len(labels) != len(xyz):
        raise ValueError(f"estimate_planes: {len(xyz)} points but {len(labels)} labels")
    finite = np.isfinite(xyz).all(1)
    rng = np.random.default_rng(cfg.seed)
    threshold = cfg.ransac_threshold_m * scale
    floor_pts = _subsample(xyz[finite & (labels == FLOOR)], cfg.max_points_per_class, rng)
    ceil_pts = _subsample(xyz[finite & (labels == CEILING)], cfg.max_points_per_class, rng) if has_ceiling \
        else np.zeros((0, 3))
    est = PlaneEstimate(gravity=None, floor_offset=None, ceiling_offset=None, source=source,
                        counts={"floor_points": len(floor_pts), "ceiling_points": len(ceil_pts),
                                "wall_points": int((labels == WALL).sum())})
    reference = _reference_points(camera_centres, xyz[finite])

    def fit(points: np.ndarray, name: str):
        result = fit_plane_ransac(points, threshold, cfg.ransac_iterations, cfg.seed, cfg.ransac_backend)
        est.counts[f"{name}_inliers"] = result.num_inliers
        if result.num_inliers < max(3, cfg.min_inlier_fraction * len(points)):
            _warn(est, f"{source}: the {name} RANSAC fit has only {result.num_inliers} of {len(points)} points "
                  f"within {cfg.ransac_threshold_m} m; {name} plane rejected")
            return None
        return result

    floor_fit = None
    if len(floor_pts) >= cfg.min_floor_points:
        floor_fit = fit(floor_pts, "floor")
    else:
        _warn(est, f"{source}: only {len(floor_pts)} floor points (need {cfg.min_floor_points}); the floor "
              f"terms stay off until a valid estimate exists")
    if floor_fit is not None:
        n, d = floor_fit.normal, floor_fit.offset
        if np.median(reference @ n + d) < 0:  # cameras must be above the floor
            n, d = -n, -d
        est.gravity, est.floor_offset = n, d
    elif has_ceiling and len(ceil_pts) >= cfg.min_ceiling_points:
        ceiling_fit = fit(ceil_pts, "ceiling")
        if ceiling_fit is not None:
            n, d = ceiling_fit.normal, ceiling_fit.offset
            if np.median(reference @ n + d) > 0:  # cameras must be below the ceiling
                n = -n
            est.gravity = n
            est.warnings.append(f"{source}: gravity taken from the ceiling plane (no valid floor)")
    if est.gravity is None:
        _warn(est, f"{source}: no floor or ceiling plane could be fitted; gravity unknown, all structure terms "
              f"stay off")
        return est

    if not has_ceiling:
        return est
    if len(ceil_pts) < cfg.min_ceiling_points:
        _warn(est, f"{source}: only {len(ceil_pts)} ceiling points (need {cfg.min_ceiling_points}); the ceiling "
              f"term stays off until a valid estimate exists")
        return est
    height, count = consensus_height(ceil_pts @ est.gravity, threshold)
    est.counts["ceiling_inliers"] = count
    if count < max(3, cfg.min_inlier_fraction * len(ceil_pts)):
        _warn(est, f"{source}: only {count} of {len(ceil_pts)} ceiling points agree on one height; ceiling rejected")
    elif est.floor_offset is not None and height <= -est.floor_offset:
        _warn(est, f"{source}: the ceiling ({height:.3f}) is not above the floor ({-est.floor_offset:.3f}) "
              f"along gravity; ceiling rejected")
    else:
        est.ceiling_offset = height
    return est


def fill_missing_planes(est: PlaneEstimate, xyz, labels, camera_centres=None, *, has_ceiling: bool = True,
                        scale: float = 1.0, config: Optional[PlaneInitConfig] = None,
                        source: str = "depth priors") -> PlaneEstimate:
    """`est` with the parts it lacks estimated from other labelled points xyz [P, 3] / labels [P] (same frame):
    all of it when it has no gravity, else the floor or ceiling height along its gravity, by the same consensus
    and checks as `estimate_planes`. Why: SfM leaves bare ceilings without points, and a plane that is missing at
    the start has no term to flatten its surfels, so the semantic Gaussians rarely agree on it later either."""
    cfg = config or PlaneInitConfig()
    missing_ceiling = has_ceiling and est.ceiling_offset is None
    if est.gravity is not None and est.floor_offset is not None and not missing_ceiling:
        return est
    other = estimate_planes(xyz, labels, camera_centres, has_ceiling=has_ceiling, scale=scale, config=cfg,
                            source=source) if est.gravity is None else None
    merged = replace(est, warnings=list(est.warnings), counts=dict(est.counts))
    if other is not None:
        merged.gravity, merged.floor_offset = other.gravity, other.floor_offset
        merged.ceiling_offset = other.ceiling_offset if has_ceiling else None
        merged.warnings += other.warnings
        merged.counts.update({f"{source}_{k}": v for k, v in other.counts.items()})
        return merged
    xyz = np.asarray(_as_numpy(xyz), dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(_as_numpy(labels)).reshape(-1)
    heights = xyz @ merged.gravity
    threshold = cfg.ransac_threshold_m * scale
    for name, cls, minimum in (("floor", FLOOR, cfg.min_floor_points), ("ceiling", CEILING, cfg.min_ceiling_points)):
        if name == "floor" and merged.floor_offset is not None or name == "ceiling" and not missing_ceiling:
            continue
        h = heights[(labels == cls) & np.isfinite(heights)]
        merged.counts[f"{source}_{name}_points"] = int(len(h))
        if len(h) < minimum:
            continue
        height, count = consensus_height(h, threshold)
        merged.counts[f"{source}_{name}_inliers"] = count
        if count < max(3, cfg.min_inlier_fraction * len(h)):
            _warn(merged, f"{source}: only {count} of {len(h)} {name} points agree on one height; {name} rejected")
        elif name == "floor":
            merged.floor_offset = -height
            merged.warnings.append(f"floor height from the {source} ({count} of {len(h)} points)")
        elif merged.floor_offset is not None and height <= -merged.floor_offset:
            _warn(merged, f"{source}: the ceiling ({height:.3f}) is not above the floor ({-merged.floor_offset:.3f}) "
                  f"along gravity; ceiling rejected")
        else:
            merged.ceiling_offset = height
            merged.warnings.append(f"ceiling height from the {source} ({count} of {len(h)} points)")
    return merged


# ------------------------------------------------------------------------------- SfM semantic lifting
LabelMaps = Union[Sequence[np.ndarray], Callable[[int], Optional[np.ndarray]]]


def vote_labels_from_observations(
    num_points: int,
    point_index,
    image_index,
    xy,
    label_maps: LabelMaps,
    *,
    num_classes: int = NUM_CLASSES,
    ignore_label: int = IGNORE_LABEL,
) -> np.ndarray:
    """Majority label per SfM point from track observations (as in the dataparser's SfMPoints.observations:
    point_index [M], image_index [M], xy [M, 2] at the maps' resolution) and label maps [H, W] per image index
    (a list or a function index -> map or None). Returns int64 [num_points], -1 where a point got no vote."""
    point_index = np.asarray(_as_numpy(point_index), dtype=np.int64).reshape(-1)
    image_index = np.asarray(_as_numpy(image_index), dtype=np.int64).reshape(-1)
    xy = np.asarray(_as_numpy(xy), dtype=np.float64).reshape(-1, 2)
    if not (len(point_index) == len(image_index) == len(xy)):
        raise ValueError("vote_labels_from_observations: point_index, image_index and xy differ in length")
    if len(point_index) and (point_index.min() < 0 or point_index.max() >= num_points):
        raise ValueError(f"vote_labels_from_observations: point_index outside 0..{num_points - 1}")
    get = label_maps if callable(label_maps) else (lambda i: label_maps[i] if i < len(label_maps) else None)
    votes = np.zeros((num_points, num_classes), dtype=np.int64)
    for image in np.unique(image_index):
        label_map = get(int(image))
        if label_map is None:
            continue
        label_map = np.asarray(_as_numpy(label_map))
        if label_map.ndim != 2:
            raise ValueError(f"label map of image {image} must be [H, W], got shape {label_map.shape}")
        sel = image_index == image
        labels = labels_at_keypoints(label_map, xy[sel], ignore_label)
        bad = (labels != ignore_label) & ((labels < 0) | (labels >= num_classes))
        if bad.any():
            raise ValueError(f"label map of image {image} holds values {np.unique(labels[bad])[:8].tolist()} "
                             f"outside 0-{num_classes - 1} and {ignore_label}")
        ok = labels != ignore_label
        np.add.at(votes, (point_index[sel][ok], labels[ok]), 1)
    return majority_labels(votes)


# ------------------------------------------------------------------------------- semantic Gaussians
def labels_from_probabilities(probs, min_probability: float = 0.5) -> np.ndarray:
    """probs [N, 4] -> int64 [N] argmax class, -1 where the winning probability is below min_probability."""
    p = np.asarray(_as_numpy(probs), dtype=np.float64)
    labels = p.argmax(1).astype(np.int64)
    labels[p.max(1) < min_probability] = -1
    return labels


def estimate_planes_from_gaussians(means, probs, camera_centres=None, *, has_ceiling: bool = True,
                                   scale: float = 1.0, config: Optional[PlaneInitConfig] = None) -> PlaneEstimate:
    """Plane indicators from semantic Gaussians: means [N, 3], probs [N, 4] (normalised frame)."""
    cfg = config or PlaneInitConfig()
    labels = labels_from_probabilities(probs, cfg.min_gaussian_probability)
    return estimate_planes(means, labels, camera_centres, has_ceiling=has_ceiling, scale=scale, config=cfg,
                           source="gaussians")


def plane_discrepancy(a: PlaneEstimate, b: PlaneEstimate) -> Dict[str, Optional[float]]:
    """Angle between the gravity vectors (degrees) and absolute offset differences (frame units); None
    where either side lacks that part."""
    out: Dict[str, Optional[float]] = {"angle_deg": None, "floor_offset": None, "ceiling_offset": None}
    if a.gravity is None or b.gravity is None:
        return out
    out["angle_deg"] = math.degrees(math.acos(float(np.clip(np.dot(a.gravity, b.gravity), -1.0, 1.0))))
    for key in ("floor_offset", "ceiling_offset"):
        va, vb = getattr(a, key), getattr(b, key)
        if va is not None and vb is not None:
            out[key] = abs(va - vb)
    return out


def maybe_reinitialise(
    indicators: PlaneIndicators,
    means,
    probs,
    camera_centres=None,
    *,
    scale: float = 1.0,
    config: Optional[PlaneInitConfig] = None,
) -> Dict[str, object]:
    """Compare the current indicators with an estimate from the semantic Gaussians and load that estimate
    when gravity disagrees by more than reinit_angle_deg, an offset by more than reinit_offset_m, or when
    it supplies a plane the indicators lack. Returns a report: {"reinitialised", "reasons", "discrepancy",
    "estimate"}."""
    cfg = config or PlaneInitConfig()
    candidate = estimate_planes_from_gaussians(means, probs, camera_centres, has_ceiling=indicators.has_ceiling,
                                               scale=scale, config=cfg)
    current = indicators.to_estimate()
    diff = plane_discrepancy(current, candidate)
    reasons = []
    if candidate.valid_gravity and not current.valid_gravity:
        reasons.append("indicators had no gravity")
    if diff["angle_deg"] is not None and diff["angle_deg"] > cfg.reinit_angle_deg:
        reasons.append(f"gravity differs by {diff['angle_deg']:.1f} deg")
    offset_limit = cfg.reinit_offset_m * scale
    for key, valid_now, valid_new in (("floor_offset", current.valid_floor, candidate.valid_floor),
                                      ("ceiling_offset", current.valid_ceiling, candidate.valid_ceiling)):
        if valid_new and not valid_now:
            reasons.append(f"indicators had no {key}")
        elif diff[key] is not None and diff[key] > offset_limit:
            reasons.append(f"{key} differs by {diff[key] / scale:.3f} m")
    if reasons and candidate.valid_gravity:
        # Parts the candidate could not estimate keep their current values while gravity stays close.
        close = diff["angle_deg"] is not None and diff["angle_deg"] <= cfg.reinit_angle_deg
        merged = replace(candidate, warnings=list(candidate.warnings))
        if close and merged.floor_offset is None:
            merged.floor_offset = current.floor_offset
        if close and merged.ceiling_offset is None:
            merged.ceiling_offset = current.ceiling_offset
        indicators.load_estimate(merged)
        return {"reinitialised": True, "reasons": reasons, "discrepancy": diff, "estimate": merged}
    return {"reinitialised": False, "reasons": reasons, "discrepancy": diff, "estimate": candidate}


def init_from_sfm(
    indicators: PlaneIndicators,
    xyz,
    labels,
    camera_centres=None,
    *,
    scale: float = 1.0,
    transform=None,
    config: Optional[PlaneInitConfig] = None,
) -> Dict[str, object]:
    """Estimate the planes from labelled SfM points (normalised frame) and load them into `indicators`.
    Returns {"estimate": normalised-frame PlaneEstimate, "original": the same in metres in the original
    frame (when `transform` [3, 4] is given, else None)}."""
    est = estimate_planes(xyz, labels, camera_centres, has_ceiling=indicators.has_ceiling, scale=scale,
                          config=config, source="sfm")
    indicators.load_estimate(est)
    original = planes_to_original(est, transform, scale) if transform is not None else None
    return {"estimate": est, "original": original}
