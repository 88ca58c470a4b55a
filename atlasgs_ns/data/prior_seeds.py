"""Seed points back-projected from the monocular depth priors (beyond the paper).

SfM leaves textureless walls and ceilings almost empty (the synthetic scenes have ~0.3 points/m^2 there,
as real captures do), and an anchor grid built only from SfM points then has nothing to grow from on
them. Each image's affine-invariant prior is aligned to the metric z-depth of the SfM points that image
observes (prior_alignment.fit_conditioned: robust, and a shift only where the points' depth spread determines
it), images without enough SfM points are aligned to the seeds of the others, all alignments are then refined
together (prior_alignment.refine_jointly: overlapping views agree on one surface), and a sparse grid of pixels
is back-projected. Everything happens in the original (metric, OpenCV-camera) frame of the COLMAP model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract.sparse_model import ColmapModel, ColmapView
from atlasgs_ns.data.prior_alignment import JointView, fit_conditioned, refine_jointly, sample_bilinear
from atlasgs_ns.data.resize import resize_image


@dataclass
class PriorAlignment:
    scale: float
    shift: float
    inliers: int
    relative_error: float
    """Median |aligned - reference depth| / reference depth over the inliers."""
    reference: str = "sfm"
    """"sfm": fitted to the view's own SfM points; "seeds": to the seeds of views aligned before it."""

    def depth(self, prior: np.ndarray, prior_kind: str) -> np.ndarray:
        """[H, W] metric z-depth of an [H, W] prior (0 or below where the aligned prior is not positive)."""
        aligned = self.scale * prior + self.shift  # the prior's own precision (float32 maps stay float32)
        return aligned if prior_kind == "depth" else 1.0 / np.where(aligned > 0, aligned, np.inf)


def usable(alignment: Optional[PriorAlignment], max_relative_error: float) -> bool:
    """Whether an alignment exists and fits its references within `max_relative_error` (median)."""
    return alignment is not None and alignment.relative_error <= max_relative_error


def prior_range(prior: np.ndarray, valid: np.ndarray) -> Tuple[float, float]:
    """The 2nd and 98th percentiles of a view's valid prior values: the range its alignment must hold over."""
    values = prior[valid & np.isfinite(prior)]
    if len(values) == 0:
        return 0.0, 0.0
    low, high = np.percentile(values, [2.0, 98.0])
    return float(low), float(high)


def align_prior(prior: np.ndarray, valid: np.ndarray, xy: np.ndarray, z: np.ndarray, prior_kind: str,
                reference: str, min_points: int = 8) -> Optional[PriorAlignment]:
    """Scale and shift mapping the prior to metric z-depth (inverse depth for disparity priors), fitted to
    reference depths `z` [M] seen at COLMAP pixel coordinates `xy` [M,2] by prior_alignment.fit_conditioned (a
    shift only where the references' depth spread determines it). None when too few references fall on valid
    prior pixels or the fit is not increasing."""
    values, on_valid = sample_bilinear(prior, valid, xy)
    usable = (z > 0) & on_valid
    source, z_ref = values[usable], z[usable]
    target = z_ref if prior_kind == "depth" else 1.0 / z_ref
    fit = fit_conditioned(source, target, prior_range(prior, valid), min_points=min_points)
    if fit is None:
        return None
    a, b, keep = fit.scale, fit.shift, fit.keep
    aligned = a * source[keep] + b
    z_fit = aligned if prior_kind == "depth" else 1.0 / np.maximum(aligned, 1e-9)
    relative_error = float(np.median(np.abs(z_fit - z_ref[keep]) / z_ref[keep]))
    return PriorAlignment(a, b, int(keep.sum()), relative_error, reference)


def sfm_references(view: ColmapView, points_xyz: np.ndarray, row_of_id: dict) -> Tuple[np.ndarray, np.ndarray]:
    """(xy [M,2], z [M]) of the SfM points the view observes (observations of unknown points skipped)."""
    observed = view.keypoint_point_ids >= 0
    ids, xy = view.keypoint_point_ids[observed], view.keypoints_xy[observed]
    rows = np.array([row_of_id.get(int(p), -1) for p in ids], dtype=np.int64)
    xy, rows = xy[rows >= 0], rows[rows >= 0]
    cam = points_xyz[rows] @ view.world_to_camera[:3, :3].T + view.world_to_camera[:3, 3]
    return xy, cam[:, 2]


FRONT_LAYER = 0.2
"""cloud_references: the points of a block within this fraction of its nearest point's depth form its front
surface (the views' seeds of one surface scatter by a few per cent of the depth; a surface behind lies further)."""


def cloud_references(view: ColmapView, cloud: np.ndarray, cell: int = 8,
                     front_layer: float = FRONT_LAYER) -> Tuple[np.ndarray, np.ndarray]:
    """(xy [M,2], z [M]) of each `cell`-pixel block of the view that `cloud` reaches: the median-depth point of
    the block's front surface (the points within `front_layer` x depth of its nearest one), so surfaces hidden
    behind it drop out (a coarse z-buffer). The median, not the nearest point, because the nearest one is biased
    towards the camera by the seeds' scatter."""
    cam = cloud @ view.world_to_camera[:3, :3].T + view.world_to_camera[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    pix = cam @ view.K.T
    xy = pix[:, :2] / pix[:, 2:3]
    inside = (xy[:, 0] >= 1) & (xy[:, 1] >= 1) & (xy[:, 0] < view.width - 1) & (xy[:, 1] < view.height - 1)
    xy, z = xy[inside], cam[inside, 2]
    if len(z) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    blocks_x = (view.width + cell - 1) // cell
    block = (xy[:, 1] // cell).astype(np.int64) * blocks_x + (xy[:, 0] // cell).astype(np.int64)
    order = np.lexsort((z, block))  # by block, nearest first
    block_sorted, z_sorted = block[order], z[order]
    starts = np.flatnonzero(np.r_[True, block_sorted[1:] != block_sorted[:-1]])
    group = np.cumsum(np.r_[True, block_sorted[1:] != block_sorted[:-1]]) - 1
    in_front = z_sorted <= z_sorted[starts][group] * (1.0 + front_layer)  # a prefix of each block's run
    front_count = np.bincount(group, weights=in_front).astype(np.int64)
    chosen = order[starts + (front_count - 1) // 2]
    return xy[chosen], z[chosen]


def backproject(depth: np.ndarray, keep: np.ndarray, view: ColmapView, stride: int) -> Tuple[np.ndarray, np.ndarray]:
    """World points [N,3] of every `stride`-th pixel (pixel centres) where `keep`, and their (row, col)."""
    h, w = depth.shape
    rows, cols = np.meshgrid(np.arange(stride // 2, h, stride), np.arange(stride // 2, w, stride), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    chosen = keep[rows, cols]
    rows, cols = rows[chosen], cols[chosen]
    z = depth[rows, cols].astype(np.float64)
    pix = np.stack([cols + 0.5, rows + 0.5, np.ones_like(z)], axis=1)
    cam = (pix @ np.linalg.inv(view.K).T) * z[:, None]
    rotation, translation = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
    return (cam - translation) @ rotation, np.stack([rows, cols], axis=1)


def depth_prior_seed_points(model: ColmapModel, views: Sequence[ColmapView], prior_files: Sequence[Path],
                            image_files: Optional[Sequence[Path]], prior_kind: str, stride: int,
                            max_relative_error: float = 0.1, min_points: int = 8, max_passes: int = 3,
                            ) -> Tuple[np.ndarray, np.ndarray, List[Optional[PriorAlignment]]]:
    """(xyz [N,3] float64 in the COLMAP frame, rgb [N,3] uint8, per-view alignment or None).

    Views are first aligned to their own SfM points. Views without enough of them (often the ones that
    look at bare walls) are then aligned to the seeds of the views aligned so far, projected into them,
    for up to `max_passes` rounds. These alignments are the start of prior_alignment.refine_jointly, which fits
    all of them at once to the SfM points and to each other's overlap. A view contributes only when its fit is
    within `max_relative_error` (median, relative), so a prior that is not affine in depth adds nothing rather
    than a wrong surface. `image_files` None: the seeds get no colours (wanted for their alignments only).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    row_of_id = {int(pid): i for i, pid in enumerate(model.point_ids)}
    priors = [contract.read_depth_prior(path, (v.height, v.width)) for v, path in zip(views, prior_files)]
    references = [sfm_references(view, model.points_xyz, row_of_id) for view in views]
    alignments: List[Optional[PriorAlignment]] = [
        align_prior(prior, valid, xy, z, prior_kind, "sfm", min_points)
        for (prior, valid), (xy, z) in zip(priors, references)]

    seeds: dict = {}
    for round_index in range(max_passes + 1):
        for i, view in enumerate(views):
            if i not in seeds and usable(alignments[i], max_relative_error):
                seeds[i] = view_seeds(priors[i], alignments[i], view, None, prior_kind, stride)
        pending = [i for i in range(len(views)) if not usable(alignments[i], max_relative_error)]
        if not pending or not seeds or round_index == max_passes:
            break
        cloud = np.concatenate([xyz for xyz, _ in seeds.values()])
        newly = 0
        for i in pending:
            xy, z = cloud_references(views[i], cloud)
            alignments[i] = align_prior(priors[i][0], priors[i][1], xy, z, prior_kind, "seeds", min_points)
            newly += int(usable(alignments[i], max_relative_error))
        if newly == 0:
            break
    alignments = refine_alignments(views, priors, references, alignments, prior_kind, max_relative_error, min_points)
    chosen = [i for i in range(len(views)) if usable(alignments[i], max_relative_error)]
    if not chosen:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8), alignments
    ordered = [view_seeds(priors[i], alignments[i], views[i], None if image_files is None else image_files[i],
                          prior_kind, stride) for i in chosen]
    return (np.concatenate([xyz for xyz, _ in ordered]), np.concatenate([rgb for _, rgb in ordered]).astype(np.uint8),
            alignments)


def refine_alignments(views: Sequence[ColmapView], priors: Sequence[Tuple[np.ndarray, np.ndarray]],
                      references: Sequence[Tuple[np.ndarray, np.ndarray]], alignments: List[Optional[PriorAlignment]],
                      prior_kind: str, max_relative_error: float, min_points: int) -> List[Optional[PriorAlignment]]:
    """The usable alignments refined together (prior_alignment.refine_jointly), each view keeping its reference
    label; the others unchanged."""
    chosen = [i for i, a in enumerate(alignments) if usable(a, max_relative_error)]
    if len(chosen) < 2:
        return alignments
    joint = refine_jointly([JointView(views[i].world_to_camera, views[i].K, priors[i][0], priors[i][1],
                                      references[i][0], references[i][1], (alignments[i].scale, alignments[i].shift))
                            for i in chosen], prior_kind, min_points=min_points)
    refined = list(alignments)
    for i, result in zip(chosen, joint):
        refined[i] = PriorAlignment(result.scale, result.shift, result.references, result.relative_error,
                                    alignments[i].reference)
    return refined


def view_seeds(prior_and_valid: Tuple[np.ndarray, np.ndarray], alignment: PriorAlignment, view: ColmapView,
               image_path: Optional[Path], prior_kind: str, stride: int) -> Tuple[np.ndarray, np.ndarray]:
    """Back-projected seeds of one aligned view and their image colours. Pixels outside the 2nd-98th
    percentile of the view's aligned depth are left out (a smooth prior is least reliable at its extremes)."""
    prior, valid = prior_and_valid
    depth = alignment.depth(prior, prior_kind)
    keep = valid & (depth > 0) & np.isfinite(depth)
    if keep.sum() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    low, high = np.percentile(depth[keep], [2.0, 98.0])
    keep &= (depth >= low) & (depth <= high)
    xyz, pixels = backproject(depth, keep, view, stride)
    if image_path is None:  # only the alignment is wanted: the seeds serve as references, not as anchors
        return xyz, np.zeros((len(xyz), 3), dtype=np.uint8)
    rgb = resize_image(contract.read_image(image_path), (view.height, view.width))
    return xyz, rgb[pixels[:, 0], pixels[:, 1]]


def aligned_prior_points(views: Sequence[ColmapView], prior_files: Sequence[Path],
                         alignments: Sequence[Optional[PriorAlignment]], prior_kind: str,
                         stride: int) -> np.ndarray:
    """xyz [N,3] in the COLMAP frame: view_seeds of each view with an alignment (None: skipped), without colours.
    Back-projects alignments computed before (the dataparser's) instead of fitting them again."""
    parts = [view_seeds(contract.read_depth_prior(path, (view.height, view.width)), alignment, view, None,
                        prior_kind, stride)[0]
             for view, path, alignment in zip(views, prior_files, alignments) if alignment is not None]
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def labelled_prior_points(views: Sequence[ColmapView], prior_files: Sequence[Path], semantics_files: Sequence[Path],
                          alignments: Sequence[Optional[PriorAlignment]], prior_kind: str, stride: int,
                          max_relative_error: float, classes: Sequence[int]) -> Tuple[np.ndarray, np.ndarray]:
    """(xyz [N,3] in the COLMAP frame, labels [N] int64): every `stride`-th pixel of each usable aligned view whose
    pseudo-label is one of `classes`, back-projected from the aligned prior."""
    xyz_parts, label_parts = [], []
    for view, prior_file, semantics_file, alignment in zip(views, prior_files, semantics_files, alignments):
        if not usable(alignment, max_relative_error):
            continue
        prior, valid = contract.read_depth_prior(prior_file, (view.height, view.width))
        labels, _ = contract.read_semantics(semantics_file, (view.height, view.width))
        depth = alignment.depth(prior, prior_kind)
        keep = valid & np.isfinite(depth) & (depth > 0) & np.isin(labels, list(classes))
        xyz, pixels = backproject(depth, keep, view, stride)
        xyz_parts.append(xyz)
        label_parts.append(labels[pixels[:, 0], pixels[:, 1]].astype(np.int64))
    if not xyz_parts:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(xyz_parts), np.concatenate(label_parts)


def thin_to_cells(xyz: np.ndarray, rgb: np.ndarray, cell: float) -> Tuple[np.ndarray, np.ndarray]:
    """One point per occupied cube of side `cell`: the mean position and colour of the points in it (one anchor
    seed per cell, whatever the number of views that saw it)."""
    if cell <= 0:
        raise ValueError(f"cell size must be positive, got {cell}")
    if len(xyz) == 0:
        return xyz, rgb
    keys = np.floor(xyz / cell).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse).astype(np.float64)[:, None]
    mean_xyz = np.zeros((len(first), 3))
    mean_rgb = np.zeros((len(first), 3))
    np.add.at(mean_xyz, inverse, xyz)
    np.add.at(mean_rgb, inverse, rgb.astype(np.float64))
    order = np.argsort(first)  # cells in the order their first point came
    return (mean_xyz / counts)[order], np.round(mean_rgb / counts)[order].astype(np.uint8)
