"""SfM as sparse and as wrong as real COLMAP output: a triangulated model thinned per surface class and given a
heavy-tailed error along the viewing rays.

The known-pose triangulation of the rendered images is cleaner than a real capture's (sharp images, exact
poses): real models hold fewer points on textureless walls and ceilings and a tail of points well off the
surface (wrong matches that still triangulate). `degrade_sfm` removes a fraction of the points of each class
and moves a fraction of the rest along the ray from their first observing camera by a Student-t distance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pycolmap

from .layout import CEILING, FLOOR, OTHER, WALL


@dataclass(frozen=True)
class SfmErrorModel:
    """Parameters of the SfM degradation (recorded in scene.json); the default changes nothing."""

    keep_other: float = 1.0  # fraction of the points on objects kept
    keep_wall: float = 1.0
    keep_floor: float = 1.0
    keep_ceiling: float = 1.0
    outlier_fraction: float = 0.0  # fraction of the kept points moved off the surface
    outlier_scale: float = 0.05  # metres: scale of the Student-t offset along the viewing ray
    outlier_dof: float = 1.5  # degrees of freedom of that Student-t (small = heavy tail)
    outlier_max: float = 1.5  # metres: offsets are clipped to +-this

    def keep_fraction(self, label: int) -> float:
        return {OTHER: self.keep_other, WALL: self.keep_wall, FLOOR: self.keep_floor, CEILING: self.keep_ceiling}[label]

    def is_identity(self) -> bool:
        return self == SfmErrorModel()

    def to_dict(self) -> dict:
        return asdict(self)


def degrade_sfm(rec: pycolmap.Reconstruction, point_labels: dict, model: SfmErrorModel,
                rng: np.random.Generator) -> dict:
    """Thin and perturb `rec` in place. point_labels: point id -> class of the nearest ground-truth face.

    Points are visited in id order, so the result depends only on the model, the labels and rng. Returns
    {"dropped": {class: count}, "outliers": {point id: offset in metres}} (positive = away from the camera).
    """
    dropped: dict = {}
    outliers: dict = {}
    ids = sorted(rec.point3D_ids())
    draws_keep = rng.random(len(ids))
    for pid, u in zip(ids, draws_keep):
        label = int(point_labels[pid])
        if u >= model.keep_fraction(label):
            rec.delete_point3D(pid)
            dropped[label] = dropped.get(label, 0) + 1
    kept = sorted(rec.point3D_ids())
    if model.outlier_fraction > 0 and kept:
        chosen = rng.random(len(kept)) < model.outlier_fraction
        offsets = np.clip(model.outlier_scale * rng.standard_t(model.outlier_dof, len(kept)),
                          -model.outlier_max, model.outlier_max)
        for pid, move, offset in zip(kept, chosen, offsets):
            if not move:
                continue
            point = rec.points3D[pid]
            first = min(point.track.elements, key=lambda el: el.image_id)
            centre = rec.images[first.image_id].projection_center()
            ray = point.xyz - centre
            point.xyz = point.xyz + float(offset) * ray / np.linalg.norm(ray)
            outliers[int(pid)] = float(offset)
    return {"dropped": {int(k): v for k, v in sorted(dropped.items())}, "outliers": outliers}
