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

from atlasgs_ns.data.contract import SceneDataError  # noqa: E402
from atlasgs_ns.synth.make_scene import make_scene  # noqa: E402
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


VIDEO_BLURRED = (7, 20)


def run_video(scene: Path, work: Path, blur_ratio: float, matching: str) -> dict:
    """The scene's images as an mp4 (10 fps, OpenCV mp4v) with VIDEO_BLURRED frames blurred on purpose, then
    atlasgs-process-data on the video: every frame picked, blur filter, sequential matching with loop
    candidates, no scale (the comparison's scale is then just the SfM's arbitrary one)."""
    import cv2

    video = work / "videos" / f"{scene.name}.mp4"
    if not video.is_file():
        video.parent.mkdir(parents=True, exist_ok=True)
        images = sorted((scene / "images").glob("*.png"))
        h, w = cv2.imread(str(images[0])).shape[:2]
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
        for i, path in enumerate(images):
            frame = cv2.imread(str(path))
            writer.write(cv2.GaussianBlur(frame, (0, 0), 2.5) if i in VIDEO_BLURRED else frame)
        writer.release()
    out = work / "processed" / f"{scene.name}_video_blur{blur_ratio:g}_{matching}"
    options = ProcessOptions(priors=False, progress=False, num_frames=10_000, blur_ratio=blur_ratio,
                             sfm=sfm.SfmOptions(num_threads=1, matching=matching))
    started = time.perf_counter()
    try:
        result = process(video, out, options, log=lambda line: None)
    except SceneDataError as err:  # a result too: e.g. too few frames registering
        return {"error": str(err), "seconds": round(time.perf_counter() - started, 1), "stages_run": ["all"]}
    seconds = time.perf_counter() - started
    comparison = compare_cameras(pycolmap.Reconstruction(str(out / "sparse/0")),
                                 pycolmap.Reconstruction(str(scene / "sparse/0")),
                                 stem_map=lambda stem: f"frame_{int(stem.split('_')[1]):04d}")
    images = result.results["images"]
    return {**comparison.summary(), "up_error_deg": up_error_deg(comparison, scene),
            "up_source": result.results["alignment"]["up"]["source"], "matching": result.results["matching"],
            "dropped_blurry": sorted(images["dropped_blurry"]), "blurred_on_purpose": list(VIDEO_BLURRED),
            "sfm_points": result.results["mapping"]["num_points3D"], "seconds": round(seconds, 1),
            "stages_run": result.ran}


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
    reused = (config.parent / "nerfstudio_models").is_dir()
    if not reused:
        sh([bin_dir / "ns-train", "atlasgs-small", "--data", data, "--max-num-iterations", steps, "--output-dir", runs,
            "--experiment-name", name, "--timestamp", "run", "--vis", "tensorboard"], runs / f"{name}.train.log")
    train_seconds = None if reused else round(time.perf_counter() - started, 1)  # None: an earlier run was reused
    mesh_dir = runs / f"{name}_mesh"
    sh([sys.executable, "-m", "atlasgs_ns.export", "--load-config", config, "--output-dir", mesh_dir, "--voxel-size",
        "0.02", "--overwrite", "True"], runs / f"{name}.export.log")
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
    return {**json.loads(metrics_json.read_text()), "train_seconds": train_seconds, "steps": steps, "data": str(data)}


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


def known_poses_with_points(processed: Path, truth: Path, true_from_recovered) -> Path:
    """Control: the processed scene's SfM points and tracks moved into the true frame, with the true camera
    poses and focal length; images and priors of the processed scene. Separates what the denser SfM points
    do from what the recovered poses do."""
    target = processed.parent / f"{processed.name}_true_poses"
    if target.is_dir():
        return target
    shutil.copytree(processed, target, ignore=shutil.ignore_patterns("sparse"))
    rec = pycolmap.Reconstruction(str(processed / "sparse/0"))
    rec.transform(pycolmap.Sim3d(np.asarray(true_from_recovered)[:3]))
    true_rec = pycolmap.Reconstruction(str(truth / "sparse/0"))
    true_by_name = {im.name: im for im in true_rec.images.values()}
    for image in rec.images.values():
        true_image = true_by_name[image.name]
        rec.frames[image.frame_id].rig_from_world = true_image.cam_from_world()  # trivial rigs
    true_camera = next(iter(true_rec.cameras.values()))
    for camera in rec.cameras.values():
        camera.params = [true_camera.focal_length_x, true_camera.principal_point_x, true_camera.principal_point_y]
    (target / "sparse/0").mkdir(parents=True)
    rec.write_binary(str(target / "sparse/0"))
    return target


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--results", type=Path, required=True)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--control", action="store_true", help="with --train: also train on the true poses with the "
                    "processed scene's SfM points (known_poses_with_points)")
    args = ap.parse_args()
    args.results.mkdir(parents=True, exist_ok=True)
    raw: dict = {"accuracy": {}, "training": {}}
    results_json = args.results / "process_data.json"
    old = json.loads(results_json.read_text()) if results_json.is_file() else {}
    previous = {**old.get("accuracy", {}), **old.get("video", {})}
    raw["training"] = old.get("training", {})  # kept unless --train reruns it
    for name in SCENES:
        scene = ensure_scene(args.work, name)
        for model in CAMERA_MODELS:
            out, key = args.work / "processed" / f"{name}_{model}", f"{name} / {model}"
            record = run_process(scene, out, model)
            if not record["stages_run"] and key in previous:  # resumed: keep the timing of the run that did the work
                record["seconds"], record["stages_run"] = previous[key]["seconds"], previous[key]["stages_run"]
            raw["accuracy"][key] = record
            (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
    raw["video"] = {}
    for blur_ratio, matching in ((0.5, "auto"), (0.0, "auto"), (0.0, "exhaustive")):
        key = f"small / video, blur ratio {blur_ratio:g}, {matching} matching"
        record = run_video(ensure_scene(args.work, "small"), args.work, blur_ratio, matching)
        if not record["stages_run"] and key in previous:
            record["seconds"], record["stages_run"] = previous[key]["seconds"], previous[key]["stages_run"]
        raw["video"][key] = record
    (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
    rows = ["| scene / SfM camera | registered | rot. median / max deg | centre median / max % | scale error % "
            "| scale spread % | up error deg (from) | SfM points | s |", "|---|---|---|---|---|---|---|---|---|"]
    for key, r in raw["accuracy"].items():
        rows.append(f"| {key} | {r['registered']}/{r['of']} | {r['rotation_deg_median']:.2f} / {r['rotation_deg_max']:.2f} "
                    f"| {r['centre_pct_median']:.2f} / {r['centre_pct_max']:.2f} | {r['scale_error_pct']:.2f} "
                    f"| {r['scale_spread_pct']:.2f} | {r['up_error_deg']:.2f} ({r['up_source']}) | {r['sfm_points']} "
                    f"| {r['seconds']} |")
    for key, r in raw["video"].items():
        if "error" in r:
            rows.append(f"| {key} | failed: {r['error'].split(': ', 1)[-1][:70]} |" + " |" * 7)
            continue
        rows.append(f"| {key} | {r['registered']}/{r['of']} | {r['rotation_deg_median']:.2f} / "
                    f"{r['rotation_deg_max']:.2f} | {r['centre_pct_median']:.2f} / {r['centre_pct_max']:.2f} | "
                    f"n/a (no scale given) | n/a | {r['up_error_deg']:.2f} ({r['up_source']}) | {r['sfm_points']} "
                    f"| {r['seconds']} |")
    print("\n".join(rows))
    for key, r in raw["video"].items():
        if "error" in r:
            continue
        print(f"{key}: blurred on purpose {r['blurred_on_purpose']}, dropped as blurry {r['dropped_blurry']}, "
              f"matching {r['matching']}")
    if args.train:
        raw["training"] = {}
        truth = ensure_scene(args.work, "small")
        raw["training"]["known poses"] = train_export_eval(args.work, "known", truth, truth, args.steps)
        processed = with_priors(args.work / "processed" / "small_SIMPLE_PINHOLE", truth)
        alignment = raw["accuracy"]["small / SIMPLE_PINHOLE"]["true_from_recovered"]
        raw["training"]["processed"] = train_export_eval(args.work, "processed", processed, truth, args.steps, alignment)
        if args.control:
            control = known_poses_with_points(processed, truth, alignment)
            raw["training"]["true poses, processed SfM points"] = train_export_eval(
                args.work, "control", control, truth, args.steps)
        (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
    (args.results / "process_data.json").write_text(json.dumps(raw, indent=2) + "\n")
    if raw["training"]:
        print_training(raw["training"])


def print_training(training: dict) -> None:
    rows = ["| scene | steps | train s | Acc cm | Comp cm | CD cm | Prec % | Recall % | F1 % |",
            "|---|---|---|---|---|---|---|---|---|"]
    for key, r in training.items():
        rows.append(f"| {key} | {r['steps']} | {r['train_seconds'] or 'reused'} | {r['Acc']:.2f} | {r['Comp']:.2f} | "
                    f"{r['CD']:.2f} | {r['Prec']:.1f} | {r['Recall']:.1f} | {r['F1']:.1f} |")
    print("\n".join(rows))
    ratio = training["processed"]["F1"] / training["known poses"]["F1"]
    print(f"F1 processed / known poses: {ratio:.3f}")


if __name__ == "__main__":
    main()
