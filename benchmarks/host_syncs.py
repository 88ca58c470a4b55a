"""Host synchronisations per steady training step, counted on the CPU (atlasgs_ns.bench.sync_count).

    python benchmarks/host_syncs.py --out syncs.json -- atlasgs-small --data SCENE --max-num-iterations 600 [ns-train args]

Sets up nerfstudio's Trainer from the ns-train arguments and, for each phase of the schedule, runs
steady steps (before-step callbacks, forward, losses, backward, optimizer step, after-step callbacks:
nerfstudio's order) at step numbers of that phase, without training up to them:
- "growth": every loss but the 2D structure term is on and the growth statistics accumulate;
- "late": past growth.stop_step and structure.start_2d, the 2D term is on and no statistics are kept.
Steps that refine anchors (growth.start_step <= step < stop_step, step % interval == 0) or re-check the
plane indicators (structure.reinit_every) are never measured: the JSON lists the first few of each.
One unprofiled step of each phase runs first (Adam's state, lazy set-up). Prints one Markdown table per
phase: sync operator, count per step, the Python function it comes from; and the aten events per step.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path
from typing import Dict, List

import torch

from atlasgs_ns.bench.sync_count import count_host_syncs, markdown_table


def is_refinement_step(model_config, step: int) -> bool:
    growth = model_config.growth
    return growth.start_step <= step < growth.stop_step and step % growth.interval == 0


def is_reinit_step(model_config, step: int) -> bool:
    structure = model_config.structure
    return structure.enabled and step >= structure.start_3d and (step - structure.start_3d) % max(
        structure.reinit_every, 1) == 0


def steady_steps(model_config, first: int, count: int) -> List[int]:
    """`count` consecutive steps from `first` on, skipping refinement and re-initialisation steps."""
    steps, step = [], first
    while len(steps) < count:
        if not (is_refinement_step(model_config, step) or is_reinit_step(model_config, step)):
            steps.append(step)
        step += 1
    return steps


def phase_starts(model_config) -> Dict[str, int]:
    """First step of each measured phase (see the module docstring)."""
    losses, structure, growth = model_config.losses, model_config.structure, model_config.growth
    growth_phase = max(losses.depth_start, losses.normal_start, losses.distortion_start,
                       losses.normal_consistency_start, structure.start_3d, growth.start_step) + 1
    late_phase = max(structure.start_2d, growth.stop_step) + 1
    return {"growth": growth_phase, "late": late_phase}


def run_step(trainer, step: int) -> None:
    """One training iteration as nerfstudio's Trainer.train runs it, without its logging."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    trainer.train_iteration(step)
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)


def refinement_schedule(model_config, limit: int, shown: int = 6) -> Dict[str, List[int]]:
    return {
        "refinement_steps": [s for s in range(limit) if is_refinement_step(model_config, s)][:shown],
        "plane_reinit_steps": [s for s in range(limit) if is_reinit_step(model_config, s)][:shown],
    }


def main(argv: List[str] | None = None) -> Dict:
    from atlasgs_ns.bench.train_and_measure import setup_trainer, split_ns_train_args

    own, ns_train = split_ns_train_args(argv, __doc__)
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=3, help="profiled steady steps per phase")
    args = parser.parse_args(own)

    config, trainer = setup_trainer(ns_train, save_config=False)
    model_config = config.pipeline.model
    result: Dict = {
        "method": config.method_name,
        "device": "cpu",
        "torch": torch.__version__,
        "machine": platform.machine(),
        "max_num_iterations": config.max_num_iterations,
        **refinement_schedule(model_config, config.max_num_iterations),
        "phases": {},
    }
    for phase, first in phase_starts(model_config).items():
        warmup, *measured = steady_steps(model_config, first, args.steps + 1)
        run_step(trainer, warmup)
        counts = count_host_syncs(lambda: [run_step(trainer, s) for s in measured], steps=len(measured))
        result["phases"][phase] = {**counts.as_dict(), "measured_steps": measured,
                                   "anchors": trainer.pipeline.model.num_anchors}
        print(f"\n### {phase} phase: steps {measured[0]}-{measured[-1]}, "
              f"{trainer.pipeline.model.num_anchors} anchors\n")
        print(markdown_table(counts))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
