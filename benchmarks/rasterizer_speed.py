"""Forward and forward+backward time of the surfel rasterizer backends at several sizes.

Usage: python benchmarks/rasterizer_speed.py [--device cpu|cuda] [--backends torch,gsplat] [--repeats 3]
Prints a table: backend, resolution, N, fwd ms, fwd+bwd ms, device (median of repeats after a warm-up).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from atlasgs_ns.render import SurfelCamera, rasterize_surfels  # noqa: E402
from rasterizer_parity import random_scene  # noqa: E402

SIZES = [(160, 120, 3000), (160, 120, 30000), (320, 240, 30000), (640, 480, 100000)]


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def time_once(scene, backend, backward: bool) -> float:
    leaves = {k: scene[k].detach().clone().requires_grad_(backward)
              for k in ["means", "quats", "scales", "opacities", "features"]}
    cam = SurfelCamera(scene["viewmat"], scene["K"], scene["width"], scene["height"])
    dev = scene["means"].device
    sync(dev)
    t0 = time.perf_counter()
    with torch.set_grad_enabled(backward):
        out = rasterize_surfels(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                                leaves["features"], cam, backend=backend)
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
    args = ap.parse_args()
    dev = torch.device(args.device)
    backends = args.backends.split(",") if args.backends else (["torch", "gsplat"] if dev.type == "cuda" else ["torch"])
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    print("| backend | resolution | N | fwd ms | fwd+bwd ms | device |")
    print("|---|---|---|---|---|---|")
    for w, h, n in SIZES:
        if n > args.max_n:
            continue
        scene = random_scene(n, w, h, 0, dev)
        for b in backends:
            time_once(scene, b, True)  # warm-up
            fwd = statistics.median(time_once(scene, b, False) for _ in range(args.repeats))
            both = statistics.median(time_once(scene, b, True) for _ in range(args.repeats))
            print(f"| {b} | {w}x{h} | {n} | {fwd:.1f} | {both:.1f} | {name} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
