"""nerfstudio Trainer and pipeline for atlasgs that train data-parallel without DistributedDataParallel.

nerfstudio launches `--machine.num-devices N` as N processes (one per GPU) and builds this trainer in
each; atlasgs_ns.engine.distributed says why DDP cannot follow a growing anchor set and what is done instead.
In one process both classes behave exactly like nerfstudio's.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Set, Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.rich_utils import CONSOLE

from atlasgs_ns.engine import distributed
from atlasgs_ns.configs.presets import PresetError, apply_variant, preset_model_and_dataparser
from atlasgs_ns.engine.cpu_threads import apply_cpu_threads
from atlasgs_ns.data import contract
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, skip_folders
from atlasgs_ns.model.atlasgs_model import AtlasGSModelConfig
from atlasgs_ns.model.schedule import changed_fields, scale_schedule, starts_past_end
from atlasgs_ns.engine.user_errors import exit_on_user_error

_CHECKED_CONFIGS: Set[int] = set()  # id() of configs whose scene print_to_terminal already checked


@dataclass
class AtlasGSPipelineConfig(VanillaPipelineConfig):
    _target: Type = field(default_factory=lambda: AtlasGSPipeline)


class AtlasGSPipeline(VanillaPipeline):
    """VanillaPipeline without the DDP wrapper (gradients are averaged by AtlasGSTrainer instead).

    On the CPU it also sets torch's thread count (atlasgs_ns.engine.cpu_threads: `ATLASGS_CPU_THREADS`)."""

    def __init__(self, config, device, test_mode="val", world_size: int = 1, local_rank: int = 0, grad_scaler=None):
        if str(device).startswith("cpu"):
            apply_cpu_threads()  # training, ns-eval, ns-export and the viewer all build this pipeline
        super().__init__(config, device, test_mode=test_mode, world_size=1, local_rank=local_rank,
                         grad_scaler=grad_scaler)
        self.world_size = world_size


@dataclass
class AtlasGSTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig that checks the scene before ns-train prints or writes anything."""

    _target: Type = field(default_factory=lambda: AtlasGSTrainer)
    variant: str = ""
    """A named configuration of atlasgs_ns/presets/variants.json applied over the method's preset (an
    ablation such as `--variant no-2d`, or a recipe); "" = the preset alone."""
    lr_decay_steps: Optional[int] = None
    """Length (steps) over which the learning rates decay to their final values. None: --max-num-iterations,
    so a run of any length ends at the final rates. A larger value keeps the rates of the start of that longer
    schedule: the 600-step CPU recipe of a city block uses 40000, because decayed over 600 steps the block's
    surfels stop fitting before growth and the structure terms start."""

    def __post_init__(self) -> None:
        # tyro builds this config from the command line through __init__, so a variant and a changed
        # --max-num-iterations take effect here, before ns-train prints or saves the config
        if self.variant:
            with exit_on_user_error("ns-train", (PresetError,)):
                apply_variant(self)
        self.adjust_steps()

    def adjust_steps(self) -> None:
        """Fits the schedule to max_num_iterations: the model's step fields, written for its schedule_steps
        (model/schedule.py), and the learning-rate decays. Step fields that differ from the method's preset
        (given on the command line or by a variant) are taken as given. Warns about start steps past the end."""
        model = self.pipeline.model
        steps = self.max_num_iterations
        if not isinstance(model, AtlasGSModelConfig):
            return
        try:
            keep = changed_fields(model, preset_model_and_dataparser(self.method_name)[0]) if self.method_name else []
        except PresetError:  # a config built in code under a name of its own: every step field follows
            keep = []
        self.pipeline.model = scale_schedule(model, steps, keep)
        decay_steps = steps if self.lr_decay_steps is None else self.lr_decay_steps
        if decay_steps < 1:
            raise SystemExit(f"ns-train: error: --lr-decay-steps must be >= 1, got {decay_steps}")
        for name, entry in self.optimizers.items():
            scheduler = entry.get("scheduler")
            if scheduler is not None and getattr(scheduler, "max_steps", decay_steps) != decay_steps:
                self.optimizers[name] = {**entry, "scheduler": dataclasses.replace(scheduler, max_steps=decay_steps)}
        late = starts_past_end(self.pipeline.model, steps)
        if late:
            warnings.warn(f"{self.method_name}: training ends at step {steps}, before " + ", ".join(late)
                          + ": those terms never start", stacklevel=2)

    def check_scene(self) -> None:
        """Raises SceneDataError for a scene the atlasgs-data parser would reject (every file's header, the
        held-out views' too) or whose scene.json kind the method does not train, so ns-train fails before its
        config dump and before creating the run folder."""
        datamanager = self.pipeline.datamanager
        dataparser = datamanager.dataparser
        if not isinstance(dataparser, AtlasGSDataParserConfig):
            return
        scene = Path(datamanager.data if datamanager.data is not None else dataparser.data)
        contract.check_scene_files(scene, skip_folders(dataparser))
        method_kind = getattr(self.pipeline.model, "scene_kind", None)
        if method_kind is not None:  # an urban scene given to an indoor method (or back) fails here, not after loading
            contract.resolve_scene_kind(method_kind, contract.read_scene_json(scene).declared_kind,
                                        scene / contract.SCENE_JSON, self.method_name or "this method")

    def print_to_terminal(self) -> None:
        # ns-train calls this first (then save_config): the place to turn a bad scene into one message
        with exit_on_user_error("ns-train", (contract.SceneDataError,)):
            self.check_scene()
        _CHECKED_CONFIGS.add(id(self))
        super().print_to_terminal()

    def save_config(self) -> None:
        """nerfstudio's save_config after the scene check, with the atlasgs-data parser's prior alignment cached
        beside config.yml (data/alignment_cache.py: the run's later loads skip the joint alignment)."""
        from atlasgs_ns.data.alignment_cache import CACHE_NAME
        from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig

        if id(self) not in _CHECKED_CONFIGS:
            self.check_scene()
        parser = getattr(getattr(self.pipeline, "datamanager", None), "dataparser", None)
        if isinstance(parser, AtlasGSDataParserConfig) and parser.prior_alignment_cache is None:
            parser.prior_alignment_cache = self.get_base_dir() / CACHE_NAME
        super().save_config()


class AtlasGSTrainer(Trainer):
    def train(self) -> None:
        """Trains up to step `max_num_iterations`, also after resuming from a checkpoint.

        nerfstudio 1.1.5 trains `max_num_iterations` steps *more* from a loaded checkpoint (step 301 of a
        600-step schedule would run to 900), and with nothing left to train it saves its final checkpoint as
        step 0, deleting the real one."""
        total = self.config.max_num_iterations
        remaining = total - self._start_step
        if remaining <= 0:
            CONSOLE.print(f"Already trained to step {self._start_step - 1} of {total}: nothing left to train")
            return
        self.config.max_num_iterations = remaining
        try:
            super().train()
        finally:
            self.config.max_num_iterations = total
        structure = getattr(self.pipeline.model, "structure", None)
        if structure is not None and hasattr(structure, "status"):
            from atlasgs_ns.model.structure import warn_missing_planes

            warn_missing_planes(structure.status())

    def setup(self, test_mode: Literal["test", "val", "inference"] = "val") -> None:
        super().setup(test_mode=test_mode)
        if distributed.world_size() == 1:
            return
        model = self.pipeline.model
        named = list(model.named_parameters())
        distributed.check_same_shapes(named, "atlasgs start (after checkpoint loading)")
        distributed.broadcast_([p for _, p in named])
        step_some = self.optimizers.optimizer_scaler_step_some

        def averaged_step(grad_scaler, param_groups):
            distributed.average_gradients(model.parameters())
            return step_some(grad_scaler, param_groups)

        self.optimizers.optimizer_scaler_step_some = averaged_step
