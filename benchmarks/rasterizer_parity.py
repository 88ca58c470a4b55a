"""Parity of the gsplat (CUDA) and torch surfel-rasterizer backends.

Usage: python benchmarks/rasterizer_parity.py [--quick] [--surfels FILE.pt]
FILE.pt (optional): a dict with means [N,3], quats [N,4], scales [N,2], opacities [N], features [N,C],
viewmat [4,4], K [3,3], width, height (e.g. dumped from a trained model). Without it, only the
random scenes run. Prints one table; exits 1 if any relative error >= 1e-3 or gradient cosine <= 0.99.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from atlasgs_ns.render import RasterizerConfig, SurfelCamera, rasterize_surfels  # noqa: E402

REL_TOL, COS_TOL = 1e-3, 0.99
OUTPUTS = ["features", "alpha", "depth", "depth_median", "normals", "normals_from_depth", "distortion",
           "detached_features", "inverse_depth"]
INPUTS = ["means", "quats", "scales", "opacities", "features", "detached_features"]


def random_scene(n: int, width: int, height: int, seed: int, device) -> dict:
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    z = 2.0 + 3.0 * torch.rand(n, generator=g)
    xy = (torch.rand(n, 2, generator=g) - 0.5) * z[:, None] * torch.tensor([width / f, height / f])
    scene = dict(
        means=torch.cat([xy, z[:, None]], dim=1),
        quats=torch.randn(n, 4, generator=g),
        scales=0.02 + 0.08 * torch.rand(n, 2, generator=g),
        opacities=0.1 + 0.85 * torch.rand(n, generator=g),
        features=torch.rand(n, 3, generator=g),
        detached_features=torch.rand(n, 4, generator=g),
        viewmat=torch.eye(4), K=K, width=width, height=height,
    )
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items()}


def render(scene: dict, backend: str, weights: dict | None, **options):
    leaves = {k: scene[k].detach().clone().requires_grad_(True) for k in INPUTS}
    cam = SurfelCamera(scene["viewmat"], scene["K"], scene["width"], scene["height"])
    out = rasterize_surfels(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                            leaves["features"], cam, detached_features=leaves["detached_features"],
                            background=torch.full((leaves["features"].shape[1],), 0.3, device=scene["means"].device),
                            config=RasterizerConfig(backend=backend, **options))
    maps = {k: getattr(out, k).float() for k in OUTPUTS}
    if weights is None:
        g = torch.Generator(device="cpu").manual_seed(0)
        weights = {k: torch.rand(v.shape, generator=g).to(v.device) for k, v in maps.items()}
    loss = sum((maps[k] * weights[k]).sum() / maps[k].numel() for k in OUTPUTS)
    loss.backward()
    grads = {k: leaves[k].grad.detach().flatten() for k in INPUTS}
    grads["means2d (densify)"] = out.means2d.grad.detach().flatten()
    return {k: v.detach() for k, v in maps.items()}, grads, out.radii.detach(), weights


def compare(name: str, scene: dict, rows: list, semantic_pass: str = "separate") -> bool:
    ref, gref, rref, w = render(scene, "torch", None)
    got, ggot, rgot, _ = render(scene, "gsplat", w, semantic_pass=semantic_pass)
    if semantic_pass != "separate":
        name = f"{name} [{semantic_pass}]"
    ok = True
    radii_eq = (rref == rgot).float().mean().item()
    # Diagnostic only: integer screen radii are not an interface output (tiles only); float rounding at
    # integer boundaries: about 1 % of trained surfels differ on the H100 while every output agrees within 1e-3.
    rows.append((name, "radii (fraction equal, info)", f"{radii_eq:.6f}", "", "info"))
    for k in OUTPUTS:
        a, b = got[k], ref[k]
        rel = ((a - b).norm() / b.norm().clamp_min(1e-12)).item()
        frac = ((a - b).abs() > 1e-3 * b.abs().max().clamp_min(1e-12)).float().mean().item()
        good = rel < REL_TOL
        ok &= good
        rows.append((name, k, f"{rel:.2e}", f"{frac:.2e}", "ok" if good else "FAIL"))
    for k in gref:
        a, b = ggot[k], gref[k]
        cos = torch.nn.functional.cosine_similarity(a[None].double(), b[None].double()).item()
        good = cos > COS_TOL
        ok &= good
        rows.append((name, f"grad {k}", f"{cos:.6f}", "", "ok" if good else "FAIL"))
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one small random scene")
    ap.add_argument("--surfels", type=Path, help="optional .pt dict of trained surfels and a camera")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("rasterizer_parity: needs a CUDA device (gsplat backend)", file=sys.stderr)
        return 2
    dev = torch.device("cuda")
    cases = [("random 2k 128x96", random_scene(2000, 128, 96, 0, dev))]
    if not args.quick:
        cases += [("random 20k 320x240", random_scene(20000, 320, 240, 1, dev)),
                  ("random 200 64x48", random_scene(200, 64, 48, 2, dev))]
    if args.surfels is not None:
        data = torch.load(args.surfels, map_location=dev)
        data.setdefault("detached_features", torch.rand(data["means"].shape[0], 4, device=dev))
        cases.append((f"trained {args.surfels.name}", data))
    rows, ok = [], True
    for name, scene in cases:
        ok &= compare(name, scene, rows)
    ok &= compare(cases[-1][0], cases[-1][1], rows, semantic_pass="merged")
    print(f"device: {torch.cuda.get_device_name(0)}; torch backend float32 on the same device as reference")
    print("| scene | quantity | rel. L2 error / grad cosine | frac. pixels off >1e-3*max | status |")
    print("|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print("PARITY OK" if ok else "PARITY FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
