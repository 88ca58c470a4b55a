"""Profile atlasgs training and rendering: milliseconds per step split by phase, FPS, torch profiler.

    python benchmarks/profile_training.py --steps 600 --out profile.json -- atlasgs --data SCENE [ns-train args]

Trains with nerfstudio's own Trainer for `--steps` steps (the schedule of the ns-train arguments), then:
- phase split: `--phase-steps` further steps where each phase is bracketed by CUDA events (GPU
  timeline ms) and host timers (CPU ms), synchronising once per step;
- kernel launches and host syncs per phase over `--count-steps` steps (atlasgs_ns.bench.step_counts; the
  phase clock's own synchronisation once per step included);
- the torch profiler over `--profiler-steps` steps: the top kernels/ops by CUDA time;
- rendering FPS over `--fps-frames` training views (cycled) at full resolution (decode + rasterize in eval
  mode, as a viewer would), synchronised per frame (atlasgs_ns.bench.render_speed);
- optionally the decoded surfels of one training view (`--dump-surfels`) for benchmarks/rasterizer_parity.py.
Prints a Markdown table and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable, Dict, List

import torch

from atlasgs_ns.bench.step_counts import count_step, enable_compiled_kernel_events, phase


class PhaseClock:
    """Accumulates GPU-timeline (CUDA events) and host milliseconds per named phase."""

    def __init__(self, cuda: bool):
        self.cuda = cuda
        self.pending: List[tuple] = []
        self.gpu_ms: Dict[str, float] = defaultdict(float)
        self.cpu_ms: Dict[str, float] = defaultdict(float)
        self.active = False

    @contextlib.contextmanager
    def phase(self, name: str):
        if not self.active:
            yield
            return
        start_cpu = time.perf_counter()
        if self.cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
        try:
            with phase(name):  # step_counts' phase range: the launch counts use the same phases
                yield
        finally:
            if self.cuda:
                end.record()
                self.pending.append((name, start, end))
            self.cpu_ms[name] += (time.perf_counter() - start_cpu) * 1e3

    def flush(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            for name, start, end in self.pending:
                self.gpu_ms[name] += start.elapsed_time(end)
        self.pending.clear()



def wrap(owner, attr: str, clock: PhaseClock, name: Callable[..., str] | str) -> None:
    """Replaces owner.attr by a version timed under the phase `name` (or name(*args, **kwargs))."""
    original = getattr(owner, attr)

    def timed(*args, **kwargs):
        label = name(*args, **kwargs) if callable(name) else name
        with clock.phase(label):
            return original(*args, **kwargs)

    setattr(owner, attr, timed)


def raster_pass_name(*args, **kwargs) -> str:
    colors = args[2]
    if kwargs.get("distloss"):
        return "raster main (fwd)"
    return "raster median-id (fwd)" if colors.shape[-1] == 1 else "raster semantics (fwd)"


def instrument(trainer, clock: PhaseClock) -> None:
    import atlasgs_ns.model.atlasgs_model as model_module
    from atlasgs_ns.render import interface

    model = trainer.pipeline.model
    wrap(trainer.pipeline.datamanager, "next_train", clock, "data (next_train)")
    wrap(model_module, "frustum_anchor_mask", clock, "anchor selection")
    wrap(model_module, "decode_surfels", clock, "decode")
    wrap(model_module, "rasterize_surfels", clock, "rasterize (all passes, fwd)")
    try:
        import gsplat.cuda._wrapper as gw

        wrap(gw, "rasterize_to_pixels_2dgs", clock, raster_pass_name)
        wrap(gw, "fully_fused_projection_2dgs", clock, "project (fwd)")
        wrap(gw, "isect_tiles", clock, "tile binning (fwd)")
    except ImportError:
        pass
    wrap(interface, "finish_render", clock, "per-pixel finish (fwd)")
    wrap(model, "get_loss_dict", clock, "losses (fwd)")
    wrap(model, "get_metrics_dict", clock, "metrics")
    for callback in trainer.callbacks:  # the callbacks hold bound methods: wrap them where they are called
        wrap(callback, "func", clock, f"callback {getattr(callback.func, '__name__', 'other')}")
    wrap(trainer.optimizers, "optimizer_scaler_step_some", clock, "optimizer step")
    wrap(trainer.optimizers, "scheduler_step_all", clock, "scheduler step")
    wrap(trainer.optimizers, "zero_grad_some", clock, "zero grad")
    original_backward = torch.Tensor.backward

    def timed_backward(self, *args, **kwargs):
        with clock.phase("backward"):
            return original_backward(self, *args, **kwargs)

    torch.Tensor.backward = timed_backward


def run_steps(trainer, first: int, count: int, clock: PhaseClock | None = None) -> float:
    """Runs trainer iterations first .. first+count-1 with their callbacks; returns wall seconds."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.synchronize()
    start = time.perf_counter()
    for step in range(first, first + count):
        if clock is not None:
            clock.active = True
        for callback in trainer.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        trainer.train_iteration(step)
        for callback in trainer.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        if clock is not None:
            clock.flush()
    if cuda:
        torch.cuda.synchronize()
    return time.perf_counter() - start


@torch.no_grad()
def dump_surfels(pipeline, path: Path) -> int:
    from atlasgs_ns.model.anchor_field import decode_surfels, frustum_anchor_mask
    from atlasgs_ns.model.cameras import to_surfel_camera

    model = pipeline.model
    camera = pipeline.datamanager.train_dataset.cameras[0:1].to(model.device)
    cam = to_surfel_camera(camera)
    selected = frustum_anchor_mask(model.anchor_params["anchors"], cam.viewmat, cam.K, cam.width, cam.height,
                                   model.config.near_plane, model.config.frustum_margin)
    centre = camera.camera_to_worlds.reshape(3, 4)[:, 3]
    surfels = decode_surfels(model.anchor_params, model.decoders, centre, selected)
    data = dict(means=surfels.means, quats=surfels.quats, scales=surfels.scales, opacities=surfels.opacities,
                features=surfels.colors, detached_features=torch.softmax(surfels.semantic_logits, -1),
                viewmat=cam.viewmat, K=cam.K, width=cam.width, height=cam.height)
    torch.save({k: (v.detach().float().contiguous() if torch.is_tensor(v) else v) for k, v in data.items()}, path)
    return int(surfels.means.shape[0])


def profiler_table(trainer, first: int, count: int, rows: int) -> str:
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    with profile(activities=activities) as prof:
        run_steps(trainer, first, count)
    key = "self_cuda_time_total" if torch.cuda.is_available() else "self_cpu_time_total"
    return prof.key_averages().table(sort_by=key, row_limit=rows)


def main(argv: List[str] | None = None) -> None:
    from atlasgs_ns.bench.train_and_measure import setup_trainer, split_ns_train_args

    own, ns_train = split_ns_train_args(argv, __doc__)
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=600, help="ordinary training steps before measuring")
    ap.add_argument("--phase-steps", type=int, default=100)
    ap.add_argument("--profiler-steps", type=int, default=20)
    ap.add_argument("--profiler-rows", type=int, default=25)
    ap.add_argument("--fps-frames", type=int, default=60)
    ap.add_argument("--dump-surfels", type=Path, default=None)
    ap.add_argument("--count-steps", type=int, default=5,
                    help="steps over which kernel launches and host syncs are counted per phase (step_counts)")
    args = ap.parse_args(own)

    from atlasgs_ns.bench.render_speed import measure_fps

    enable_compiled_kernel_events()
    config, trainer = setup_trainer(ns_train, save_config=False)
    cuda = torch.cuda.is_available()

    plain_seconds = run_steps(trainer, 0, args.steps)
    step = args.steps
    clock = PhaseClock(cuda)
    instrument(trainer, clock)
    timed_seconds = run_steps(trainer, step, args.phase_steps, clock)
    step += args.phase_steps
    counted: Dict = {}
    if args.count_steps:  # same phases, timings of these (slowed) steps discarded
        timings = dict(clock.gpu_ms), dict(clock.cpu_ms)
        counted = count_step(lambda: run_steps(trainer, step, args.count_steps, clock), steps=args.count_steps,
                             cuda=cuda).as_dict()
        step += args.count_steps
        clock.gpu_ms, clock.cpu_ms = (defaultdict(float, t) for t in timings)
    clock.active = False
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    steady_seconds = run_steps(trainer, step, args.phase_steps)
    step += args.phase_steps
    peak = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
    table = profiler_table(trainer, step, args.profiler_steps, args.profiler_rows) if args.profiler_steps else ""
    step += args.profiler_steps
    fps = measure_fps(trainer.pipeline, args.fps_frames)
    dumped = dump_surfels(trainer.pipeline, args.dump_surfels) if args.dump_surfels else None

    model = trainer.pipeline.model
    n = args.phase_steps
    phases = {k: {"gpu_ms_per_step": round(clock.gpu_ms[k] / n, 3), "cpu_ms_per_step": round(v / n, 3)}
              for k, v in sorted(clock.cpu_ms.items(), key=lambda kv: -clock.gpu_ms.get(kv[0], kv[1]))}
    result = {
        "method": config.method_name,
        "device": torch.cuda.get_device_name() if cuda else "cpu",
        "first_steps": args.steps,
        "ms_per_step_first_steps": round(1e3 * plain_seconds / max(args.steps, 1), 2),
        "ms_per_step_steady": round(1e3 * steady_seconds / n, 2),
        "ms_per_step_instrumented": round(1e3 * timed_seconds / n, 2),
        "peak_gpu_memory_gib_steady": round(peak, 3) if peak is not None else None,
        "anchors": int(getattr(model, "num_anchors", 0)),
        "phases": phases,
        "launches_per_step": counted.get("launches_per_step"),
        "syncs_per_step": counted.get("syncs_per_step"),
        "counts": counted,
        **{f"render_{k}": v for k, v in fps.items()},
        "dumped_surfels": dumped,
    }
    from atlasgs_ns.eval.eval_mesh import write_json_atomic

    write_json_atomic(args.out, result, overwrite=True)
    print(f"{result['method']} on {result['device']}: {result['ms_per_step_steady']} ms/step steady "
          f"(first {args.steps} steps {result['ms_per_step_first_steps']} ms/step), {result['anchors']} anchors, "
          f"peak {result['peak_gpu_memory_gib_steady']} GiB, render {fps['fps']} FPS at {fps['resolution']}")
    print("| phase (nested phases overlap) | GPU ms/step | host ms/step |")
    print("|---|---|---|")
    for name, v in phases.items():
        print(f"| {name} | {v['gpu_ms_per_step']} | {v['cpu_ms_per_step']} |")
    if counted:
        print(f"kernel launches per step: {counted['launches_per_step']:g}, host syncs: {counted['syncs_per_step']:g}")
        print("| phase (innermost) | launches/step | syncs/step |")
        print("|---|---|---|")
        for name, v in counted["phases"].items():
            print(f"| {name} | {v['launches']:g} | {v['syncs']:g} |")
    if table:
        print(table)


if __name__ == "__main__":
    main()
