"""Recovered cameras against known ones: the similarity that best maps the recovered camera centres
onto the true ones (pycolmap.estimate_sim3d, matched by image stem), then per-camera rotation and
centre errors after it. Used by the tests and benchmarks/process_data_accuracy.py."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np
import pycolmap
from jaxtyping import Float


@dataclass
class CameraComparison:
    true_from_recovered: Float[np.ndarray, "4 4"]
    """Similarity [s A | t] mapping the recovered frame onto the true one."""
    scale: float
    """s: true units per recovered unit (1 when the recovered model is metric and right)."""
    rotation_error_deg: Dict[str, float]
    centre_error: Dict[str, float]
    """In true units."""
    scene_size: float
    """Diagonal of the bounding box of the true camera centres (true units)."""
    num_true: int

    @property
    def max_rotation_deg(self) -> float:
        return max(self.rotation_error_deg.values())

    @property
    def max_centre_fraction(self) -> float:
        return max(self.centre_error.values()) / self.scene_size

    def summary(self) -> dict:
        rot, cen = np.array(list(self.rotation_error_deg.values())), np.array(list(self.centre_error.values()))
        return {"registered": len(rot), "of": self.num_true, "scale": self.scale,
                "rotation_deg_median": float(np.median(rot)), "rotation_deg_max": float(rot.max()),
                "centre_pct_median": float(100 * np.median(cen) / self.scene_size),
                "centre_pct_max": float(100 * cen.max() / self.scene_size), "scene_size": self.scene_size}


def _poses(rec: pycolmap.Reconstruction, stem_map: Callable[[str], str] = lambda stem: stem) -> Dict[str, np.ndarray]:
    """image stem (through stem_map) -> [4, 4] world->camera."""
    poses = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        poses[stem_map(Path(image.name).stem)] = pose
    return poses


def compare_cameras(recovered: pycolmap.Reconstruction, true: pycolmap.Reconstruction,
                    stem_map: Optional[Callable[[str], str]] = None) -> CameraComparison:
    """stem_map: recovered image stem -> true image stem (default: the same stem)."""
    rec_poses, true_poses = _poses(recovered, stem_map or (lambda stem: stem)), _poses(true)
    stems = sorted(set(rec_poses) & set(true_poses))
    if len(stems) < 3:
        raise ValueError(f"only {len(stems)} images in common; a similarity needs 3")
    centre = lambda pose: -pose[:3, :3].T @ pose[:3, 3]  # noqa: E731
    src = np.stack([centre(rec_poses[s]) for s in stems])
    tgt = np.stack([centre(true_poses[s]) for s in stems])
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        raise ValueError("no similarity between the camera centres (degenerate configuration)")
    matrix = np.eye(4)
    matrix[:3] = sim.matrix()
    scale = float(sim.scale)
    rotation = matrix[:3, :3] / scale
    rot_err, cen_err = {}, {}
    for stem, a, b in zip(stems, src, tgt):
        r_true, r_rec = true_poses[stem][:3, :3], rec_poses[stem][:3, :3] @ rotation.T
        cos = (np.trace(r_true @ r_rec.T) - 1) / 2
        rot_err[stem] = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        cen_err[stem] = float(np.linalg.norm(matrix[:3, :3] @ a + matrix[:3, 3] - b))
    all_true = np.stack([centre(p) for p in true_poses.values()])
    size = float(np.linalg.norm(all_true.max(0) - all_true.min(0)))
    return CameraComparison(matrix, scale, rot_err, cen_err, size, len(true_poses))
