"""Glue between the model and the Atlanta-world package: plane indicator set-up, re-initialisation and
the structure losses (paper §3.3), with start steps and weights from the config."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Dict, Literal, Optional

import torch
import torch.nn.functional as F
from jaxtyping import Float
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from atlasgs_ns.atlanta.frames import planes_to_original
from atlasgs_ns.atlanta.init import PlaneInitConfig, fill_missing_planes, init_from_sfm, maybe_reinitialise
from atlasgs_ns.atlanta.losses import footprint_weights, plane_offset_loss_2d, structure_loss_2d, structure_loss_3d
from atlasgs_ns.atlanta.planes import PlaneIndicators
from atlasgs_ns.render.compiled import maybe_compiled
from atlasgs_ns.data.scene_metadata import SceneMetadata
from atlasgs_ns.render.depth_normals import depth_to_points
from atlasgs_ns.render.projection import quat_to_rotmat


@dataclass
class StructureConfig:
    """Atlanta-world structure terms. L_reg = L_3D + L_2D, weighted by `weight` (lambda_3 = 0.1)."""

    enabled: bool = True
    weight: float = 0.1
    start_3d: int = 7000
    use_2d: bool = True
    start_2d: int = 20000
    reinit_every: int = 2000
    """From start_3d on, compare the indicators with the semantic Gaussians this often (and re-initialise
    on disagreement, paper appendix)."""
    plane_offsets_from: Literal["render", "surfels"] = "render"
    """What the floor and ceiling offsets learn from. "surfels" (paper eq. 7): L_3D's plane terms move the
    offsets and the surfels alike, so the offsets settle on the median of all floor / ceiling surfels,
    the occluded ones under the rendered surface included. "render" (beyond the paper): the
    offsets learn from the same plane terms on the training view's rendered surface (depth and gravity
    detached), and L_3D pulls the surfels onto them with the offsets detached."""
    plane_offsets_weighting: Literal["area", "pixel"] = "area"
    """With plane_offsets_from="render": "area" weights each pixel of a view by the floor / ceiling area it
    covers (its squared distance from the camera), so the offsets settle on the area-weighted median height of
    the rendered floor and ceiling, as a plane fitted to the mesh does; "pixel" counts pixels, which gives the
    parts near the cameras most of the say (atlasgs-urban's preset says why it counts pixels)."""
    init: PlaneInitConfig = field(default_factory=PlaneInitConfig)


def surfel_normals_world(quats: Float[Tensor, "N 4"]) -> Float[Tensor, "N 3"]:
    """Unit normal (third axis of the surfel's rotation) of each surfel, world frame, arbitrary sign."""
    return quat_to_rotmat(F.normalize(quats, dim=-1))[..., :, 2]


def build_plane_indicators(scene: SceneMetadata, scene_kind: str, config: StructureConfig) -> PlaneIndicators:
    """Plane indicators initialised from the semantically lifted SfM points (labels voted by the dataparser); the
    planes they leave undetermined (a ceiling without SfM points) from the aligned depth priors' floor and ceiling
    pixels (atlanta.init.fill_missing_planes), where the dataparser provides them."""
    planes = PlaneIndicators(has_ceiling=scene_kind == "indoor")
    if not config.enabled:
        return planes
    if scene.points.labels is None:
        warnings.warn("no semantics: plane indicators start invalid; the structure terms stay off until the "
                      "semantic Gaussians provide an estimate")
        return planes
    result = init_from_sfm(planes, scene.points.xyz, scene.points.labels.numpy(), scene.camera_centres,
                           scale=scene.dataparser_scale, transform=scene.dataparser_transform, config=config.init)
    extra = scene.prior_plane_points
    if extra is not None and len(extra.labels) > 0:
        filled = fill_missing_planes(result["estimate"], extra.xyz, extra.labels, scene.camera_centres,
                                     has_ceiling=planes.has_ceiling, scale=scene.dataparser_scale, config=config.init)
        before = result["estimate"]
        if (filled.valid_gravity, filled.valid_floor, filled.valid_ceiling) != (
                before.valid_gravity, before.valid_floor, before.valid_ceiling):
            planes.load_estimate(filled)
            result["original"] = planes_to_original(filled, scene.dataparser_transform, scene.dataparser_scale)
            CONSOLE.print("Plane indicators: " + "; ".join(w for w in filled.warnings if "depth priors" in w))
    if result["original"] is not None:
        CONSOLE.print(f"Plane indicators from SfM points (original frame, metres): {result['original'].as_dict()}")
    return planes


class MissingPlaneWarning(UserWarning):
    """A trained indoor run ends without a plane the scene kind has (its structure terms never acted)."""


def planes_status(planes: PlaneIndicators, enabled: bool = True) -> Dict:
    """Which plane indicators a run ended with: {"gravity", "floor", "ceiling" (None where the scene kind has none):
    bool, "missing": the names of the planes the scene kind has but the run lacks}. Structure terms off: {}."""
    if not enabled:
        return {}
    status = {"gravity": planes.gravity_ok, "floor": planes.floor_ok,
              "ceiling": planes.ceiling_ok if planes.has_ceiling else None}
    status["missing"] = [name for name, ok in status.items() if ok is False]
    return status


def warn_missing_planes(status: Dict, say=CONSOLE.print) -> None:
    """A loud warning (console and MissingPlaneWarning) when `status` (planes_status) lacks a plane."""
    if not status or not status["missing"]:
        return
    message = (f"This run formed no {' / '.join(status['missing'])} plane although its scene kind has one: the "
               f"structure terms of that plane never acted and its surfaces were not regularised (check the "
               f"semantics and the plane re-check messages above)")
    say(f"[bold red]WARNING: {message}")
    warnings.warn(message, MissingPlaneWarning, stacklevel=2)


class StructureTerms:
    """Re-initialisation schedule and losses; holds no parameters (those live in PlaneIndicators)."""

    def __init__(self, planes: PlaneIndicators, config: StructureConfig, scene: SceneMetadata):
        self.planes = planes
        self.config = config
        self.scale = scene.dataparser_scale
        self.transform = scene.dataparser_transform
        self.camera_centres = scene.camera_centres.float()
        self.last_report: Dict = {}

    def status(self) -> Dict:
        """planes_status of the current indicators."""
        return planes_status(self.planes, self.config.enabled)

    def active_3d(self, step: int) -> bool:
        return self.config.enabled and step >= self.config.start_3d

    def active_2d(self, step: int) -> bool:
        return self.config.enabled and self.config.use_2d and step >= self.config.start_2d

    def due_for_reinit(self, step: int) -> bool:
        return self.config.enabled and step >= self.config.start_3d and (step - self.config.start_3d) % max(
            self.config.reinit_every, 1) == 0

    @torch.no_grad()
    def reinitialise(self, means: Tensor, probs: Tensor,
                     optimizer: Optional[torch.optim.Optimizer]) -> Dict:
        """Paper appendix: re-initialise from the semantic Gaussians when they disagree."""
        centres = None if self.camera_centres is None else self.camera_centres.cpu().numpy()
        report = maybe_reinitialise(self.planes, means.cpu(), probs.cpu(), centres, scale=self.scale,
                                    config=self.config.init)
        if report["reinitialised"] and optimizer is not None:
            optimizer.state.clear()  # old Adam moments belong to the previous estimate
        if self.transform is not None and self.planes.gravity_ok:
            report["planes_original"] = planes_to_original(self.planes.to_estimate(), self.transform, self.scale).as_dict()
        self.last_report = report
        reasons = "; ".join(report["reasons"]) or "agrees"
        CONSOLE.print(f"Plane indicators vs semantic Gaussians: {reasons}"
                      + (" -> re-initialised" if report["reinitialised"] else ""))
        return report

    def loss_3d(self, means: Tensor, quats: Tensor, probs: Tensor, compiled: bool = False) -> Optional[Tensor]:
        """L_3D over the surfels (None while gravity is invalid); `compiled`: through torch.compile in training."""
        planes = self.planes
        if not planes.gravity_ok:
            return None
        offsets = planes.valid_offsets()
        if self.config.plane_offsets_from == "render":
            offsets = tuple(None if o is None else o.detach() for o in offsets)
        return maybe_compiled(structure_3d_total, compiled, dynamic=True)(
            planes.gravity_raw, *offsets, means, quats, probs, self.scale)

    def loss_offsets(self, depth: Float[Tensor, "H W 1"], world_to_camera: Float[Tensor, "4 4"],
                     K: Float[Tensor, "3 3"], pixel_probs: Float[Tensor, "H W 4"], valid: Tensor,
                     compiled: bool = False) -> Optional[Tensor]:
        """The floor / ceiling offsets' plane terms on one rendered view (plane_offsets_from == "render");
        None when no offset is valid or the offsets learn from the surfels; `compiled`: through torch.compile."""
        planes = self.planes
        offsets = planes.valid_offsets()
        if self.config.plane_offsets_from != "render" or not planes.gravity_ok or all(o is None for o in offsets):
            return None
        total = maybe_compiled(plane_offsets_total, compiled, dynamic=False)
        return total(planes.gravity_raw, *offsets, depth, world_to_camera, K, pixel_probs, valid, self.scale,
                     self.config.plane_offsets_weighting == "area")

    def loss_2d(self, world_to_camera_rotation: Tensor, depth_normals: Tensor, pixel_probs: Tensor,
                compiled: bool = False) -> Optional[Tensor]:
        if not self.planes.gravity_ok:
            return None
        total = maybe_compiled(structure_2d_total, compiled, dynamic=False)
        return total(self.planes.gravity_raw, world_to_camera_rotation, depth_normals, pixel_probs)


def structure_3d_total(gravity_raw: Float[Tensor, "3"], floor_offset: Optional[Tensor], ceiling_offset: Optional[Tensor],
                       means: Float[Tensor, "N 3"], quats: Float[Tensor, "N 4"], probs: Float[Tensor, "N 4"],
                       length_unit: float) -> Tensor:
    """L_3D of the surfels against the planes (None offsets: term left out); tensors only, to be compiled."""
    return structure_loss_3d(F.normalize(gravity_raw, dim=0), floor_offset, ceiling_offset, means,
                             surfel_normals_world(quats), probs.detach(), length_unit=length_unit)["total"]


def plane_offsets_total(gravity_raw: Float[Tensor, "3"], floor_offset: Optional[Tensor], ceiling_offset: Optional[Tensor],
                        depth: Float[Tensor, "H W 1"], world_to_camera: Float[Tensor, "4 4"], K: Float[Tensor, "3 3"],
                        pixel_probs: Float[Tensor, "H W 4"], valid: Tensor, length_unit: float,
                        area_weighted: bool) -> Tensor:
    """The offsets' plane terms on the rendered surface of one view (depth, gravity and probabilities detached:
    only the offsets learn from it); tensors only, to be compiled."""
    camera_points = depth_to_points(depth.detach(), K)
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    world_points = (camera_points - translation) @ rotation  # R^T (x_cam - t), row-wise
    probs = pixel_probs.detach()
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(1e-6)
    valid = valid.reshape(depth.shape[:2]) & (depth.detach()[..., 0] > 0)
    weights = footprint_weights(camera_points, valid) if area_weighted else None
    gravity = F.normalize(gravity_raw.detach(), dim=0)
    return plane_offset_loss_2d(gravity, floor_offset, ceiling_offset, world_points, probs, valid,
                                length_unit=length_unit, pixel_weights=weights)["total"]


def structure_2d_total(gravity_raw: Float[Tensor, "3"], world_to_camera_rotation: Float[Tensor, "3 3"],
                       depth_normals: Float[Tensor, "H W 3"], pixel_probs: Float[Tensor, "H W 4"]) -> Tensor:
    """L_2D of one image with the rendered class probabilities renormalised per pixel; tensors only."""
    probs = pixel_probs.detach()
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(1e-6)
    return structure_loss_2d(F.normalize(gravity_raw, dim=0), world_to_camera_rotation, depth_normals, probs)["total"]
