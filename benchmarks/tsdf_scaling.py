"""Memory and time of the block-sparse torch TSDF against voxel size and bounding-box size.

Scene: an L-shaped room (7 x 7 m outline, arms 3.5 m wide, 2.8 m high, three furniture boxes) with its
world rotated so that no axis is vertical, exact depth rendered from the ground-truth mesh. Or, with
--scene, the gt/depth maps, images and poses of a scene written by `atlasgs-make-scene`.

Each configuration runs in a fresh subprocess, so its peak memory is its own: peak RSS (ru_maxrss) on
the CPU, torch.cuda.max_memory_allocated on CUDA, both also given above the process's baseline after
the frames were loaded. "box x k" adds two 4 x 4 pixel floaters (each seen by one extra small view) at
opposite corners of a box k times the room's box per axis: the same surface, a k^3 larger bounding box.
"dense voxels" is the grid the dense backend this replaces would have needed over that box. Times are wall
seconds and, in brackets, the process's CPU seconds (what a shared machine's load does not inflate).

    python benchmarks/tsdf_scaling.py --threads 1 --json benchmarks/results/2026-12-16_tsdf_scaling_cpu.json
    python benchmarks/tsdf_scaling.py --device cuda --scene SCENE --voxels 0.01 --box-factors 1
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from atlasgs_ns.fusion.frames import DepthFrame  # noqa: E402

ROOM_OUTLINE = np.array([[0.0, 0.0], [7.0, 0.0], [7.0, 3.5], [3.5, 3.5], [3.5, 7.0], [0.0, 7.0]])  # CCW
ROOM_HEIGHT = 2.8
ROOM_ROTATION_DEG = (38.0, -52.0, 24.0)


def l_room_mesh():
    """Canonical-frame (z up) L-shaped room: inward walls, floor and ceiling of the two arms, three boxes."""
    from atlasgs_ns.synth.layout import tessellate_convex_polygon, tessellate_rectangle
    from atlasgs_ns.fusion.mesh import TriangleMesh, concatenate_meshes
    from atlasgs_ns.fusion.primitives import box_mesh

    parts = []
    up = np.array([0.0, 0.0, ROOM_HEIGHT])
    for i in range(len(ROOM_OUTLINE)):
        a, b = (np.array([*ROOM_OUTLINE[j], 0.0]) for j in (i, (i + 1) % len(ROOM_OUTLINE)))
        parts.append(TriangleMesh(*tessellate_rectangle(a, up, b - a, 0.5)))  # normal up x (b - a): inward
    for arm in (np.array([[0, 0], [7, 0], [7, 3.5], [0, 3.5]]), np.array([[0, 3.5], [3.5, 3.5], [3.5, 7], [0, 7]])):
        pts, tris = tessellate_convex_polygon(arm.astype(float), 0.5)
        parts.append(TriangleMesh(np.c_[pts, np.zeros(len(pts))], tris))  # floor, normal +z
        parts.append(TriangleMesh(np.c_[pts, np.full(len(pts), ROOM_HEIGHT)], tris[:, ::-1]))  # ceiling, -z
    boxes = (([0.3, 0.3, 0], [1.5, 0.9, 0.8]), ([5.5, 2.6, 0], [6.7, 3.2, 0.45]), ([0.3, 5.0, 0], [0.9, 6.6, 1.9]))
    for lo, hi in boxes:
        parts.append(box_mesh(lo, hi, cell=0.25))
    return concatenate_meshes(parts)


def l_room_frames(num_views: int, width: int, height: int, seed: int = 0):
    """Exact depth (and a position-coded colour) of the rotated L-room from cameras along both arms:
    (frames, cameras, world-frame ground-truth mesh)."""
    from atlasgs_ns.synth.cameras import intrinsics, look_at
    from atlasgs_ns.synth.world import WorldTransform
    from atlasgs_ns.eval.depth_render import PinholeCamera, render_depth
    from atlasgs_ns.fusion.mesh import TriangleMesh

    rng = np.random.default_rng(seed)
    world = WorldTransform.from_euler_deg(ROOM_ROTATION_DEG, translation=(1.3, -0.7, 2.1))
    canonical = l_room_mesh()
    mesh = TriangleMesh(world.apply(canonical.vertices), canonical.faces)
    K = intrinsics(width, height, 70.0)
    path = np.array([[0.9, 1.75], [6.1, 1.75], [1.75, 1.75], [1.75, 6.1]])  # two segments: the arms' mid-lines
    cams = []
    for i in range(num_views):
        seg = 2 * (i % 2)
        eye2 = path[seg] + rng.uniform(0, 1) * (path[seg + 1] - path[seg])
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.45, 0.45)
        eye = np.array([*eye2, rng.uniform(1.2, 1.8)])
        target = eye + np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        cam_to_world = world.matrix @ look_at(eye, target, rng.uniform(-0.05, 0.05))
        cams.append(PinholeCamera(K, np.linalg.inv(cam_to_world), width, height))
    depths = render_depth(mesh, cams, backend="torch", device="cpu")
    frames = []
    for d, cam in zip(depths, cams):
        frame = DepthFrame(d, cam.K, cam.viewmat)
        pts = frame.backproject(100.0)
        rgb = np.zeros((height, width, 3), np.float32)
        rgb[frame.clean_depth(100.0) > 0] = (np.sin(pts * 3.0) * 0.5 + 0.5).astype(np.float32)
        frames.append(DepthFrame(d, cam.K, cam.viewmat, rgb))
    return frames, cams, mesh


def open3d_check(frames, cams, gt, voxel: float, depth_trunc: float) -> list[dict]:
    """Both backends at one voxel size, scored against the ground-truth mesh (atlasgs-eval-mesh's metrics)."""
    from atlasgs_ns.eval.mesh_metrics import evaluate_mesh
    from atlasgs_ns.fusion.fuse import fuse_tsdf

    rows = []
    for backend in ("open3d", "torch"):
        t = time.perf_counter()
        mesh = fuse_tsdf(frames, voxel_size=voxel, depth_trunc=depth_trunc, backend=backend, device="cpu",
                         progress=False)
        seconds = time.perf_counter() - t
        m = evaluate_mesh(mesh, gt, cams, n_samples=200_000, backend="auto", device="cpu")
        rows.append({"backend": backend, "voxel_m": voxel, "faces": mesh.num_faces, "seconds": round(seconds, 1),
                     **{k: round(float(m[k]), 3) for k in ("Acc", "Comp", "CD", "F1")}})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def scene_frames(scene: Path) -> list[DepthFrame]:
    """gt/depth, images and sparse/0 poses of a synthetic scene."""
    from PIL import Image

    from atlasgs_ns.data.contract.sparse_model import read_colmap_model

    frames = []
    for view in sorted(read_colmap_model(scene / "sparse/0").views, key=lambda v: v.name):
        stem = Path(view.name).stem
        depth = np.load(scene / "gt/depth" / f"{stem}.npy")
        rgb = np.asarray(Image.open(scene / "images" / view.name).convert("RGB"), dtype=np.float32) / 255.0
        frames.append(DepthFrame(depth, view.K, view.world_to_camera, rgb))
    return frames


def floater_frames(frames: list[DepthFrame], factor: float, depth_trunc: float) -> list[DepthFrame]:
    """Two small views, each seeing a 4 x 4 pixel patch 1 m away at a corner of the room's box scaled by factor."""
    from atlasgs_ns.fusion.primitives import look_at_viewmat
    from atlasgs_ns.fusion.tsdf_torch import fused_bounds

    if factor <= 1.0:
        return []
    lo, hi = fused_bounds(frames, depth_trunc, pad=0.0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * factor
    K = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    out = []
    for corner in (centre - half, centre + half):
        depth = np.zeros((32, 32), np.float32)
        depth[14:18, 14:18] = 1.0
        eye = corner + (centre - corner) / np.linalg.norm(centre - corner)  # 1 m inside, looking out at the corner
        viewmat = look_at_viewmat(eye, corner, up=(0.3, 0.5, 0.8))
        rgb = np.full((32, 32, 3), 0.5, np.float32)
        out.append(DepthFrame(depth, K, viewmat, rgb))
    return out


def dense_voxels(frames: list[DepthFrame], voxel: float, sdf_trunc: float, depth_trunc: float) -> int:
    from atlasgs_ns.fusion.tsdf_torch import fused_bounds

    lo, hi = fused_bounds(frames, depth_trunc, pad=sdf_trunc + voxel)
    return int(np.prod(np.ceil((hi - lo) / voxel) + 1))


def run_worker(args) -> None:
    import torch

    from atlasgs_ns.fusion.tsdf_torch import build_block_volume, volume_mesh

    torch.set_num_threads(args.threads)
    data = np.load(args.worker, allow_pickle=False)
    frames = [DepthFrame(data[f"depth{i}"], data[f"K{i}"], data[f"viewmat{i}"], data[f"rgb{i}"])
              for i in range(int(data["n"]))]
    frames += floater_frames(frames, args.box_factor, args.depth_trunc)
    dev = torch.device(args.device)
    sdf_trunc = 5.0 * args.voxel
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats(dev)
        base_dev = torch.cuda.memory_allocated(dev)
    t0, c0 = time.perf_counter(), time.process_time()
    volume = build_block_volume(frames, args.voxel, sdf_trunc, args.depth_trunc, device=dev, progress=False)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t1, c1 = time.perf_counter(), time.process_time()
    mesh = volume_mesh(volume)
    t2, c2 = time.perf_counter(), time.process_time()
    result = {
        "voxel_m": args.voxel, "box_factor": args.box_factor, "views": len(frames), "device": str(dev),
        "blocks": volume.num_blocks, "allocated_voxels": volume.num_blocks * volume.block_size**3,
        "dense_voxels": dense_voxels(frames, args.voxel, sdf_trunc, args.depth_trunc),
        "faces": mesh.num_faces, "fuse_s": round(t1 - t0, 2), "extract_s": round(t2 - t1, 2),
        "total_s": round(t2 - t0, 2), "fuse_cpu_s": round(c1 - c0, 2), "extract_cpu_s": round(c2 - c1, 2),
        "total_cpu_s": round(c2 - c0, 2),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9, 3),
        "baseline_rss_gb": round(base_rss / 1e9, 3),
    }
    if dev.type == "cuda":
        result["peak_cuda_gb"] = round((torch.cuda.max_memory_allocated(dev) - base_dev) / 1e9, 3)
        result["gpu"] = torch.cuda.get_device_name(dev)
    print("RESULT " + json.dumps(result), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (CPU)")
    parser.add_argument("--voxels", type=float, nargs="+", default=[0.02, 0.01, 0.005])
    parser.add_argument("--box-factors", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                        help="box scalings, run at --box-voxel")
    parser.add_argument("--box-voxel", type=float, default=0.01)
    parser.add_argument("--views", type=int, default=60)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--depth-trunc", type=float, default=8.0)
    parser.add_argument("--scene", type=Path, default=None, help="fuse this synthetic scene's gt/depth instead")
    parser.add_argument("--open3d-check", type=float, default=None, metavar="VOXEL",
                        help="also fuse the L-room with open3d and torch at this voxel size and score both against "
                        "its ground-truth mesh")
    parser.add_argument("--json", type=Path, default=None, help="write the raw results here (never overwritten)")
    parser.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--voxel", type=float, default=0.01, help=argparse.SUPPRESS)
    parser.add_argument("--box-factor", type=float, default=1.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        run_worker(args)
        return
    if args.json is not None and args.json.exists():
        raise SystemExit(f"{args.json}: exists; choose another --json path")
    if args.scene is not None and not (args.scene / "gt/depth").is_dir():
        raise SystemExit(f"{args.scene}: no gt/depth folder (write the scene with atlasgs-make-scene)")
    t = time.perf_counter()
    if args.scene:
        frames, cams, gt = scene_frames(args.scene), None, None
    else:
        frames, cams, gt = l_room_frames(args.views, args.width, args.height)
    source = str(args.scene) if args.scene else (f"rotated L-room {ROOM_OUTLINE[:, 0].max():g}x"
                                                  f"{ROOM_OUTLINE[:, 1].max():g}x{ROOM_HEIGHT:g} m, "
                                                  f"rotation {ROOM_ROTATION_DEG} deg")
    print(f"{len(frames)} frames of {source} ({time.perf_counter() - t:.1f} s)", flush=True)
    configs = [(v, 1.0) for v in args.voxels] + [(args.box_voxel, k) for k in args.box_factors
                                                  if (args.box_voxel, k) not in [(v, 1.0) for v in args.voxels]]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npz"
        arrays = {"n": np.array(len(frames))}
        for i, f in enumerate(frames):
            arrays.update({f"depth{i}": f.depth, f"K{i}": f.K, f"viewmat{i}": f.viewmat, f"rgb{i}": f.rgb})
        np.savez(path, **arrays)
        for voxel, factor in configs:
            cmd = [sys.executable, __file__, "--worker", str(path), "--voxel", str(voxel), "--box-factor", str(factor),
                   "--device", args.device, "--threads", str(args.threads), "--depth-trunc", str(args.depth_trunc)]
            env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode != 0 or not lines:
                print(f"voxel {voxel} box x{factor:g} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
                continue
            res = json.loads(lines[-1][len("RESULT "):])
            results.append(res)
            print(json.dumps(res), flush=True)
    header = ("| voxel | box | views | blocks | allocated voxels | dense voxels | faces | fuse s (CPU s) | "
              "extract s (CPU s) | total s (CPU s) | peak RSS GB (baseline) |"
              + (" peak CUDA GB |" if args.device.startswith("cuda") else ""))
    print("\n" + header)
    print("|" + "---|" * (header.count("|") - 1))
    for r in results:
        row = (f"| {r['voxel_m'] * 100:g} cm | x{r['box_factor']:g} | {r['views']} | {r['blocks']:,} | "
               f"{r['allocated_voxels']:.3g} | {r['dense_voxels']:.3g} | {r['faces']:,} | "
               f"{r['fuse_s']} ({r['fuse_cpu_s']}) | {r['extract_s']} ({r['extract_cpu_s']}) | "
               f"{r['total_s']} ({r['total_cpu_s']}) | {r['peak_rss_gb']} ({r['baseline_rss_gb']}) |")
        if "peak_cuda_gb" in r:
            row += f" {r['peak_cuda_gb']} |"
        print(row)
    check = None
    if args.open3d_check is not None and gt is not None:
        check = open3d_check(frames, cams, gt, args.open3d_check, args.depth_trunc)
        print("\n| backend | voxel | faces | s | Acc cm | Comp cm | CD cm | F1 % |\n|---|---|---|---|---|---|---|---|")
        for r in check:
            print(f"| {r['backend']} | {r['voxel_m'] * 100:g} cm | {r['faces']:,} | {r['seconds']} | {r['Acc']} | "
                  f"{r['Comp']} | {r['CD']} | {r['F1']} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        info = {"source": source, "device": args.device, "threads": args.threads, "cpu_count": os.cpu_count(),
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "results": results,
                "open3d_check": check}
        tmp_json = args.json.with_name(f".{args.json.name}.tmp")
        tmp_json.write_text(json.dumps(info, indent=2) + "\n")
        os.replace(tmp_json, args.json)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
