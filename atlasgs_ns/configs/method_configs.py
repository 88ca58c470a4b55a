"""nerfstudio method specifications `atlasgs`, `atlasgs-urban` and `atlasgs-small`."""

from __future__ import annotations

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.plugins.types import MethodSpecification

from atlasgs_ns.configs.presets import apply_overrides, load_preset, preset_model_and_dataparser
from atlasgs_ns.data.datamanager import AtlasGSDatamanagerConfig
from atlasgs_ns.engine.optimizers import FusedAdamOptimizerConfig
from atlasgs_ns.engine.trainer import AtlasGSPipelineConfig, AtlasGSTrainerConfig
from atlasgs_ns.model.schedule import PAPER_STEPS


def _adam(lr: float, lr_final: float | None, max_steps: int) -> dict:
    scheduler = None if lr_final is None else ExponentialDecaySchedulerConfig(lr_final=lr_final, max_steps=max_steps)
    return {"optimizer": FusedAdamOptimizerConfig(lr=lr, eps=1e-15), "scheduler": scheduler}


def optimizers(max_steps: int) -> dict:
    """Learning rates after Scaffold-GS (the paper: 'most learning rates are similar to Scaffold-GS')."""
    return {
        "offsets": _adam(0.01, 0.0001, max_steps),
        "geometry_features": _adam(0.0075, None, max_steps),
        "semantic_features": _adam(0.0075, None, max_steps),
        "scaling": _adam(0.007, None, max_steps),
        "opacity_mlp": _adam(0.002, 0.00002, max_steps),
        "covariance_mlp": _adam(0.004, 0.004, max_steps),
        "color_mlp": _adam(0.008, 0.00005, max_steps),
        # constant, as the semantic features: decayed over a short run the decoder stops learning before the
        # field fits the classes of late-grown anchors
        "semantic_mlp": _adam(0.004, None, max_steps),
        "plane_indicators": _adam(1e-4, None, max_steps),
    }


def build_trainer_config(method_name: str, scene_kind: str) -> AtlasGSTrainerConfig:
    preset = load_preset(method_name)
    model, dataparser = preset_model_and_dataparser(method_name)
    machine = apply_overrides(MachineConfig(), preset.get("machine", {}), "machine")
    trainer = dict(preset.get("trainer", {}))
    steps = int(trainer.pop("max_num_iterations", PAPER_STEPS))  # before construction: it fits the schedule
    config = AtlasGSTrainerConfig(
        method_name=method_name,
        max_num_iterations=steps,
        steps_per_save=5000,
        steps_per_eval_batch=0,
        steps_per_eval_image=500,
        steps_per_eval_all_images=steps,
        mixed_precision=False,
        machine=machine,
        pipeline=AtlasGSPipelineConfig(
            datamanager=AtlasGSDatamanagerConfig(dataparser=dataparser),
            model=model,
        ),
        optimizers=optimizers(steps),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )
    apply_overrides(config, trainer, "trainer")
    config.pipeline.model.scene_kind = scene_kind  # type: ignore[attr-defined]
    return config


atlasgs = MethodSpecification(
    config=build_trainer_config("atlasgs", "indoor"),
    description="AtlasGS: Atlanta-world guided implicit-structured 2D Gaussian surfels (indoor, paper scale).",
)
atlasgs_urban = MethodSpecification(
    config=build_trainer_config("atlasgs-urban", "urban"),
    description="AtlasGS for urban scenes: ground plane, no ceiling, K=5 surfels per anchor.",
)
atlasgs_small = MethodSpecification(
    config=build_trainer_config("atlasgs-small", "indoor"),
    description="AtlasGS, small CPU preset (coarse voxels, half resolution, torch rasterizer) for tests and demos.",
)
