"""Kernel launches of the training-step math with and without `rasterizer.compile` (CPU or GPU).

    python benchmarks/compiled_ops.py [--anchors 3000] [--height 480 --width 640] [--device cpu]

For each compiled function (frustum selection, decoding, main-pass preparation, per-pixel finish, the two
structure terms) one forward + backward runs eagerly and compiled (after a warm-up call that compiles), under
torch.profiler; the table counts the launches of each as atlasgs_ns.bench.step_counts does (generated kernels and
leaf computing aten operators on the CPU, the CUDA runtime's launches on a GPU; the host launching them bounds a
training step: BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
from typing import Callable, Dict, Tuple

import torch
import torch.nn.functional as F

from atlasgs_ns.bench.step_counts import count_step, enable_compiled_kernel_events
from atlasgs_ns.render.compiled import compiled
from atlasgs_ns.model.anchor_field import _in_frustum, decode_packed, init_anchor_params
from atlasgs_ns.model.decoders import SurfelDecoders
from atlasgs_ns.model.structure import structure_2d_total, structure_3d_total
from atlasgs_ns.render.gsplat_backend import main_pass_inputs
from atlasgs_ns.render.interface import finish_pixels


def count_launches(run: Callable[[], None]) -> int:
    return int(count_step(run, cuda=torch.cuda.is_available()).launches_per_step())


def cases(anchors: int, height: int, width: int, device: str) -> Dict[str, Tuple[Callable, bool, Callable]]:
    """name -> (function, dynamic, run(fn) doing one forward + backward)."""
    g = torch.Generator().manual_seed(0)
    k = 10
    xyz = torch.rand(anchors, 3, generator=g) * 4 + torch.tensor([-2.0, -2.0, 1.0])
    params = {n: p.to(device) for n, p in init_anchor_params(xyz, 0.05, 32, 32, k).items()}
    decoders = SurfelDecoders(32, 32, k, 32).to(device)
    viewmat = torch.eye(4, device=device)
    K = torch.tensor([[500.0, 0, width / 2], [0, 500.0, height / 2], [0, 0, 1]], device=device)
    ids = torch.arange(anchors, device=device)
    n = anchors * k // 2

    def leaf(*shape, scale=1.0, offset=0.0):
        return (torch.rand(shape, generator=g) * scale + offset).to(device).requires_grad_()

    T, densify, colors, depths = leaf(n, 3, 3), torch.zeros(n, 2, device=device, requires_grad=True), leaf(n, 3), leaf(n, offset=1)
    semantics = leaf(n, 4)
    alpha, coeffs, rgb = leaf(height, width, 1), leaf(height, width, 3, scale=0.3), leaf(height, width, 3)
    gravity, floor, ceiling = leaf(3, offset=0.5), leaf(), leaf(offset=-3)
    means, quats, probs = leaf(n, 3), leaf(n, 4), torch.softmax(torch.rand(n, 4, generator=g), -1).to(device)
    normals = F.normalize(torch.rand(height, width, 3, generator=g), dim=-1).to(device).requires_grad_()
    pixel_probs = torch.rand(height, width, 4, generator=g).to(device)
    background = torch.rand(3, generator=g).to(device)
    rotation = torch.eye(3, device=device)
    return {
        "frustum selection (fwd)": (_in_frustum, True, lambda f: f(params["anchors"], viewmat, K, float(width),
                                                                   float(height), 0.01, 0.15)),
        "decode": (decode_packed, True, lambda f: f(params["anchors"], params["geometry_features"],
                                                    params["semantic_features"], params["offsets"], params["scaling"],
                                                    decoders, ids, torch.zeros(3, device=device)).sum().backward()),
        "main-pass preparation": (main_pass_inputs, True,
                                  lambda f: sum(x.sum() for x in f(T, densify, colors, depths, semantics)).backward()),
        "per-pixel finish": (finish_pixels, False,
                             lambda f: sum(x.sum() for x in f(alpha, coeffs, rgb, background, K, True)).backward()),
        "structure L_3D": (structure_3d_total, True,
                           lambda f: f(gravity, floor, ceiling, means, quats, probs, 1.0).backward()),
        "structure L_2D": (structure_2d_total, False,
                           lambda f: f(gravity, rotation, normals, pixel_probs).backward()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--anchors", type=int, default=3000)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    enable_compiled_kernel_events()
    print(f"kernel launches per forward + backward, {args.anchors} anchors (K=10), {args.width}x{args.height}, "
          f"{args.device}")
    print("| function | eager | compiled |")
    print("|---|---|---|")
    totals = [0, 0]
    for name, (fn, dynamic, run) in cases(args.anchors, args.height, args.width, args.device).items():
        fused = compiled(fn, dynamic)
        run(fused)  # compiles
        counts = [count_launches(lambda: run(fn)), count_launches(lambda: run(fused))]
        totals = [t + c for t, c in zip(totals, counts)]
        print(f"| {name} | {counts[0]} | {counts[1]} |")
    print(f"| total | {totals[0]} | {totals[1]} |")


if __name__ == "__main__":
    main()
