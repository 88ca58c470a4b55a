"""The stages of `atlasgs-process-data`, each resumable (see state.py).

images -> features -> matching -> mapping -> undistortion -> alignment (up axis, scale, scene.json)
-> priors (optional) -> check. Scratch data (SfM images, database, distorted model) lives in OUT/_work.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional

import numpy as np
import pycolmap

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.file_modes import replace_atomically
from atlasgs_ns.priors.checkpoints import default_models_dir
from atlasgs_ns.process import frames, sfm
from atlasgs_ns.process.gravity import UpEstimate, estimate_up, rotation_to_z
from atlasgs_ns.process.progress import make_progress
from atlasgs_ns.process.scale import ScaleEstimate, parse_points, scale_from_metric_depth, scale_from_points
from atlasgs_ns.process.state import ProcessState, stage_key

WORK_DIR = "_work"
STAGES = ("images", "features", "matching", "mapping", "undistortion", "alignment", "priors")
METRIC_DEPTH = "metric-depth"


class ScaleWarning(UserWarning):
    """The scene has no metric scale."""


@dataclass
class ProcessOptions:
    max_size: int = 1600
    num_frames: Optional[int] = None
    fps: Optional[float] = None
    blur_ratio: float = 0.5
    sfm: sfm.SfmOptions = field(default_factory=sfm.SfmOptions)
    up_axis: bool = True
    scale_from: Optional[str] = None
    metric_depth: Optional[Path] = None
    scale: Optional[float] = None
    kind: Literal["indoor", "urban"] = "indoor"
    priors: bool = True
    models_dir: Path = field(default_factory=default_models_dir)
    progress: bool = True
    verbose: bool = False


DEFAULT_NUM_FRAMES = 200


@dataclass
class ProcessResult:
    out: Path
    ran: List[str]
    skipped: List[str]
    results: Dict[str, dict]
    check_code: int = 0


def input_kind(path: Path) -> str:
    """"video" or "photos"; one clear error for an input that is neither."""
    path = Path(path)
    if path.is_dir():
        return "photos"
    if path.is_file():
        if path.suffix.lower() not in frames.VIDEO_EXTENSIONS:
            raise SceneDataError(path, f"not a folder of images nor a video ({'/'.join(frames.VIDEO_EXTENSIONS)})")
        return "video"
    raise SceneDataError(path, "input not found (expected a folder of images or a video file)")


def validate_options(input_path: Path, options: ProcessOptions) -> str:
    """Option errors before any work -> the input kind."""
    kind = input_kind(input_path)
    chosen = [name for name, value in (("--scale-from", options.scale_from), ("--scale", options.scale)) if value is not None]
    if len(chosen) > 1:
        raise ValueError("give either --scale-from or --scale, not both")
    if options.scale is not None and not options.scale > 0:
        raise ValueError(f"--scale must be positive, got {options.scale}")
    if options.scale_from == METRIC_DEPTH:
        if options.metric_depth is None:
            raise ValueError("--scale-from metric-depth needs --metric-depth DIR (metric depth maps <stem>.npy|npz "
                             "of the input images)")
        if not Path(options.metric_depth).is_dir():
            raise SceneDataError(options.metric_depth, "metric depth folder not found")
        if kind == "video":
            raise ValueError("--scale-from metric-depth needs a folder of photos (depth maps are matched by image name)")
    elif options.scale_from is not None:
        parse_points(options.scale_from)
    if options.num_frames is not None and options.fps is not None:
        raise ValueError("give either --num-frames or --fps, not both")
    return kind


def _replace_dir(tmp: Path, target: Path) -> None:
    """Moves the finished folder tmp onto target (an old target is removed after the move)."""
    old = target.with_name(f".{target.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        os.replace(target, old)
    os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)


def _fresh_dir(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


class Processor:
    def __init__(self, input_path: Path, out: Path, options: ProcessOptions, log: Callable[[str], None] = print):
        self.input = Path(input_path)
        self.out = Path(out)
        self.options = options
        self.log = log
        self.kind = validate_options(self.input, options)
        self.progress = make_progress(options.progress)
        self.work = self.out / WORK_DIR
        self.state: Optional[ProcessState] = None
        self.ran: List[str] = []
        self.skipped: List[str] = []

    # -- stage bookkeeping ------------------------------------------------------------------
    def _run_stage(self, name: str, previous_key: str, stage_options: dict, run: Callable[[], dict],
                   outputs_exist: Callable[[], bool]) -> tuple[str, dict]:
        key = stage_key(previous_key, {"stage": name, **stage_options})
        assert self.state is not None
        if self.state.is_done(name, key) and outputs_exist():
            self.skipped.append(name)
            self.log(f"[{name}] done in an earlier run, skipped")
            return key, self.state.result(name)
        result = run()
        later = list(STAGES[STAGES.index(name) + 1:])
        self.state.finish(name, key, result, later=[s for s in later if s != "priors"])
        self.ran.append(name)
        return key, result

    def run(self) -> ProcessResult:
        o = self.options
        self.state = ProcessState.open(self.out, self.input)
        priors_config = None
        if o.priors:
            from atlasgs_ns.priors.pipeline import PriorsConfig, check_model_folders

            priors_config = PriorsConfig(scene=self.out, models_dir=o.models_dir, progress=o.progress)
            check_model_folders(priors_config, priors_config.tasks)  # before the long SfM work
        self.state.save()
        self.work.mkdir(parents=True, exist_ok=True)
        previous_level = pycolmap.logging.minloglevel
        if not o.verbose:
            pycolmap.logging.minloglevel = 2  # glog: errors only
        try:
            return self._run_all(priors_config)
        finally:
            pycolmap.logging.minloglevel = previous_level

    def _run_all(self, priors_config) -> ProcessResult:
        o, s = self.options, self.options.sfm
        results: Dict[str, dict] = {}
        num_frames = o.num_frames if (o.num_frames is not None or o.fps is not None) else DEFAULT_NUM_FRAMES
        key, results["images"] = self._run_stage(
            "images", "", {"kind": self.kind, "max_size": o.max_size, "num_frames": num_frames, "fps": o.fps,
                           "blur_ratio": o.blur_ratio if self.kind == "video" else None},
            lambda: self._images(num_frames), lambda: (self.work / "images").is_dir())
        names = results["images"]["names"]
        matching = sfm.choose_matching(s.matching, self.kind, len(names))
        key, results["features"] = self._run_stage(
            "features", key, {"camera_model": s.camera_model, "single_camera": s.single_camera,
                              "peak": s.sift_peak_threshold, "max_features": s.max_num_features},
            lambda: self._features(names), lambda: (self.work / "features.db").is_file())
        key, results["matching"] = self._run_stage(
            "matching", key, {"matching": matching, "overlap": s.overlap, "loop_stride": s.loop_stride,
                              "vocab_tree": s.vocab_tree},
            lambda: self._matching(matching), lambda: (self.work / "database.db").is_file())
        key, results["mapping"] = self._run_stage(
            "mapping", key, {"seed": s.seed, "min_registered_fraction": s.min_registered_fraction},
            lambda: self._mapping(names, matching, results["matching"]), lambda: (self.work / "model").is_dir())
        registered = results["mapping"]["registered"]
        undistort_key, _ = self._run_stage(
            "undistortion", key, {}, lambda: self._undistort(registered),
            lambda: (self.out / contract.IMAGES_DIR).is_dir() and (self.work / "undistorted_sparse").is_dir())
        _, results["alignment"] = self._run_stage(
            "alignment", undistort_key, {"up_axis": o.up_axis, "scale_from": o.scale_from,
                                         "metric_depth": str(o.metric_depth) if o.metric_depth else None,
                                         "scale": o.scale, "kind": o.kind},
            lambda: self._align(results["images"]), lambda: (self.out / "sparse/0").is_dir())
        if results["alignment"]["scale"]["scale"] is None:
            message = ScaleEstimate(None, "none").lines()[0]
            warnings.warn(message, ScaleWarning, stacklevel=2)
            self.log("WARNING " + message)
        if priors_config is not None:
            overwrite = "undistortion" in self.ran
            self._run_stage("priors", undistort_key, {"tasks": list(priors_config.tasks)},
                            lambda: self._priors(priors_config, overwrite), lambda: True)
        from atlasgs_ns.data.check_data import run_check

        self.log("[check] atlasgs-check-data " + str(self.out))
        code = run_check(self.out)
        return ProcessResult(self.out, self.ran, self.skipped, results, code)

    # -- stages -----------------------------------------------------------------------------
    def _images(self, num_frames: Optional[int]) -> dict:
        tmp = _fresh_dir(self.work / "images.tmp")
        o = self.options
        if self.kind == "video":
            report = frames.extract_video_frames(self.input, tmp, o.max_size, num_frames if o.fps is None else None,
                                                 o.fps, o.blur_ratio, self.progress)
        else:
            report = frames.copy_photos(self.input, tmp, o.max_size, self.progress)
        if len(report.names) < 3:
            raise SceneDataError(self.input, f"only {len(report.names)} usable image(s); SfM needs at least 3 "
                                 "overlapping views")
        _replace_dir(tmp, self.work / "images")
        for line in report.lines():
            self.log("[images] " + line)
        return asdict(report)

    def _features(self, names: List[str]) -> dict:
        tmp = self.work / "features.db.tmp"
        count = sfm.extract(tmp, self.work / "images", names, self.options.sfm, self.progress)
        os.replace(tmp, self.work / "features.db")
        self.log(f"[features] {count} SIFT keypoints in {len(names)} images ({count / max(len(names), 1):.0f} per image)")
        return {"num_keypoints": count}

    def _matching(self, matching: str) -> dict:
        tmp = self.work / "database.db.tmp"
        shutil.copyfile(self.work / "features.db", tmp)
        pairs = sfm.image_pairs(tmp, matching, self.options.sfm)
        verified = sfm.match(tmp, pairs, self.work, self.options.sfm, self.progress)
        os.replace(tmp, self.work / "database.db")
        self.log(f"[matching] {matching}: {len(pairs)} pairs, {verified} verified")
        return {"matching": matching, "num_pairs": len(pairs), "num_verified_pairs": verified}

    def _mapping(self, names: List[str], matching: str, match_result: dict) -> dict:
        rec, report = sfm.map_images(self.work / "database.db", self.work / "images", self.work, names,
                                     self.options.sfm, self.progress)
        report.matching, report.num_verified_pairs = matching, match_result["num_verified_pairs"]
        tmp = _fresh_dir(self.work / "model.tmp")
        rec.write_binary(str(tmp))
        _replace_dir(tmp, self.work / "model")
        shutil.rmtree(self.work / "mapper", ignore_errors=True)
        for line in report.lines():
            self.log("[mapping] " + line)
        return asdict(report)

    def _undistort(self, registered: List[str]) -> dict:
        tmp = self.work / "undistorted.tmp"
        sfm.undistort(self.work / "model", self.work / "images", tmp, registered, self.options.sfm.num_threads,
                      self.progress)
        _replace_dir(tmp / "images", self.out / contract.IMAGES_DIR)
        _replace_dir(tmp / "sparse", self.work / "undistorted_sparse")
        shutil.rmtree(tmp, ignore_errors=True)
        rec = pycolmap.Reconstruction(str(self.work / "undistorted_sparse"))
        camera = next(iter(rec.cameras.values()))
        self.log(f"[undistortion] {rec.num_reg_images()} images undistorted to {camera.model_name} "
                 f"({camera.width}x{camera.height})")
        return {"num_images": rec.num_reg_images()}

    def _align(self, image_report: dict) -> dict:
        o = self.options
        distorted = pycolmap.Reconstruction(str(self.work / "model"))
        original_hw = {name: tuple(hw) for name, hw in image_report["original_hw"].items()}
        if o.scale is not None:
            scale = ScaleEstimate(float(o.scale), "--scale")
        elif o.scale_from == METRIC_DEPTH:
            scale = scale_from_metric_depth(distorted, Path(o.metric_depth), original_hw)
        elif o.scale_from is not None:
            scale = scale_from_points(distorted, o.scale_from)
        else:
            scale = ScaleEstimate(None, "none")
        up = self._up(distorted) if o.up_axis else UpEstimate(None, "disabled (--no-up-axis)")
        rotation = rotation_to_z(up.up) if up.up is not None else np.eye(3)
        s = scale.scale if scale.scale is not None else 1.0
        translation = np.zeros(3)
        if up.floor_height is not None:
            translation[2] = -s * up.floor_height  # floor at z = 0
        world_from_sfm = pycolmap.Sim3d(s, pycolmap.Rotation3d(rotation), translation)
        rec = pycolmap.Reconstruction(str(self.work / "undistorted_sparse"))
        rec.transform(world_from_sfm)
        tmp = _fresh_dir(self.out / "sparse" / ".0.tmp")
        rec.write_binary(str(tmp))
        _replace_dir(tmp, self.out / "sparse" / "0")
        matrix = np.eye(4)
        matrix[:3] = world_from_sfm.matrix()
        record = {"world_from_sfm": matrix.tolist(), "up": up.as_dict(),
                  "scale": {"scale": scale.scale, "source": scale.source, "details": scale.details},
                  "input": str(self.input.resolve())}
        self._write_scene_json(record, scale.scale is not None)
        self.log(f"[alignment] up axis from {up.source}" + (f" ({up.plane_inliers} points on it)" if up.plane_inliers else "")
                 + ("; +z is up, floor at z = 0" if up.floor_height is not None else "; +z is up" if up.up is not None else ""))
        for line in scale.lines():
            self.log("[alignment] " + line)
        return record

    def _up(self, rec: pycolmap.Reconstruction) -> UpEstimate:
        images = [rec.images[i] for i in rec.reg_image_ids()]
        world_from_cam = np.stack([np.linalg.inv(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]))[:3, :3]
                                   for im in images])
        centres = np.stack([im.projection_center() for im in images])
        points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
        return estimate_up(points, world_from_cam, centres, seed=self.options.sfm.seed)

    def _write_scene_json(self, record: dict, metric: bool) -> None:
        path = self.out / contract.SCENE_JSON
        data = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
        data.update({"kind": self.options.kind, "units": "meters" if metric else "unknown", "process_data": record})
        replace_atomically(path, (json.dumps(data, indent=2) + "\n").encode("utf-8"))

    def _priors(self, config, overwrite: bool) -> dict:
        from dataclasses import replace

        from atlasgs_ns.priors.pipeline import compute_priors

        results = compute_priors(replace(config, overwrite=overwrite))
        for task, result in results.items():
            self.log(f"[priors] {task}: {len(result.written)} written, {len(result.skipped)} kept")
        return {task: len(result.written) for task, result in results.items()}


def process(input_path: Path, out: Path, options: ProcessOptions, log: Callable[[str], None] = print) -> ProcessResult:
    return Processor(input_path, out, options, log).run()
