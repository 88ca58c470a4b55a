"""Benchmark of `atlasgs-process-data` on synthetic scenes given without their poses.

    python benchmarks/process_data_accuracy.py --work /tmp/process_bench --results benchmarks/results/DATE_process_data [--train]

For the small preset and its rotated world (atlasgs-make-scene, seed 0) the images alone go through
atlasgs-process-data (no priors, scale from the true metric depth gt/depth, one thread), once per SfM camera
model. The recovered cameras are compared with the true ones after a similarity alignment of the camera
centres (atlasgs_ns.process.compare): rotation error, centre error as a fraction of the extent of the true
camera centres, scale error (1 - scale of the alignment; the processed scene is metric), and the angle
between the recovered +z and the true gravity.

--train: `ns-train atlasgs-small --max-num-iterations STEPS` on the known-pose scene and on the processed one
(SIMPLE_PINHOLE, so the undistorted images keep their size and the scene's own priors, standing in for
atlasgs-priors whose checkpoints are not on this machine, are copied in), each meshed with
`python -m atlasgs_ns.export --voxel-size 0.02`; the processed mesh is brought back to the true frame by the
camera alignment, and both are scored by atlasgs-eval-mesh against the true scene.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import pycolmap  # noqa: E402

from atlasgs_ns.data.synth.make_scene import make_scene  # noqa: E402
from atlasgs_ns.process import sfm  # noqa: E402
from atlasgs_ns.process.compare import compare_cameras  # noqa: E402
from atlasgs_ns.process.pipeline import ProcessOptions, process  # noqa: E402

SCENES = {"small": {"rotate_world": False}, "small-rotated": {"rotate_world": True}}
CAMERA_MODELS = ("SIMPLE_RADIAL", "SIMPLE_PINHOLE")
PRIOR_DIRS = ("semantics", "depth_priors", "normal_priors")


def ensure_scene(work: Path, name: str) -> Path:
    scene = work / "scenes" / name
    if not (scene / "scene.json").is_file():
        make_scene(scene, preset="small", seed=0, **SCENES[name])
    return scene


def up_error_deg(comparison, scene: Path) -> float:
    rotation = comparison.true_from_recovered[:3, :3] / comparison.scale
    gravity = np.array(json.loads((scene / "gt/planes.json").read_text())["gravity"])
    return float(np.degrees(np.arccos(np.clip(rotation[:, 2] @ gravity, -1.0, 1.0))))


def run_process(scene: Path, out: Path, camera_model: str) -> dict:
    options = ProcessOptions(priors=False, progress=False, scale_from="metric-depth", metric_depth=scene / "gt/depth",
                             sfm=sfm.SfmOptions(camera_model=camera_model, num_threads=1))
    started = time.perf_counter()
    result = process(scene / "images", out, options, log=lambda line: None)
    seconds = time.perf_counter() - started
    comparison = compare_cameras(pycolmap.Reconstruction(str(out / "sparse/0")),
                                 pycolmap.Reconstruction(str(scene / "sparse/0")))
    alignment = result.results["alignment"]
    return {**comparison.summary(), "scale_error_pct": 100 * abs(comparison.scale - 1.0),
            "up_error_deg": up_error_deg(comparison, scene), "up_source": alignment["up"]["source"],
            "scale_spread_pct": 100 * alignment["scale"]["details"]["relative_spread"],
            "sfm_points": result.results["mapping"]["num_points3D"], "seconds": round(seconds, 1),
            "stages_run": result.ran, "check_code": result.check_code,
            "true_from_recovered": comparison.true_from_recovered.tolist()}


def sh(cmd: list, log: Path) -> None:
    print("$", " ".join(map(str, cmd)), flush=True)
    with log.open("w") as handle:
        code = subprocess.run(list(map(str, cmd)), stdout=handle, stderr=subprocess.STDOUT,
                              env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}).returncode
    if code != 0:
        raise RuntimeError(f"{cmd[0]} failed, see {log}")


def train_export_eval(work: Path, name: str, data: Path, truth: Path, steps: int, true_from_scene=None) -> dict:
    bin_dir = Path(sys.executable).parent
    runs = work / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    config = runs / name / "atlasgs-small" / "run" / "config.yml"
    started = time.perf_counter()
    if not (config.parent / "nerfstudio_models").is_dir():
        sh([bin_dir / "ns-train", "atlasgs-small", "--data", data, "--max-num-iterations", steps, "--output-dir", runs,
            "--experiment-name", name, "--timestamp", "run", "--vis", "tensorboard"], runs / f"{name}.train.log")
    train_seconds = time.perf_counter() - started
    mesh_dir = runs / f"{name}_mesh"
    sh([sys.executable, "-m", "atlasgs_ns.export", "--load-config", config, "--output-dir", mesh_dir, "--voxel-size",
        "0.02", "--overwrite"], runs / f"{name}.export.log")
    mesh = mesh_dir / "mesh.ply"
    if true_from_scene is not None:
        import open3d as o3d

        aligned = o3d.io.read_triangle_mesh(str(mesh))
        aligned.transform(np.asarray(true_from_scene))
        mesh = mesh_dir / "mesh_true_frame.ply"
        o3d.io.write_triangle_mesh(str(mesh), aligned)
    metrics_json = runs / f"{name}.metrics.json"
    sh([sys.executable, "-m", "atlasgs_ns.eval.eval_mesh", "--pred", mesh, "--scene", truth, "--output", metrics_json,
        "--overwrite"], runs / f"{name}.eval.log")
    return {**json.loads(metrics_json.read_text()), "train_seconds": round(train_seconds, 1), "steps": steps}


def with_priors(processed: Path, scene: Path) -> Path:
    """The processed scene plus the synthetic scene's own prior maps (same stems and image sizes)."""
    target = processed.parent / f"{processed.name}_with_priors"
    if not target.is_dir():
        shutil.copytree(processed, target, ignore=shutil.ignore_patterns("_work"))
        for folder in PRIOR_DIRS:
            shutil.copytree(scene / folder, target / folder)
        meta = json.loads((target / "scene.json").read_text())
        meta["depth_prior"] = json.loads((scene / "scene.json").read_text())["depth_prior"]
        (target / "scene.json").write_text(json.dumps(meta, indent=2) + "\n")
    return target


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--results", type=Path, required=True)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--steps", type=int, default=600)
    args = ap.parse_args()
    args.results.mkdir(parents=True, exist_ok=True)
    raw: dict = {"accuracy": {}, "training": {}}
    for name in SCENES:
        scene = ensure_scene(args.work, name)
        for model in CAMERA_MODELS:
            out = args.work / "processed" / f"{name}_{model}"
            raw["accuracy"][f"{name} / {model}"] = run_process(scene, out, model)
            (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
    rows = ["| scene / SfM camera | registered | rot. median / max deg | centre median / max % | scale error % "
            "| scale spread % | up error deg (from) | SfM points | s |", "|---|---|---|---|---|---|---|---|---|"]
    for key, r in raw["accuracy"].items():
        rows.append(f"| {key} | {r['registered']}/{r['of']} | {r['rotation_deg_median']:.2f} / {r['rotation_deg_max']:.2f} "
                    f"| {r['centre_pct_median']:.2f} / {r['centre_pct_max']:.2f} | {r['scale_error_pct']:.2f} "
                    f"| {r['scale_spread_pct']:.2f} | {r['up_error_deg']:.2f} ({r['up_source']}) | {r['sfm_points']} "
                    f"| {r['seconds']} |")
    print("\n".join(rows))
    if args.train:
        truth = ensure_scene(args.work, "small")
        raw["training"]["known poses"] = train_export_eval(args.work, "known", truth, truth, args.steps)
        processed = with_priors(args.work / "processed" / "small_SIMPLE_PINHOLE", truth)
        alignment = raw["accuracy"]["small / SIMPLE_PINHOLE"]["true_from_recovered"]
        raw["training"]["processed"] = train_export_eval(args.work, "processed", processed, truth, args.steps, alignment)
        (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
        rows = ["| scene | steps | train s | Acc cm | Comp cm | CD cm | Prec % | Recall % | F1 % |",
                "|---|---|---|---|---|---|---|---|---|"]
        for key, r in raw["training"].items():
            rows.append(f"| {key} | {r['steps']} | {r['train_seconds']} | {r['Acc']:.2f} | {r['Comp']:.2f} | "
                        f"{r['CD']:.2f} | {r['Prec']:.1f} | {r['Recall']:.1f} | {r['F1']:.1f} |")
        print("\n".join(rows))
        ratio = raw["training"]["processed"]["F1"] / raw["training"]["known poses"]["F1"]
        print(f"F1 processed / known poses: {ratio:.3f}")
    (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")


if __name__ == "__main__":
    main()
