"""The trivial baseline a trained mesh must beat: every view's depth prior aligned to the SfM points that view sees
(scale and shift, `atlasgs_ns.data.prior_seeds.align_prior`), the aligned depths TSDF-fused, the mesh scored against
the scene's gt/mesh.ply by `atlasgs_ns.eval.eval_mesh`. Views whose prior cannot be aligned (too few points) are left
out. `--exact` fuses gt/depth/ instead (what the priors could give at best).

    python benchmarks/prior_tsdf_baseline.py --scene SCENE --out OUT_DIR [--voxel-size 0.02] [--exact]

Writes OUT_DIR/mesh.ply, OUT_DIR/metrics.json (eval_mesh's figures plus the views used) and prints the metrics.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract.sparse_model import read_colmap_model
from atlasgs_ns.data.prior_seeds import align_prior, sfm_references
from atlasgs_ns.eval.eval_mesh import EvalMeshArgs, run_eval_mesh
from atlasgs_ns.fusion import DepthFrame, fuse_tsdf, write_mesh


def aligned_frames(scene: Path, exact: bool = False) -> tuple[list, int]:
    """DepthFrames of the scene's views (aligned priors, or gt/depth with `exact`) and the number of views."""
    model = read_colmap_model(contract.find_sparse_dir(scene))
    meta = json.loads((scene / "scene.json").read_text()) if (scene / "scene.json").is_file() else {}
    kind = meta.get("depth_prior", "depth")
    priors = contract.list_map_files(scene / "depth_priors")
    row_of_id = {int(pid): i for i, pid in enumerate(model.point_ids)}
    frames = []
    for view in model.views:
        stem = Path(view.name).stem
        if exact:
            depth = np.load(scene / "gt" / "depth" / f"{stem}.npy")
        else:
            prior, valid = contract.read_depth_prior(priors[stem], (view.height, view.width))
            xy, z = sfm_references(view, model.points_xyz, row_of_id)
            alignment = align_prior(prior, valid, xy, z, kind, "sfm")
            if alignment is None:
                continue
            depth = np.where(valid, alignment.depth(prior, kind), 0.0)
        frames.append(DepthFrame(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), view.K, view.world_to_camera))
    return frames, len(model.views)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--voxel-size", type=float, default=0.02)
    ap.add_argument("--depth-trunc", type=float, default=6.0)
    ap.add_argument("--exact", action="store_true", help="fuse gt/depth/ instead of the aligned priors")
    args = ap.parse_args()
    frames, views = aligned_frames(args.scene, args.exact)
    if not frames:
        raise SystemExit(f"{args.scene}: no view's prior could be aligned to its SfM points")
    mesh = fuse_tsdf(frames, voxel_size=args.voxel_size, depth_trunc=args.depth_trunc, progress=False)
    args.out.mkdir(parents=True, exist_ok=True)
    write_mesh(args.out / "mesh.ply", mesh, overwrite=True)
    metrics = run_eval_mesh(EvalMeshArgs(pred=args.out / "mesh.ply", scene=args.scene))
    metrics = {**metrics, "views_fused": len(frames), "views": views, "voxel_size": args.voxel_size,
               "depth": "gt/depth" if args.exact else "depth priors aligned to the SfM points each view sees"}
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    print(json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
