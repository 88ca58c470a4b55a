"""Semantic labels for SfM points: the majority label of each point's track observations.

Each observation votes with the label of the pixel under its keypoint. Keypoints follow COLMAP's
convention (the top-left pixel's centre is at (0.5, 0.5)), so the pixel holding keypoint (x, y) is
(row floor(y), col floor(x)); rounding would shift every vote by half a pixel. Pixels labelled
IGNORE_LABEL and keypoints outside the label map cast no vote. Ties go to the lowest class index
(`votes` is returned so callers can require a margin). Points without any vote get label -1.

The core (`vote_point_labels_from_views`) works on plain arrays, so it serves a whole COLMAP model
(`vote_point_labels`) and any subset of its views.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterable, Mapping, Optional, Tuple, Union

import numpy as np

from atlasgs_ns.data.contract import CLASS_NAMES, IGNORE_LABEL, NUM_CLASSES, ColmapModel, SceneDataError

LabelSource = Union[Mapping[str, np.ndarray], Callable[[str], Optional[np.ndarray]]]
"""Per-image label maps uint8 [H, W] keyed by image stem, or a function stem -> map (None: no labels)."""

View = Tuple[str, np.ndarray, np.ndarray]
"""(image stem, keypoints xy float [M, 2], 3D point id per keypoint int [M], negative or unknown = none)."""


@dataclass
class PointLabels:
    point_ids: np.ndarray
    """int64 [P] SfM point ids, ascending."""
    xyz: np.ndarray
    """float64 [P, 3] positions in the model's frame."""
    labels: np.ndarray
    """int64 [P] majority class, -1 when the point got no valid vote."""
    votes: np.ndarray
    """int64 [P, C] number of observations voting for each class."""

    @property
    def num_votes(self) -> np.ndarray:
        """int64 [P] valid votes per point."""
        return self.votes.sum(1)

    def class_counts(self) -> Dict[str, int]:
        """Points per class name, plus 'unlabelled' for label -1."""
        counts = {name: int((self.labels == c).sum()) for c, name in enumerate(CLASS_NAMES[: self.votes.shape[1]])}
        counts["unlabelled"] = int((self.labels < 0).sum())
        return counts


def _get_labels(source: LabelSource, stem: str) -> Optional[np.ndarray]:
    if callable(source):
        return source(stem)
    return source.get(stem)


def labels_at_keypoints(label_map: np.ndarray, xy: np.ndarray, ignore_label: int = IGNORE_LABEL) -> np.ndarray:
    """Label map [H, W], keypoints [N, 2] (COLMAP pixel convention) -> int64 [N] labels, ignore_label
    for keypoints outside the map or non-finite."""
    height, width = label_map.shape[:2]
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.full(len(xy), ignore_label, dtype=np.int64)
    finite = np.isfinite(xy).all(1)
    cols = np.floor(np.where(finite, xy[:, 0], -1.0)).astype(np.int64)
    rows = np.floor(np.where(finite, xy[:, 1], -1.0)).astype(np.int64)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    out[inside] = label_map[rows[inside], cols[inside]]
    return out


def majority_labels(votes: np.ndarray) -> np.ndarray:
    """Votes [P, C] -> int64 [P] argmax (ties: lowest class), -1 where a point has no vote."""
    labels = votes.argmax(1).astype(np.int64)
    labels[votes.sum(1) == 0] = -1
    return labels


def vote_point_labels_from_views(
    point_ids: np.ndarray,
    xyz: np.ndarray,
    views: Iterable[View],
    label_maps: LabelSource,
    *,
    num_classes: int = NUM_CLASSES,
    ignore_label: int = IGNORE_LABEL,
) -> PointLabels:
    """Majority vote over all observations listed in `views` (see `View`) for the points `point_ids` [P]."""
    point_ids = np.asarray(point_ids, dtype=np.int64).reshape(-1)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(point_ids) != len(xyz):
        raise ValueError(f"point_ids has {len(point_ids)} entries but xyz {len(xyz)}")
    order = np.argsort(point_ids, kind="stable")
    point_ids, xyz = point_ids[order], xyz[order]
    num_points = len(point_ids)

    voter_index, voter_label = [], []
    for stem, keypoints_xy, keypoint_pids in views:
        label_map = _get_labels(label_maps, stem)
        if label_map is None or num_points == 0:
            continue
        label_map = np.asarray(label_map)
        if label_map.ndim != 2:
            raise SceneDataError(stem, f"label map must be [H, W], got shape {label_map.shape}")
        pids = np.asarray(keypoint_pids).astype(np.int64, copy=False).reshape(-1)
        index = np.clip(np.searchsorted(point_ids, pids), 0, num_points - 1)
        known = point_ids[index] == pids
        labels = labels_at_keypoints(label_map, np.asarray(keypoints_xy).reshape(-1, 2)[known], ignore_label)
        bad = (labels != ignore_label) & ((labels < 0) | (labels >= num_classes))
        if bad.any():
            raise SceneDataError(stem, f"label map holds values {np.unique(labels[bad])[:8].tolist()} outside "
                                 f"0-{num_classes - 1} and {ignore_label}")
        votes_here = labels != ignore_label
        voter_index.append(index[known][votes_here])
        voter_label.append(labels[votes_here])

    if voter_index:
        flat = np.concatenate(voter_index) * num_classes + np.concatenate(voter_label)
        votes = np.bincount(flat, minlength=num_points * num_classes).reshape(num_points, num_classes)
    else:
        votes = np.zeros((num_points, num_classes), dtype=np.int64)
    votes = votes.astype(np.int64)
    return PointLabels(point_ids=point_ids, xyz=xyz, labels=majority_labels(votes), votes=votes)


def model_views(model: ColmapModel) -> Iterable[View]:
    """(stem, keypoints xy [M, 2], point3D ids [M]) of each image of a COLMAP model, in image-id order."""
    for view in model.views:
        yield Path(view.name).stem, view.keypoints_xy, view.keypoint_point_ids


def vote_point_labels(
    model: ColmapModel,
    label_maps: LabelSource,
    *,
    num_classes: int = NUM_CLASSES,
    ignore_label: int = IGNORE_LABEL,
) -> PointLabels:
    """Majority label of every 3D point of a COLMAP model over its track observations.

    `label_maps` is keyed by image stem (the image name without folder and extension); each map must
    have its camera's size (H = view.height, W = view.width).
    """
    sizes = {Path(view.name).stem: (view.height, view.width) for view in model.views}

    def checked(stem: str) -> Optional[np.ndarray]:
        label_map = _get_labels(label_maps, stem)
        if label_map is not None and tuple(np.shape(label_map)[:2]) != sizes[stem]:
            raise SceneDataError(stem, f"label map has shape {np.shape(label_map)}, its camera is "
                                 f"{sizes[stem][0]}x{sizes[stem][1]} (HxW)")
        return label_map

    return vote_point_labels_from_views(model.point_ids, model.points_xyz, model_views(model), checked,
                                        num_classes=num_classes, ignore_label=ignore_label)
