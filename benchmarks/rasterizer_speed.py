"""Forward and forward+backward time of the surfel rasterizer backends at several sizes.

Usage: python benchmarks/rasterizer_speed.py [--device cpu|cuda] [--backends torch,gsplat] [--repeats 3]
    [--threads T] [--composite fused|autograd] [--max-n N]
Prints a table: backend, resolution, N, fwd ms and fwd+bwd ms as "best / median" of the repeats
(after one warm-up), device. --composite picks the torch backend's compositor (autograd = the slow
reference path). On a shared CPU, --threads 1 is often faster than oversubscribed cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from atlasgs_ns.render import RasterizerConfig, SurfelCamera, rasterize_surfels  # noqa: E402
from rasterizer_parity import random_scene  # noqa: E402

SIZES = [(160, 120, 3000), (160, 120, 30000), (320, 240, 30000), (640, 480, 100000)]


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def time_once(scene, backend, backward: bool, options: dict) -> float:
    leaves = {k: scene[k].detach().clone().requires_grad_(backward)
              for k in ["means", "quats", "scales", "opacities", "features"]}
    cam = SurfelCamera(scene["viewmat"], scene["K"], scene["width"], scene["height"])
    dev = scene["means"].device
    sync(dev)
    t0 = time.perf_counter()
    with torch.set_grad_enabled(backward):
        out = rasterize_surfels(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                                leaves["features"], cam, config=RasterizerConfig(backend=backend, **options))
        if backward:
            loss = out.features.sum() + out.depth.sum() + out.normals.sum() + out.distortion.sum() \
                + out.normals_from_depth.sum() + out.depth_median.sum()
            loss.backward()
    sync(dev)
    return (time.perf_counter() - t0) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--backends", default=None, help="comma list; default torch (+gsplat on cuda)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-n", type=int, default=10**9, help="skip sizes with more surfels")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (CPU)")
    ap.add_argument("--composite", default="fused", choices=["fused", "autograd"], help="torch compositor")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    backends = args.backends.split(",") if args.backends else (["torch", "gsplat"] if dev.type == "cuda" else ["torch"])
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    print("| backend | resolution | N | fwd ms (best / median) | fwd+bwd ms (best / median) | device |")
    print("|---|---|---|---|---|---|")
    for w, h, n in SIZES:
        if n > args.max_n:
            continue
        scene = random_scene(n, w, h, 0, dev)
        for b in backends:
            opts = {"composite": args.composite} if b == "torch" else {}
            label = f"torch ({args.composite})" if b == "torch" else b
            time_once(scene, b, True, opts)  # warm-up
            fwd = [time_once(scene, b, False, opts) for _ in range(args.repeats)]
            both = [time_once(scene, b, True, opts) for _ in range(args.repeats)]
            cell = lambda t: f"{min(t):.0f} / {statistics.median(t):.0f}"
            print(f"| {label} | {w}x{h} | {n} | {cell(fwd)} | {cell(both)} | {name} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
