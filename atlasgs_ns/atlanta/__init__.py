"""Atlanta-world structure: plane indicators, their initialisation, structure losses, wall directions."""

from .frames import PlaneEstimate, planes_to_normalised, planes_to_original
from .init import (PlaneInitConfig, PlaneInitWarning, estimate_planes, estimate_planes_from_gaussians,
                   init_from_sfm, maybe_reinitialise, vote_labels_from_observations)
from .losses import footprint_weights, indicator_structure_loss_3d, plane_offset_loss_2d, structure_loss_2d, structure_loss_3d
from .planes import PlaneIndicators
from .ransac import fit_plane_ransac
from .wall_directions import WallDirections, estimate_wall_directions

__all__ = [
    "PlaneEstimate", "planes_to_normalised", "planes_to_original", "PlaneInitConfig", "PlaneInitWarning",
    "estimate_planes", "estimate_planes_from_gaussians", "init_from_sfm", "maybe_reinitialise",
    "vote_labels_from_observations", "footprint_weights", "indicator_structure_loss_3d", "plane_offset_loss_2d", "structure_loss_2d", "structure_loss_3d",
    "PlaneIndicators", "fit_plane_ransac", "WallDirections", "estimate_wall_directions",
]
