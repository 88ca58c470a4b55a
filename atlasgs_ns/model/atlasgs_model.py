"""The AtlasGS nerfstudio model: implicit-structured 2D Gaussian surfels (paper §3.2, §3.4)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type

import torch
import torch.nn.functional as F
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.models.base_model import Model, ModelConfig
from pytorch_msssim import SSIM
from torch import Tensor, nn

from atlasgs_ns.engine import distributed
from atlasgs_ns.render.compiled import maybe_compiled
from atlasgs_ns.data.contract import resolve_scene_kind
from atlasgs_ns.data.scene_metadata import scene_metadata
from atlasgs_ns.model import losses
from atlasgs_ns.model.anchor_field import decode_surfels, frustum_anchor_mask, init_anchor_params
from atlasgs_ns.model.cameras import on_device_with_host_size, to_surfel_camera
from atlasgs_ns.model.decoders import SurfelDecoders
from atlasgs_ns.model.depth_planes import PLANE_CHANNELS, pixel_outputs, surfel_channels
from atlasgs_ns.model.growth_strategy import GrowthPass, GrowthStrategy
from atlasgs_ns.model.image_metrics import ImageMetrics
from atlasgs_ns.model.optimizer_ops import sync_optimizer_params
from atlasgs_ns.model.schedule import PAPER_STEPS
from atlasgs_ns.model.structure import StructureConfig, StructureTerms, build_plane_indicators
from atlasgs_ns.model.visualise import semantic_colormap
from atlasgs_ns.model.voxel_grid import unique_voxel_centres
from atlasgs_ns.render import RasterizerConfig, rasterize_surfels


@dataclass
class LossWeights:
    """Weights and start steps of the training objective (paper eq. 6)."""

    ssim_lambda: float = 0.2
    depth: float = 10.0
    """40 times the paper's 0.25: the paper sums the squared residual over the pixels, ours is the mean of the
    relative residual (against the fixed SfM-aligned target, losses.mono_depth_loss), so 0.25 is a far weaker
    term here."""
    depth_start: int = 0
    depth_norm: Literal["l2", "l1"] = "l2"
    """Penalty on the relative residual of the aligned depth prior (l2: squared, l1: absolute)."""
    normal: float = 0.1
    normal_start: int = 0
    semantic: float = 1.0
    distortion: float = 0.01
    """gsplat/our rasterizer's distortion is L1 in depth of the normalised frame, not the NDC-squared form
    the paper's weight of 100 was set for; 2DGS's gsplat port uses 1e-2 for this form."""
    distortion_start: int = 3000
    normal_consistency: float = 0.05
    normal_consistency_start: int = 7000

    def __setstate__(self, state: dict) -> None:
        state.pop("compile", None)  # run configs before the one compile switch (model.rasterizer.compile)
        self.__dict__.update(state)


@dataclass
class AtlasGSModelConfig(ModelConfig):
    _target: Type = field(default_factory=lambda: AtlasGSModel)
    enable_collider: bool = False
    voxel_size_m: float = 0.01
    """Anchor voxel size in scene units (metres for indoor data), converted into nerfstudio's frame."""
    offsets_per_anchor: int = 10
    feature_dim: int = 32
    semantic_dim: int = 32
    mlp_width: int = 32
    max_initial_scale_voxels: float = 3.0
    """Cap the initial anchor scaling (neighbour spacing) at this many voxels (beyond the paper; 0 = no cap, as
    Scaffold-GS): where SfM is sparse, on textureless walls, the spacing would start metre-sized surfels."""
    schedule_steps: int = PAPER_STEPS
    """The training length the step fields of growth, losses and structure are written for (the defaults:
    the paper's 40k schedule). `ns-train --max-num-iterations N` scales them to N (model/schedule.py),
    except those given on the command line."""
    growth: GrowthStrategy = field(default_factory=GrowthStrategy)
    losses: LossWeights = field(default_factory=LossWeights)
    structure: StructureConfig = field(default_factory=StructureConfig)
    rasterizer: RasterizerConfig = field(default_factory=RasterizerConfig)
    """Backend, semantic pass, compile (the one torch.compile switch of a training step) and chunking."""
    near_plane: float = 0.01
    background_color: Literal["black", "white", "random"] = "random"
    frustum_margin: float = 0.15
    """Decode only anchors projecting inside the image grown by this fraction per side."""
    seed: int = 0
    scene_kind: Literal["indoor", "urban"] = "indoor"
    """'urban' has a ground plane and no ceiling (used by the Atlanta-world structure terms). A scene whose
    scene.json names another kind is refused (data/contract/scene_kind.py)."""

    def __setstate__(self, state: dict) -> None:
        """Loads run configs (config.yml) written before RasterizerConfig: their three flat fields move into it."""
        if "rasterizer" not in state:
            state["rasterizer"] = RasterizerConfig(backend=state.pop("rasterizer_backend", "auto"),
                                                   semantic_pass=state.pop("semantic_pass", "separate"),
                                                   compile=bool(state.pop("compile_surfel_math", False)))
        self.__dict__.update(state)


BACKGROUNDS = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}


class AtlasGSModel(Model):
    config: AtlasGSModelConfig

    def __init__(self, *args, seed_points: Optional[Tuple[Tensor, Tensor]] = None, **kwargs):
        self.seed_points = seed_points
        super().__init__(*args, **kwargs)

    # ----------------------------------------------------------------------------------------- setup
    def populate_modules(self) -> None:
        scene = scene_metadata(self.kwargs.get("metadata"))
        self.scene_kind = resolve_scene_kind(self.config.scene_kind, scene.scene_kind, scene.scene_json)
        self.voxel_size = self.config.voxel_size_m * scene.dataparser_scale
        if self.seed_points is None or self.seed_points[0].shape[0] == 0:
            raise ValueError("atlasgs needs SfM points to build its anchor grid; the scene's points3D is empty")
        seeds = self.seed_points[0].float()
        if scene.prior_seeds is not None:  # dataparser depth_seed_stride > 0
            seeds = torch.cat([seeds, scene.prior_seeds.xyz.to(seeds)], 0)
        anchors = unique_voxel_centres(seeds, self.voxel_size)
        self.anchor_params = init_anchor_params(
            anchors, self.voxel_size, self.config.feature_dim, self.config.semantic_dim,
            self.config.offsets_per_anchor, seed=self.config.seed,
            max_scale_voxels=self.config.max_initial_scale_voxels,
        )
        torch.manual_seed(self.config.seed)
        self.decoders = SurfelDecoders(
            self.config.feature_dim, self.config.semantic_dim, self.config.offsets_per_anchor, self.config.mlp_width
        )
        self.depth_prior_kind = scene.depth_prior_kind
        alignment = scene.prior_alignment
        n_images = len(scene.image_stems)
        # not persistent: they come from the scene each time, so checkpoints without them still load
        self.register_buffer("prior_scale_shift", torch.zeros(n_images, 2) if alignment is None
                             else alignment.scale_shift.float(), persistent=False)
        self.register_buffer("prior_aligned", torch.zeros(n_images, dtype=torch.bool) if alignment is None
                             else alignment.usable.clone(), persistent=False)
        self.planes = build_plane_indicators(scene, self.scene_kind, self.config.structure)
        self.structure = StructureTerms(self.planes, self.config.structure, scene)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3)
        self.loss_fns = losses.loss_functions(compiled=self.config.rasterizer.compile)
        self.image_metrics = ImageMetrics()
        self.growth_state = self.config.growth.initialize_state(anchors.shape[0], self.config.offsets_per_anchor)
        self.step = 0
        self.optimizers: Dict[str, torch.optim.Optimizer] = {}
        self.background_override: Optional[Tensor] = None

    @property
    def num_anchors(self) -> int:
        return int(self.anchor_params["anchors"].shape[0])

    def load_state_dict(self, state_dict, **kwargs):  # type: ignore[override]
        """Resizes the anchor parameters to the checkpoint's anchor count before loading."""
        count = state_dict["anchor_params.anchors"].shape[0]
        for name, param in self.anchor_params.items():
            self.anchor_params[name] = nn.Parameter(
                param.data.new_zeros((count,) + tuple(param.shape[1:])), requires_grad=param.requires_grad
            )
        self.growth_state = self.config.growth.initialize_state(count, self.config.offsets_per_anchor,
                                                                self.anchor_params["anchors"].device)
        return super().load_state_dict(state_dict, **kwargs)

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        groups = {name: [p] for name, p in self.anchor_params.items() if name != "anchors"}
        groups["opacity_mlp"] = list(self.decoders.opacity.parameters())
        groups["covariance_mlp"] = list(self.decoders.covariance.parameters())
        groups["color_mlp"] = list(self.decoders.color.parameters())
        groups["semantic_mlp"] = list(self.decoders.semantics.parameters())
        groups.update(self.planes.param_groups())
        return groups

    def get_training_callbacks(self, attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        return [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self._before_step,
                             args=[attributes.optimizers]),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._after_step),
        ]

    def _before_step(self, optimizers: Optimizers, step: int) -> None:
        self.step = step
        self.optimizers = optimizers.optimizers
        # After a resume the optimizers were built before load_state_dict resized the parameters.
        sync_optimizer_params(self.anchor_params, self.optimizers)

    # ------------------------------------------------------------------------------------- rendering
    def _background(self, device) -> Tensor:
        if self.background_override is not None:
            return self.background_override.to(device)
        if self.config.background_color == "random":
            return torch.rand(3, device=device) if self.training else torch.zeros(3, device=device)
        return torch.tensor(BACKGROUNDS[self.config.background_color], device=device)

    def _depth_active(self) -> bool:
        w = self.config.losses
        return self.training and w.depth > 0 and self.step >= w.depth_start

    def _distortion_active(self) -> bool:
        w = self.config.losses
        return w.distortion > 0 and self.step >= w.distortion_start

    def set_background(self, background_color: Tensor) -> None:
        self.background_override = background_color

    def get_outputs(self, camera: Cameras) -> Dict[str, Tensor]:  # type: ignore[override]
        if not isinstance(camera, Cameras):
            raise TypeError("AtlasGSModel renders nerfstudio Cameras, not ray bundles")
        compiled = self.config.rasterizer.compile
        cam = to_surfel_camera(camera.to(self.device), compiled=compiled)
        selected = frustum_anchor_mask(self.anchor_params["anchors"], cam.viewmat, cam.K, cam.width, cam.height,
                                       self.config.near_plane, self.config.frustum_margin, compiled=compiled)
        centre = camera.camera_to_worlds.reshape(3, 4)[:, 3].to(self.device)
        surfels = decode_surfels(self.anchor_params, self.decoders, centre, selected, compiled=compiled)
        background = self._background(self.device)
        planes = self._depth_active()  # blended per pixel with the colours: sum_i w_i r_i
        colors, semantic_probs = maybe_compiled(surfel_channels, compiled, dynamic=True)(
            surfels.colors, surfels.semantic_logits, surfels.means, surfels.quats, cam.viewmat, cam.K, planes)
        full_background = torch.cat([background, background.new_zeros(PLANE_CHANNELS)]) if planes else background
        out = rasterize_surfels(
            surfels.means, surfels.quats, surfels.scales, surfels.opacities, colors, cam,
            near=self.config.near_plane, background=full_background,
            detached_features=semantic_probs, need_median=not self.training,
            need_distortion=not self.training or self._distortion_active(), config=self.config.rasterizer,
        )
        rgb, plane_depth = maybe_compiled(pixel_outputs, compiled, dynamic=False)(out.features, out.alpha, planes)
        prior_depth = out.depth if plane_depth is None else plane_depth  # what the depth loss penalises
        alpha = out.alpha
        semantics = out.detached_features
        if self.training:
            self.config.growth.step_pre_backward(self.growth_state, self.step, GrowthPass(surfels, out))
            extra = {"surfel_means": surfels.means, "surfel_quats": surfels.quats,
                     "surfel_semantic_probs": semantic_probs, "world_to_camera_rotation": cam.viewmat[:3, :3],
                     "world_to_camera": cam.viewmat, "intrinsics": cam.K}
        else:  # display maps for the viewer and logged images; no training step needs them
            extra = {"normals_rgb": F.normalize(out.normals, dim=-1) * 0.5 + 0.5,
                     "semantics_colormap": semantic_colormap(semantics, alpha)}
        return {
            "rgb": rgb,
            "depth": out.depth,
            "depth_median": out.depth_median,
            "prior_depth": prior_depth,
            "accumulation": alpha,
            "normals": out.normals,
            "depth_normals": out.normals_from_depth,
            "distortion": out.distortion,
            "semantics_probs": semantics,
            "background": background,
            **extra,
        }

    @torch.no_grad()
    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, Tensor]:  # type: ignore[override]
        """Renders a whole camera at once (viewer, ns-render, ns-eval)."""
        return self.get_outputs(on_device_with_host_size(camera, self.device))

    # ------------------------------------------------------------------------------- anchor refining
    @torch.no_grad()
    def _after_step(self, step: int) -> None:
        if self.growth_state.pending is None:  # no training pass since the last step: nothing to judge
            return
        if self.structure.due_for_reinit(step):  # before refinement edits the anchors it decodes
            self._reinitialise_planes()
        self.config.growth.step_post_backward(self.anchor_params, self.optimizers, self.growth_state, step,
                                              self.voxel_size)

    @torch.no_grad()
    def _reinitialise_planes(self) -> None:
        """Decodes every anchor (view direction irrelevant for geometry and semantics) and re-checks the planes."""
        centre = self.anchor_params["anchors"].mean(0)
        surfels = decode_surfels(self.anchor_params, self.decoders, centre)
        probs = torch.softmax(surfels.semantic_logits, dim=-1)
        optimizer = self.optimizers.get("plane_indicators")
        report = self.structure.reinitialise(surfels.means, probs, optimizer)
        if distributed.world_size() > 1:  # rank 0's estimate wins (RANSAC may differ between ranks)
            planes = self.structure.planes
            distributed.broadcast_(list(planes.parameters()) + list(planes.buffers()))
            planes.refresh_valid_flags()
            if distributed.any_rank(bool(report.get("reinitialised"))) and optimizer is not None:
                optimizer.state.clear()

    # ---------------------------------------------------------------------------------------- losses
    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        gt = batch["image"][..., :3].to(outputs["rgb"])
        return {
            "psnr": -10.0 * torch.log10(F.mse_loss(outputs["rgb"].detach(), gt).clamp_min(1e-10)),
            "num_anchors": torch.tensor(float(self.num_anchors)),
        }

    def _gt_rgb(self, batch, background: Tensor) -> Tensor:
        image = batch["image"].to(self.device)
        if image.shape[-1] == 4:  # composite RGBA onto the same background the render used
            return image[..., :3] * image[..., 3:] + background * (1.0 - image[..., 3:])
        return image

    def _prior_alignment_of(self, batch) -> Dict[str, Tensor]:
        """The batch image's fixed depth-prior alignment (mono_depth_loss's fixed_scale_shift / fixed_usable)."""
        index = batch.get("image_idx")
        if index is None or not self.training:  # eval: other images
            return {}
        # a Python int (a device tensor as index would be read back by the host)
        index = index if isinstance(index, int) else int(torch.as_tensor(index).reshape(-1)[0])
        return {"fixed_scale_shift": self.prior_scale_shift[index], "fixed_usable": self.prior_aligned[index]}

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        w = self.config.losses
        gt = self._gt_rgb(batch, outputs["background"])
        losses.move_ssim_window(self.ssim, gt)
        loss = {"rgb_loss": self.loss_fns.photometric_loss(outputs["rgb"], gt, self.ssim, w.ssim_lambda)}
        render_valid = outputs["accumulation"].detach() > 0.5
        if "mono_depth" in batch and w.depth > 0 and self.step >= w.depth_start:
            loss["depth_loss"] = w.depth * self.loss_fns.mono_depth_loss(
                outputs["prior_depth"], batch["mono_depth"], batch["mono_depth_valid"], render_valid, self.depth_prior_kind,
                norm=w.depth_norm, **self._prior_alignment_of(batch),
            )
        if "mono_normal" in batch and w.normal > 0 and self.step >= w.normal_start:
            loss["normal_loss"] = w.normal * self.loss_fns.normal_prior_loss(
                outputs["normals"], outputs["depth_normals"], batch["mono_normal"], batch["mono_normal_valid"],
                render_valid,
            )
        if "semantics" in batch and w.semantic > 0:
            loss["semantic_loss"] = w.semantic * self.loss_fns.semantic_loss(
                outputs["semantics_probs"], labels=batch["semantics"], soft_labels=batch.get("semantics_probs")
            )
        if self._distortion_active() and outputs["distortion"] is not None:
            loss["distortion_loss"] = w.distortion * outputs["distortion"].mean()
        if w.normal_consistency > 0 and self.step >= w.normal_consistency_start:
            loss["normal_consistency_loss"] = w.normal_consistency * self.loss_fns.normal_consistency_loss(
                outputs["normals"], outputs["depth_normals"], outputs["accumulation"]
            )
        if self.training and "surfel_means" in outputs:
            loss.update(self._structure_losses(outputs))
        return loss

    def _structure_losses(self, outputs) -> Dict[str, Tensor]:
        weight, terms, out = self.config.structure.weight, self.structure, {}
        if weight <= 0:
            return out
        if terms.active_3d(self.step):
            l3d = terms.loss_3d(outputs["surfel_means"], outputs["surfel_quats"], outputs["surfel_semantic_probs"],
                                compiled=self.config.rasterizer.compile)
            if l3d is not None:
                out["structure_3d_loss"] = weight * l3d
            offsets = terms.loss_offsets(outputs["depth"], outputs["world_to_camera"], outputs["intrinsics"],
                                         outputs["semantics_probs"], outputs["accumulation"].detach() > 0.5,
                                         compiled=self.config.rasterizer.compile)
            if offsets is not None:
                out["structure_plane_offsets_loss"] = weight * offsets
        if terms.active_2d(self.step):
            l2d = terms.loss_2d(outputs["world_to_camera_rotation"], outputs["depth_normals"], outputs["semantics_probs"],
                                compiled=self.config.rasterizer.compile)
            if l2d is not None:
                out["structure_2d_loss"] = weight * l2d
        return out

    def get_image_metrics_and_images(self, outputs, batch) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        gt = self._gt_rgb(batch, outputs["background"]).to(outputs["rgb"])
        metrics = self.image_metrics(gt, outputs["rgb"])
        images = {
            "img": torch.cat([gt, outputs["rgb"]], dim=1),
            "normals": outputs["normals_rgb"],
            "semantics": outputs["semantics_colormap"],
        }
        return metrics, images
