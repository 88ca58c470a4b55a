"""`atlasgs-eval-mesh`: mesh metrics of a predicted mesh against a scene's gt/mesh.ply.

Cameras come from SCENE/sparse/0 (or SCENE/colmap/sparse/0) through the project's COLMAP reader; PINHOLE and
SIMPLE_PINHOLE only. Prints a table and optionally writes the metrics as JSON (atomically,
never replacing an existing file unless --overwrite).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

from atlasgs_ns.eval.depth_render import PinholeCamera
from atlasgs_ns.eval.scale import EvalScale, eval_scale
from atlasgs_ns.file_modes import replace_atomically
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
    threshold: Optional[float] = None
    """Distance threshold for precision/recall, metres. Default by the scene kind (scene.json "kind"):
    indoor 0.05, urban 0.25 (atlasgs_ns/eval/scale.py)."""
    output: Optional[Path] = None
    """Write the metrics here as JSON."""
    overwrite: bool = False
    """Allow replacing an existing --output file."""
    n_samples: Optional[int] = None
    """Points sampled on each mesh before culling. Default by the scene kind: indoor 200,000, urban 2,000,000."""
    max_depth: Optional[float] = None
    """Samples farther than this (metres) from every camera are not scored ('inf': no limit). Default by the
    scene kind: indoor no limit, urban the 95th percentile of the GT depth the cameras see."""
    seed: int = 0
    backend: Literal["auto", "open3d", "torch"] = "auto"
    """auto: open3d ray casting if available (else torch), torch NN on CUDA, else scipy cKDTree."""
    device: str = "auto"


def find_sparse_dir(scene: Path) -> Path:
    """The scene contract's COLMAP model folder (sparse/0, else colmap/sparse/0, complete), as an EvalInputError."""
    from atlasgs_ns.data.contract import SceneDataError, find_sparse_dir as contract_sparse_dir

    try:
        return contract_sparse_dir(scene)
    except SceneDataError as exc:
        raise EvalInputError(str(exc)) from exc


def load_colmap_cameras(sparse_dir: Path) -> list[PinholeCamera]:
    """One PinholeCamera per registered image of the COLMAP model, sorted by image name.

    Uses the project's COLMAP reader, which falls back to nerfstudio's parser where pycolmap is missing.
    """
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.contract import SceneDataError

    try:
        model = read_colmap_model(sparse_dir, need_points=False)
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
    replace_atomically(path, (json.dumps(data, indent=2) + "\n").encode("utf-8"))


def resolve_eval_scale(args: EvalMeshArgs, scene: Path) -> tuple[str, EvalScale]:
    """(scene kind, settings): the kind's defaults (atlasgs_ns/eval/scale.py) with the explicit options on top;
    EvalInputError for a bad scene.json or non-positive options."""
    from atlasgs_ns.data.contract import SceneDataError, read_scene_json

    for name, value in (("--threshold", args.threshold), ("--n-samples", args.n_samples),
                        ("--max-depth", args.max_depth)):
        if value is not None and not value > 0:
            raise EvalInputError(f"{name} must be positive, got {value}")
    try:
        kind = read_scene_json(scene).kind  # no scene.json or no "kind": indoor
    except SceneDataError as exc:
        raise EvalInputError(str(exc)) from exc
    base = eval_scale(kind)
    return kind, EvalScale(
        threshold=base.threshold if args.threshold is None else float(args.threshold),
        n_samples=base.n_samples if args.n_samples is None else int(args.n_samples),
        max_depth_percentile=base.max_depth_percentile,
    )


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
    kind, scale = resolve_eval_scale(args, scene)
    pred = load_nonempty_mesh(Path(args.pred), "predicted")
    gt = load_nonempty_mesh(gt_path, "ground-truth")
    cameras = load_colmap_cameras(find_sparse_dir(scene))
    try:
        metrics = evaluate_mesh(
            pred, gt, cameras, threshold=scale.threshold, n_samples=scale.n_samples, seed=args.seed,
            backend=args.backend, device=args.device, max_depth=args.max_depth,
            max_depth_percentile=None if args.max_depth is not None else scale.max_depth_percentile,
        )
    except ValueError as exc:
        raise EvalInputError(f"{args.pred} vs {gt_path}: {exc}") from exc
    metrics.update({"pred": str(args.pred), "gt": str(gt_path), "n_cameras": len(cameras), "scene_kind": kind})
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
          f"{metrics['n_cameras']} cameras, {metrics['scene_kind']} scene: threshold {metrics['threshold_m']} m, "
          f"{metrics['n_samples']} samples per mesh, max depth {metrics['max_depth_m'] or 'none'})")
    if args.output is not None:
        print(f"wrote {args.output}")


if __name__ == "__main__":
    entrypoint()
