"""nerfstudio Trainer and pipeline for atlasgs that train data-parallel without DistributedDataParallel.

nerfstudio launches `--machine.num-devices N` as N processes (one per GPU) and builds this trainer in
each; atlasgs_ns.distributed says why DDP cannot follow a growing anchor set and what is done instead.
In one process both classes behave exactly like nerfstudio's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Set, Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.rich_utils import CONSOLE

from atlasgs_ns import distributed
from atlasgs_ns.cpu_threads import apply_cpu_threads
from atlasgs_ns.data import contract
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, skip_folders
from atlasgs_ns.user_errors import exit_on_user_error

_CHECKED_CONFIGS: Set[int] = set()  # id() of configs whose scene print_to_terminal already checked


@dataclass
class AtlasGSPipelineConfig(VanillaPipelineConfig):
    _target: Type = field(default_factory=lambda: AtlasGSPipeline)


class AtlasGSPipeline(VanillaPipeline):
    """VanillaPipeline without the DDP wrapper (gradients are averaged by AtlasGSTrainer instead).

    On the CPU it also sets torch's thread count (atlasgs_ns.cpu_threads: `ATLASGS_CPU_THREADS`)."""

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

    def check_scene(self) -> None:
        """Raises SceneDataError for a scene the atlasgs-data parser would reject (every file's header, the
        held-out views' too), so ns-train fails before its config dump and before creating the run folder."""
        datamanager = self.pipeline.datamanager
        dataparser = datamanager.dataparser
        if not isinstance(dataparser, AtlasGSDataParserConfig):
            return
        scene = datamanager.data if datamanager.data is not None else dataparser.data
        contract.check_scene_files(Path(scene), skip_folders(dataparser))

    def print_to_terminal(self) -> None:
        # ns-train calls this first (then save_config): the place to turn a bad scene into one message
        with exit_on_user_error("ns-train", (contract.SceneDataError,)):
            self.check_scene()
        _CHECKED_CONFIGS.add(id(self))
        super().print_to_terminal()

    def save_config(self) -> None:
        if id(self) not in _CHECKED_CONFIGS:
            self.check_scene()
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
