"""`atlasgs-priors SCENE`: depth_priors/, normal_priors/ and semantics/ in the scene contract.

Order: depth, then normals (derived ones read the depth priors just written), then semantics. For
each task the images that already have a map are skipped unless `overwrite`; all model folders a
run needs are checked before anything is computed, and models are only loaded when there is work.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Sequence, Tuple

import numpy as np
import tyro
from tqdm.auto import tqdm

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.priors.checkpoints import (DEFAULT_DEPTH_REPO, DEFAULT_SEMANTICS_REPO, check_model_folder,
                                           default_model_path, default_models_dir, pick_device)
from atlasgs_ns.priors.writing import MapWriter, update_scene_json

Task = Literal["depth", "normals", "semantics"]
NORMALS_DERIVED = "derived_from_depth"
NORMALS_ESTIMATOR = "estimator"
NORMALS_MIXED = "mixed"


@dataclass
class PriorsConfig:
    """Compute monocular priors for a scene folder (contract v1) from local pretrained models."""

    scene: tyro.conf.Positional[Path]
    """Scene folder with images/ and sparse/0 (or colmap/sparse/0)."""
    tasks: Tuple[Task, ...] = ("depth", "normals", "semantics")
    """Which priors to compute."""
    models_dir: Path = field(default_factory=default_models_dir)
    """Folder holding the model folders (default $ATLASGS_MODELS or ~/.cache/atlasgs_ns/models)."""
    depth_model: Optional[Path] = None
    """Depth Anything V2 checkpoint folder (default MODELS_DIR/Depth-Anything-V2-Small-hf)."""
    semantics_model: Optional[Path] = None
    """Mask2Former ADE20K or COCO-panoptic checkpoint folder (default MODELS_DIR/mask2former-swin-large-ade-semantic)."""
    normal_model: Optional[Path] = None
    """Normal estimator as TorchScript (.pt/.ts) or torch.export (.pt2); default: normals derived from the depth priors."""
    normal_convention: Literal["opencv", "opengl"] = "opencv"
    """Camera frame of the estimator's output (opengl: x right, y up, z backward)."""
    semantics_format: Literal["labels", "probs"] = "labels"
    """labels: uint8 PNG (0 other, 1 wall, 2 floor, 3 ceiling); probs: float16 .npy [H, W, 4]."""
    normals_format: Literal["png", "npy"] = "png"
    """png: 8-bit RGB encoding; npy: float32 [H, W, 3]."""
    batch_size: int = 4
    device: Optional[str] = None
    """torch device; default the GPU when there is one, else the CPU."""
    overwrite: bool = False
    """Recompute and replace existing maps (default: skip images that have one)."""
    progress: bool = True

    def depth_folder(self) -> Path:
        return self.depth_model or default_model_path(self.models_dir, DEFAULT_DEPTH_REPO)

    def semantics_folder(self) -> Path:
        return self.semantics_model or default_model_path(self.models_dir, DEFAULT_SEMANTICS_REPO)


@dataclass
class TaskResult:
    written: List[str] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    source: str = ""


@dataclass
class _Plan:
    todo: List[str]
    kept: List[str]
    """Stems with an existing map that stays."""


def _plan(folder: Path, stems: Sequence[str], overwrite: bool) -> _Plan:
    existing = contract.list_map_files(folder) if folder.is_dir() else {}
    todo = list(stems) if overwrite else [s for s in stems if s not in existing]
    kept = [s for s in stems if s in existing and s not in todo]
    return _Plan(todo, kept)


def _batches(stems: Sequence[str], images: Dict[str, Path], batch_size: int) -> Iterator[List[str]]:
    """Stems in batches of one image size each (the processors stack their inputs)."""
    by_size: Dict[Tuple[int, int], List[str]] = defaultdict(list)
    for stem in stems:
        by_size[contract.image_size(images[stem])].append(stem)
    for group in by_size.values():
        for start in range(0, len(group), max(batch_size, 1)):
            yield group[start:start + batch_size]


def scene_intrinsics(scene: Path, images: Dict[str, Path]) -> Dict[str, np.ndarray]:
    """Pinhole K [3, 3] per image stem from the COLMAP model; images the model does not register get
    the model's camera when it has exactly one (same size), otherwise they are an error."""
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model

    sparse_dir = contract.find_sparse_dir(scene)
    model = read_colmap_model(sparse_dir)
    by_stem = {Path(v.name).stem: v for v in model.views}
    cameras = {(tuple(np.round(v.K, 9).ravel()), v.height, v.width) for v in model.views}
    Ks: Dict[str, np.ndarray] = {}
    for stem, path in images.items():
        hw = contract.image_size(path)
        view = by_stem.get(stem)
        if view is None:
            if len(cameras) != 1 or next(iter(cameras))[1:] != hw:
                raise SceneDataError(path, f"not registered in {sparse_dir} and the model has no single camera of its "
                                     "size: normals need its intrinsics (register it, or remove it from images/)")
            Ks[stem] = np.array(next(iter(cameras))[0]).reshape(3, 3)
            continue
        if (view.height, view.width) != hw:
            raise SceneDataError(path, f"image is {hw[0]}x{hw[1]} (HxW) but its camera in {sparse_dir} is "
                                 f"{view.height}x{view.width}")
        Ks[stem] = view.K
    return Ks


def _progress(config: PriorsConfig, total: int, desc: str):
    return tqdm(total=total, desc=desc, unit="img", disable=not config.progress, leave=False)


def _run_depth(config: PriorsConfig, images: Dict[str, Path], plan: _Plan, device) -> TaskResult:
    from atlasgs_ns.priors.depth import DepthAnythingPredictor

    scene = Path(config.scene)
    folder = scene / contract.DEPTH_DIR
    result = TaskResult(skipped=plan.kept)
    if not plan.todo:
        return result
    predictor = DepthAnythingPredictor.load(config.depth_folder(), device)
    kind = predictor.kind
    meta = contract.read_scene_json(scene)
    changes_meaning = meta.depth_prior != kind
    if changes_meaning and plan.kept:
        where = meta.path or scene / contract.SCENE_JSON
        said = f'says "depth_prior": "{meta.depth_prior}"' if meta.path else 'is absent (default "depth")'
        raise SceneDataError(
            where, f"{said} and {folder} holds {len(plan.kept)} map(s) that would stay, but {predictor.name} predicts "
            f'"{kind}": the folder would mix both. Rerun with --overwrite to replace every depth prior, or move {folder} away')
    result.source = f"{predictor.name} ({kind})"
    writer = MapWriter(folder, defer=changes_meaning)  # a change of meaning lands all at once, after scene.json
    try:
        with _progress(config, len(plan.todo), "depth priors") as bar:
            for batch in _batches(plan.todo, images, config.batch_size):
                maps = predictor.predict([contract.read_image(images[s]) for s in batch])
                for stem, depth in zip(batch, maps):
                    if not (depth > 0).any():
                        raise SceneDataError(images[stem], f"{predictor.name} predicted no valid depth for this image")
                    writer.write(stem, ".npy", depth)
                    result.written.append(stem)
                bar.update(len(batch))
    except BaseException:
        writer.discard()
        raise
    update_scene_json(scene, {"depth_prior": kind}, {"depth": result.source})
    writer.commit()
    return result


def _run_normals(config: PriorsConfig, images: Dict[str, Path], plan: _Plan, device) -> TaskResult:
    scene = Path(config.scene)
    result = TaskResult(skipped=plan.kept)
    if not plan.todo:
        return result
    Ks = scene_intrinsics(scene, {s: images[s] for s in plan.todo})
    writer = MapWriter(scene / contract.NORMALS_DIR)
    ext = "." + config.normals_format

    def write(stem: str, normals: np.ndarray, valid: np.ndarray) -> None:
        if not valid.any():
            raise SceneDataError(images[stem], f"no valid normal for this image ({result.source})")
        data = contract.encode_normal_png(normals, valid) if ext == ".png" else normals.astype(np.float32)
        writer.write(stem, ext, data)
        result.written.append(stem)

    with _progress(config, len(plan.todo), "normal priors") as bar:
        if config.normal_model is not None:
            from atlasgs_ns.priors.normals import TorchNormalEstimator

            estimator = TorchNormalEstimator.load(config.normal_model, device, config.normal_convention)
            result.source = f"{NORMALS_ESTIMATOR}: {estimator.name} ({config.normal_convention} frame)"
            for batch in _batches(plan.todo, images, config.batch_size):
                predictions = estimator.predict([contract.read_image(images[s]) for s in batch], [Ks[s] for s in batch])
                for stem, (normals, valid) in zip(batch, predictions):
                    write(stem, normals, valid)
                bar.update(len(batch))
        else:
            from atlasgs_ns.priors.normals import depth_from_prior, normals_from_depth

            kind = contract.read_scene_json(scene).depth_prior
            depth_files = contract.list_map_files(scene / contract.DEPTH_DIR)
            result.source = f"{NORMALS_DERIVED} ({kind} priors)"
            for stem in plan.todo:
                values, valid = contract.read_depth_prior(depth_files[stem], contract.image_size(images[stem]))
                write(stem, *normals_from_depth(depth_from_prior(values, valid, kind), Ks[stem]))
                bar.update(1)
    source_key = NORMALS_ESTIMATOR if config.normal_model is not None else NORMALS_DERIVED
    previous = contract.read_scene_json(scene).extra.get("normal_prior")
    if plan.kept and previous != source_key:
        warnings.warn(f"{scene / contract.NORMALS_DIR}: {len(plan.kept)} existing normal map(s) kept from another "
                      f"source ({previous or 'unrecorded'}); scene.json records \"normal_prior\": \"{NORMALS_MIXED}\"")
        source_key = NORMALS_MIXED
    update_scene_json(scene, {"normal_prior": source_key}, {"normals": result.source})
    return result


def _run_semantics(config: PriorsConfig, images: Dict[str, Path], plan: _Plan, device) -> TaskResult:
    from atlasgs_ns.priors.semantics import Mask2FormerSegmenter, labels_from_probabilities

    scene = Path(config.scene)
    result = TaskResult(skipped=plan.kept)
    if not plan.todo:
        return result
    kind = contract.read_scene_json(scene).kind
    segmenter = Mask2FormerSegmenter.load(config.semantics_folder(), device, kind)
    result.source = f"{segmenter.name} ({config.semantics_format}, {kind} class mapping)"
    writer = MapWriter(scene / contract.SEMANTICS_DIR)
    with _progress(config, len(plan.todo), "semantics") as bar:
        for batch in _batches(plan.todo, images, config.batch_size):
            probabilities = segmenter.predict([contract.read_image(images[s]) for s in batch])
            for stem, probs in zip(batch, probabilities):
                if config.semantics_format == "labels":
                    writer.write(stem, ".png", labels_from_probabilities(probs))
                else:
                    writer.write(stem, ".npy", probs.astype(np.float16))
                result.written.append(stem)
            bar.update(len(batch))
    update_scene_json(scene, {}, {"semantics": result.source})
    return result


def check_model_folders(config: PriorsConfig, tasks: Sequence[str]) -> None:
    """MissingWeightsError unless the model folder of every task in `tasks` that loads one is complete
    (callers such as atlasgs-process-data check this before their own long work)."""
    if "depth" in tasks:
        check_model_folder(config.depth_folder(), DEFAULT_DEPTH_REPO, "--depth-model")
    if "semantics" in tasks:
        check_model_folder(config.semantics_folder(), DEFAULT_SEMANTICS_REPO, "--semantics-model")


def _check_models(config: PriorsConfig, plans: Dict[str, _Plan], images: Dict[str, Path]) -> None:
    """Fails before any computation when a needed model folder or depth prior is missing."""
    scene = Path(config.scene)
    check_model_folders(config, [task for task, plan in plans.items() if plan.todo])
    if "normals" in plans and plans["normals"].todo and config.normal_model is None:
        folder = scene / contract.DEPTH_DIR
        have = set(contract.list_map_files(folder)) if folder.is_dir() else set()
        coming = set(plans["depth"].todo) if "depth" in plans else set()
        lacking = sorted(set(plans["normals"].todo) - have - coming)
        if lacking:
            raise SceneDataError(folder, f"no depth prior for {len(lacking)} image(s) ({', '.join(lacking[:5])}): normals "
                                 "are derived from depth priors; add 'depth' to --tasks or pass --normal-model")


def compute_priors(config: PriorsConfig) -> Dict[str, TaskResult]:
    """Runs the requested tasks on `config.scene` -> task -> written / skipped stems and source."""
    scene = Path(config.scene)
    if not scene.is_dir():
        raise SceneDataError(scene, "scene folder does not exist")
    contract.read_scene_json(scene)
    images = contract.list_images(scene)
    stems = sorted(images)
    folders = {"depth": contract.DEPTH_DIR, "normals": contract.NORMALS_DIR, "semantics": contract.SEMANTICS_DIR}
    tasks = [t for t in ("depth", "normals", "semantics") if t in config.tasks]
    plans = {t: _plan(scene / folders[t], stems, config.overwrite) for t in tasks}
    _check_models(config, plans, images)
    device = pick_device(config.device)
    runners = {"depth": _run_depth, "normals": _run_normals, "semantics": _run_semantics}
    return {t: runners[t](config, images, plans[t], device) for t in tasks}
