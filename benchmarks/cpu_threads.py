"""Seconds per training step of `atlasgs-small` on the CPU for a given torch thread count.

    python benchmarks/cpu_threads.py --scene SCENE --threads 1 2 --steps 30 [--busy 1] [--out result.json]

Builds the preset's trainer the way ns-train does (nerfstudio's Trainer, no viewer), runs `--warmup`
steps, then times `--steps` steps of `Trainer.train_iteration` for each thread count. `--busy N` starts
N busy-loop processes (one core each) beside it for the whole measurement and stops them at the end:
this is the "shared machine" case. Prints one line per thread count and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Dict, List


def _spin(stop_after_s: float) -> None:
    end = time.monotonic() + stop_after_s
    while time.monotonic() < end:
        pass


def time_steps(scene: Path, threads: int, warmup: int, steps: int, out_dir: Path) -> Dict[str, float]:
    import torch

    from atlasgs_ns.configs.method_configs import build_trainer_config

    torch.set_num_threads(threads)
    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = scene
    config.output_dir = out_dir
    config.vis = "tensorboard"
    config.max_num_iterations = warmup + steps
    config.steps_per_save = 10**9
    config.set_timestamp()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        torch.set_num_threads(threads)  # the pipeline applied ATLASGS_CPU_THREADS; measure the count asked for
        times: List[float] = []
        for step in range(warmup + steps):
            start = time.perf_counter()
            trainer.pipeline.train()
            trainer.train_iteration(step)
            if step >= warmup:
                times.append(time.perf_counter() - start)
    return {"threads": threads, "steps": steps, "total_s": sum(times), "median_s": statistics.median(times),
            "max_s": max(times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes beside the measurement")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--work-dir", type=Path, default=Path("outputs/bench_cpu_threads"))
    args = ap.parse_args()

    spinners = [mp.Process(target=_spin, args=(3600.0,), daemon=True) for _ in range(args.busy)]
    for p in spinners:
        p.start()
    try:
        rows = []
        for threads in args.threads:
            row = time_steps(args.scene, threads, args.warmup, args.steps, args.work_dir)
            rows.append(row)
            print(f"threads {threads}: {row['steps']} steps in {row['total_s']:.1f} s "
                  f"(median {row['median_s']:.2f} s/step, max {row['max_s']:.2f} s), busy loops {args.busy}",
                  flush=True)
    finally:
        for p in spinners:
            p.terminate()
            p.join()
    result = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu_count": os.cpu_count(),
              "machine": platform.processor() or platform.machine(), "busy_loops": args.busy,
              "load_avg_1min_at_end": os.getloadavg()[0], "rows": rows}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
