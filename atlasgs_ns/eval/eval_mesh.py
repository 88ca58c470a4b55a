"""`atlasgs-eval-mesh`: mesh metrics of a predicted mesh against a scene's gt/mesh.ply.

Cameras come from SCENE/sparse/0 (or SCENE/colmap/sparse/0) through the project's COLMAP reader; PINHOLE and
SIMPLE_PINHOLE only. Prints a table and optionally writes the metrics as JSON (atomically,
never replacing an existing file unless --overwrite).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np

from atlasgs_ns.eval.depth_render import PinholeCamera
from atlasgs_ns.file_modes import use_umask
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.mesh_io import MeshFileError, read_mesh


class EvalInputError(ValueError):
    """Bad input to the evaluator; the message names the file or folder."""


@dataclass
class EvalMeshArgs:
    """Evaluate a reconstructed mesh against the scene's ground-truth mesh (Acc/Comp/CD in cm, Prec/Recall/F1 in %)."""

    pred: Path
    """Predicted mesh (.ply), in the frame and units of the scene's sparse/0."""
    scene: Path
    """Scene folder holding gt/mesh.ply and sparse/0 (or colmap/sparse/0)."""
    threshold: float = 0.05
    """Distance threshold for precision/recall, metres."""
    output: Optional[Path] = None
    """Write the metrics here as JSON."""
    overwrite: bool = False
    """Allow replacing an existing --output file."""
    n_samples: int = 200_000
    """Points sampled on each mesh before culling."""
    seed: int = 0
    backend: Literal["auto", "open3d", "torch"] = "auto"
    """auto: open3d ray casting if available (else torch), torch NN on CUDA, else scipy cKDTree."""
    device: str = "auto"


def find_sparse_dir(scene: Path) -> Path:
    for rel in ("sparse/0", "colmap/sparse/0"):
        cand = scene / rel
        if cand.is_dir():
            return cand
    raise EvalInputError(f"{scene}: no COLMAP model found (looked for {scene / 'sparse/0'} and {scene / 'colmap/sparse/0'})")


def load_colmap_cameras(sparse_dir: Path) -> list[PinholeCamera]:
    """One PinholeCamera per registered image of the COLMAP model, sorted by image name.

    Uses the project's COLMAP reader (nerfstudio's parser), so it works where pycolmap is missing.
    """
    from atlasgs_ns.data.colmap_model import read_colmap_model
    from atlasgs_ns.data.contract import SceneDataError

    try:
        model = read_colmap_model(sparse_dir)
    except SceneDataError as exc:
        raise EvalInputError(str(exc)) from exc
    return [PinholeCamera(v.K, v.world_to_camera, v.width, v.height) for v in sorted(model.views, key=lambda v: v.name)]


def load_nonempty_mesh(path: Path, role: str) -> TriangleMesh:
    mesh = read_mesh(path)
    if mesh.is_empty():
        raise MeshFileError(f"{path}: {role} mesh has no faces ({mesh.num_vertices} vertices)")
    return mesh


def write_json_atomic(path: Path, data: dict, overwrite: bool = False) -> None:
    if path.exists() and not overwrite:
        raise EvalInputError(f"{path}: output exists; pass --overwrite to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        use_umask(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def run_eval_mesh(args: EvalMeshArgs) -> dict:
    """Load inputs, evaluate, write JSON; raises EvalInputError / MeshFileError naming the file."""
    from atlasgs_ns.eval.mesh_metrics import evaluate_mesh

    scene = Path(args.scene)
    if not scene.is_dir():
        raise EvalInputError(f"{scene}: scene folder not found")
    gt_path = scene / "gt" / "mesh.ply"
    if not gt_path.is_file():
        raise EvalInputError(f"{gt_path}: ground-truth mesh not found; this scene cannot be evaluated")
    if args.output is not None and Path(args.output).exists() and not args.overwrite:
        raise EvalInputError(f"{args.output}: output exists; pass --overwrite to replace it")
    pred = load_nonempty_mesh(Path(args.pred), "predicted")
    gt = load_nonempty_mesh(gt_path, "ground-truth")
    cameras = load_colmap_cameras(find_sparse_dir(scene))
    try:
        metrics = evaluate_mesh(
            pred, gt, cameras, threshold=args.threshold, n_samples=args.n_samples, seed=args.seed,
            backend=args.backend, device=args.device,
        )
    except ValueError as exc:
        raise EvalInputError(f"{args.pred} vs {gt_path}: {exc}") from exc
    metrics.update({"pred": str(args.pred), "gt": str(gt_path), "n_cameras": len(cameras)})
    if args.output is not None:
        write_json_atomic(Path(args.output), metrics, overwrite=args.overwrite)
    return metrics


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    import tyro

    from atlasgs_ns.eval.mesh_metrics import format_metrics_table

    args = tyro.cli(EvalMeshArgs, args=argv)
    try:
        metrics = run_eval_mesh(args)
    except (EvalInputError, MeshFileError) as exc:
        print(f"atlasgs-eval-mesh: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc
    print(format_metrics_table(metrics))
    print(f"({metrics['n_pred_points']} pred / {metrics['n_gt_points']} GT points kept, "
          f"{metrics['n_cameras']} cameras, threshold {metrics['threshold_m']} m)")
    if args.output is not None:
        print(f"wrote {args.output}")


if __name__ == "__main__":
    entrypoint()
