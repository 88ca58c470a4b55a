"""Kernel launches and host synchronisations per steady training step, per phase, eager and compiled (CPU proxy).

    python benchmarks/step_proxy.py --out DIR [--steps 3] [--modes eager compiled] -- \
        atlasgs-small --data SCENE --max-num-iterations 40 [ns-train args]

For each mode (`--pipeline.model.rasterizer.compile False` / `True`, one process each) it sets up nerfstudio's
Trainer from the ns-train arguments and runs whole training steps (before-step callbacks, forward, losses,
backward, optimizer step, after-step callbacks: nerfstudio's order, without the trainer's logging) at step
numbers of two phases of the schedule, without training up to them (the counts do not depend on the weights):
- "late": past growth.stop_step and structure.start_2d: every term is on, no growth statistics;
- "growth": every start step but the 2D structure term's passed, growth statistics accumulate.
Steps that refine anchors or re-check the plane indicators are skipped. Adam runs fused, as on CUDA
(`fuse_adam_as_on_cuda`). `--warmup` unprofiled steps of each
phase run first (compilation, Adam's state), then `--steps` steps are counted by atlasgs_ns.bench.step_counts
(launches: generated C++ kernels and leaf aten operators; syncs: read-backs). "raster core: *" phases are the
torch rasterizer's projection, tile binning and compositing, which gsplat's CUDA kernels do on the GPU presets
(a handful of launches, and one read-back of the intersection count inside gsplat's tile binning); the step
outside them is what this project's code launches on any backend.
Then it counts whole-camera renders without gradients (viewer, ns-eval, export) the same way, per frame.
Writes DIR/<mode>.json and DIR/tables.md, and prints the tables. On a GPU machine it counts the CUDA runtime's
launch and synchronisation calls instead (atlasgs_ns.bench.step_counts), for any preset.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path
from typing import Dict, List

import torch

CORE_PREFIX = "raster core: "
MODES = {"eager": "False", "compiled": "True"}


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
    """First step of each measured phase of the schedule (module docstring)."""
    losses, structure, growth = model_config.losses, model_config.structure, model_config.growth
    growth_phase = max(losses.depth_start, losses.normal_start, losses.distortion_start,
                       losses.normal_consistency_start, structure.start_3d, growth.start_step) + 1
    late_phase = max(structure.start_2d, growth.stop_step, growth_phase) + 1
    return {"late": late_phase, "growth": growth_phase}


def run_step(trainer, step: int) -> None:
    """One training iteration as nerfstudio's Trainer.train runs it, without its logging."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    trainer.train_iteration(step)
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)


def instrument(trainer) -> None:
    """Brackets every phase of a training step (step_counts.phase ranges)."""
    import atlasgs_ns.model.atlasgs_model as model_module
    from atlasgs_ns.bench.step_counts import phase, wrap_in_phase
    from atlasgs_ns.render import interface, projection, torch_backend

    model = trainer.pipeline.model
    wrap_in_phase(trainer.pipeline.datamanager, "next_train", "data")
    wrap_in_phase(model, "get_outputs", "forward (other)")
    wrap_in_phase(model_module, "frustum_anchor_mask", "anchor selection")
    wrap_in_phase(model_module, "decode_surfels", "decode")
    wrap_in_phase(model_module, "rasterize_surfels", "rasterize (outside the core)")
    wrap_in_phase(projection, "project_surfels", CORE_PREFIX + "projection")
    wrap_in_phase(torch_backend, "bin_surfels_to_tiles", CORE_PREFIX + "tile binning")
    wrap_in_phase(torch_backend, "composite_tiles_fused", CORE_PREFIX + "compositing")
    try:
        import gsplat.cuda._wrapper as gw

        wrap_in_phase(gw, "fully_fused_projection_2dgs", CORE_PREFIX + "projection")
        wrap_in_phase(gw, "isect_tiles", CORE_PREFIX + "tile binning")
        wrap_in_phase(gw, "isect_offset_encode", CORE_PREFIX + "tile binning")
        wrap_in_phase(gw, "rasterize_to_pixels_2dgs", CORE_PREFIX + "compositing")
    except ImportError:
        pass
    wrap_in_phase(interface, "finish_render", "per-pixel finish")
    wrap_in_phase(model, "get_loss_dict", "losses")
    wrap_in_phase(model, "_structure_losses", "losses: structure")
    wrap_in_phase(model, "get_metrics_dict", "metrics")
    for callback in trainer.callbacks:  # the callbacks hold bound methods: wrap them where they are called
        wrap_in_phase(callback, "func", f"callback {getattr(callback.func, '__name__', 'other')}")
    wrap_in_phase(trainer.optimizers, "optimizer_scaler_step_some", "optimizer step")
    wrap_in_phase(trainer.optimizers, "scheduler_step_all", "scheduler step")
    wrap_in_phase(trainer.optimizers, "zero_grad_some", "zero grad")
    original_backward = torch.Tensor.backward

    def bracketed_backward(self, *args, **kwargs):
        with phase("backward"):
            return original_backward(self, *args, **kwargs)

    torch.Tensor.backward = bracketed_backward


def fuse_adam_as_on_cuda(trainer) -> None:
    """Switches every Adam to the fused implementation, which engine/optimizers.py picks on CUDA (the CPU
    keeps torch's per-parameter loop, whose rounding the CPU results were made with): the proxy counts the
    optimizer's launches of a GPU step. Done before the first step, so that the state is made for it."""
    for optimizer in trainer.optimizers.optimizers.values():
        if isinstance(optimizer, torch.optim.Adam):
            for group in optimizer.param_groups:
                group["fused"], group["foreach"] = True, False


def outside_core(counts: Dict) -> Dict[str, float]:
    """Launches and syncs per step of the phases outside the rasterizer core (forward and backward)."""
    rows = {name: v for name, v in counts["phases"].items() if CORE_PREFIX not in name}
    return {"launches": sum(v["launches"] for v in rows.values()), "syncs": sum(v["syncs"] for v in rows.values())}


def measure_one(mode: str, ns_train: List[str], out: Path, steps: int, warmup: int) -> Dict:
    from atlasgs_ns.bench.step_counts import count_step, enable_compiled_kernel_events
    from atlasgs_ns.bench.train_and_measure import setup_trainer

    enable_compiled_kernel_events()
    config, trainer = setup_trainer(ns_train + ["--pipeline.model.rasterizer.compile", MODES[mode]], save_config=False)
    model_config = config.pipeline.model
    instrument(trainer)
    fuse_adam_as_on_cuda(trainer)
    cuda = torch.cuda.is_available()
    result: Dict = {"mode": mode, "method": config.method_name, "torch": torch.__version__,
                    "device": torch.cuda.get_device_name() if cuda else "cpu",
                    "machine": platform.machine(), "max_num_iterations": config.max_num_iterations,
                    "ns_train": ns_train, "phases": {}}
    for name, first in phase_starts(model_config).items():
        *warm, = steady_steps(model_config, first, warmup + steps)
        measured = warm[warmup:]
        for step in warm[:warmup]:
            run_step(trainer, step)
        counts = count_step(lambda: [run_step(trainer, s) for s in measured], steps=len(measured), cuda=cuda).as_dict()
        counts["outside_core"] = outside_core(counts)
        result["phases"][name] = {**counts, "measured_steps": measured,
                                  "anchors": trainer.pipeline.model.num_anchors}
        print(f"{mode} {name}: steps {measured}, {counts['launches_per_step']:g} launches "
              f"({counts['outside_core']['launches']:g} outside the core), {counts['syncs_per_step']:g} syncs "
              f"({counts['outside_core']['syncs']:g} outside the core)", flush=True)
    result["render"] = measure_render(trainer, steps, cuda)
    r = result["render"]
    print(f"{mode} render (no gradients): {r['launches_per_step']:g} launches "
          f"({r['outside_core']['launches']:g} outside the core), {r['syncs_per_step']:g} syncs "
          f"({r['outside_core']['syncs']:g} outside the core) per frame", flush=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    return result


def measure_render(trainer, frames: int, cuda: bool) -> Dict:
    """Launches and syncs per frame of a whole-camera render without gradients (viewer, ns-eval, export), over
    `frames` training views after one warm-up frame."""
    from atlasgs_ns.bench.step_counts import count_step

    pipeline = trainer.pipeline
    cameras = pipeline.datamanager.train_dataset.cameras
    render = lambda i: pipeline.model.get_outputs_for_camera(cameras[i : i + 1])  # the model moves it
    pipeline.eval()
    try:
        render(0)
        counts = count_step(lambda: [render(i % len(cameras)) for i in range(1, frames + 1)], steps=frames,
                            cuda=cuda).as_dict()
    finally:
        pipeline.train()
    counts["outside_core"] = outside_core(counts)
    return counts


def _phase_table(per: Dict[str, Dict], labels: List[str], total_label: str) -> List[str]:
    """Markdown rows: launches and syncs of each phase (most launches first, the raster core last) per mode, then
    the sum outside the raster core and the whole step (or frame)."""
    names = sorted({p for v in per.values() for p in v["phases"]},
                   key=lambda p: (CORE_PREFIX in p, -max(v["phases"].get(p, {}).get("launches", 0)
                                                         for v in per.values())))
    lines = ["| phase | " + " | ".join(f"{m} launches | {m} syncs" for m in labels) + " |",
             "|---|" + "---|---|" * len(labels)]
    for p in names:
        cells = [f"{v['phases'].get(p, {}).get('launches', 0):g} | {v['phases'].get(p, {}).get('syncs', 0):g}"
                 for v in per.values()]
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines.append("| **outside the raster core** | " + " | ".join(
        f"**{v['outside_core']['launches']:g}** | **{v['outside_core']['syncs']:g}**" for v in per.values()) + " |")
    lines.append(f"| {total_label} | " + " | ".join(
        f"{v['launches_per_step']:g} | {v['syncs_per_step']:g}" for v in per.values()) + " |")
    return lines


def tables(results: Dict[str, Dict]) -> str:
    """Markdown: per measured phase of the schedule, launches and syncs per step phase by phase, per mode."""
    parts = []
    labels = list(results)
    for sched in results[labels[0]]["phases"]:
        per = {label: results[label]["phases"][sched] for label in labels}
        first = per[labels[0]]
        parts.append(f"### {sched} steps {first['measured_steps']} ({first['anchors']} anchors)\n")
        parts.append("\n".join(_phase_table(per, labels, "whole step")))
        for label, v in per.items():
            rows = [r for r in v["syncs_by_origin"] if CORE_PREFIX not in r["phase"]]
            if rows:
                parts.append(f"\n{label}, syncs outside the raster core:\n\n| operator | phase | per step | from |\n"
                             "|---|---|---|---|\n" + "\n".join(
                                 f"| {r['op']} | {r['phase']} | {r['per_step']:g} | {r['origin']} |" for r in rows))
        parts.append("")
    if all("render" in results[m] for m in labels):
        parts.append("### render without gradients, per frame\n")
        parts.append("\n".join(_phase_table({m: results[m]["render"] for m in labels}, labels, "whole frame")))
    return "\n".join(parts)


def main(argv: List[str] | None = None) -> Dict:
    from atlasgs_ns.bench.train_and_measure import split_ns_train_args

    own, ns_train = split_ns_train_args(argv, __doc__)
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True, help="folder for <mode>.json and tables.md")
    parser.add_argument("--steps", type=int, default=3, help="counted steady steps per phase of the schedule")
    parser.add_argument("--warmup", type=int, default=2, help="uncounted steps before them (compilation)")
    parser.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES))
    parser.add_argument("--one", choices=list(MODES), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(own)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.one is not None:
        return measure_one(args.one, ns_train, args.out / f"{args.one}.json", args.steps, args.warmup)
    results = {}
    for mode in args.modes:  # one process each: compiled functions and their caches do not mix
        subprocess.run([sys.executable, __file__, "--out", str(args.out), "--steps", str(args.steps),
                        "--warmup", str(args.warmup), "--one", mode, "--", *ns_train], check=True)
        results[mode] = json.loads((args.out / f"{mode}.json").read_text())
    text = tables(results)
    (args.out / "tables.md").write_text(text + "\n")
    print(text)
    return results


if __name__ == "__main__":
    main()
