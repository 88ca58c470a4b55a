"""Whole-scene inventory and validation: `scan_scene` checks the folder structure (cheap: file lists and
headers only), `validate_scene` also reads the sparse model and decodes every file, collecting *all*
problems for `atlasgs-check-data`; `check_scene_files` is what training runs first."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from atlasgs_ns.data.contract.constants import (
    GT_MESH, IMAGES_DIR, LOSSES_OFF_WHEN_MISSING, MAP_EXTENSIONS, OPTIONAL_MAP_DIRS, SCENE_JSON)
from atlasgs_ns.data.contract.errors import SceneDataError, SceneDataWarning
from atlasgs_ns.data.contract.file_decoding import image_size, read_image
from atlasgs_ns.data.contract.folders import _list_stems, list_images, missing_folder_message
from atlasgs_ns.data.contract.map_readers import MAP_READERS, check_map_header
from atlasgs_ns.data.contract.scene_json import SceneMeta, read_scene_json
from atlasgs_ns.data.contract.sparse_model import (
    ColmapModel, check_model_against_images, find_sparse_dir, read_colmap_model, sparse_model_format)


@dataclass
class SceneInventory:
    root: Path
    meta: SceneMeta
    images: Dict[str, Path]
    """images/<stem>.* keyed by stem."""
    image_sizes: Dict[str, Tuple[int, int]]
    """(H, W) per stem, from the file headers."""
    sparse_dir: Optional[Path]
    sparse_format: Optional[str]
    maps: Dict[str, Dict[str, Path]]
    """Present optional folders (semantics, depth_priors, normal_priors) -> stem -> file."""
    missing_folders: List[str]
    gt_mesh: Optional[Path]
    ignored_files: List[Path] = field(default_factory=list)

    def has(self, folder: str) -> bool:
        return folder in self.maps

    @property
    def losses_off(self) -> Dict[str, str]:
        return {folder: LOSSES_OFF_WHEN_MISSING[folder] for folder in self.missing_folders}

    def map_extensions(self, folder: str) -> List[str]:
        return sorted({p.suffix.lower() for p in self.maps.get(folder, {}).values()})


@dataclass
class ValidationReport:
    scene: Path
    inventory: Optional[SceneInventory]
    model: Optional[ColmapModel] = None
    """The COLMAP model when it could be read."""
    problems: List[SceneDataError] = field(default_factory=list)
    warnings: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def raise_if_problems(self) -> None:
        if self.problems:
            raise _combined_error(self.problems)


def _combined_error(problems: List[SceneDataError]) -> SceneDataError:
    first = problems[0]
    if len(problems) == 1:
        return first
    more = f" (and {len(problems) - 1} more problem(s); run `atlasgs-check-data` on the scene for the list)"
    return SceneDataError(str(first) + more)


def _attempt(problems: List[SceneDataError], fn, *args):
    try:
        return fn(*args)
    except SceneDataError as err:
        problems.append(err)
        return None


def _scan(scene: Path, problems: List[SceneDataError], notes: List[str],
          skip_folders: Sequence[str] = ()) -> Optional[SceneInventory]:
    scene = Path(scene)
    if not scene.is_dir():
        problems.append(SceneDataError(scene, "scene folder does not exist"))
        return None
    meta = _attempt(problems, read_scene_json, scene) or SceneMeta(path=scene / SCENE_JSON)
    images = _attempt(problems, list_images, scene) or {}
    sizes: Dict[str, Tuple[int, int]] = {}
    for stem, path in images.items():
        hw = _attempt(problems, image_size, path)
        if hw is not None:
            sizes[stem] = hw
    sparse_dir = _attempt(problems, find_sparse_dir, scene)
    sparse_format = sparse_model_format(sparse_dir) if sparse_dir is not None else None

    maps: Dict[str, Dict[str, Path]] = {}
    missing: List[str] = []
    ignored: List[Path] = []
    for folder_name in OPTIONAL_MAP_DIRS:
        folder = scene / folder_name
        if folder_name in skip_folders:
            continue
        if not folder.is_dir():
            missing.append(folder_name)
            notes.append(missing_folder_message(folder))
            continue
        try:
            files, skipped = _list_stems(folder, MAP_EXTENSIONS[folder_name])
        except SceneDataError as err:
            problems.append(err)
            continue
        ignored += skipped
        maps[folder_name] = files
        orphans = sorted(set(files) - set(images))
        if orphans and images:
            problems.append(SceneDataError(
                folder, f"{len(orphans)} file(s) have no matching image in images/: {_few(orphans)}"))
        absent = sorted(set(images) - set(files))
        if absent:
            problems.append(SceneDataError(
                folder, f"incomplete: no {'/'.join(MAP_EXTENSIONS[folder_name])} file for {len(absent)} of "
                f"{len(images)} image(s): {_few(absent)}"))
        for stem in sorted(set(files) & set(sizes)):
            hw = _attempt(problems, check_map_header, files[stem], folder_name)
            if hw is not None and hw != sizes[stem]:
                problems.append(SceneDataError(
                    files[stem], f"wrong size: {hw[0]}x{hw[1]} (HxW), its image {images[stem].name} is "
                    f"{sizes[stem][0]}x{sizes[stem][1]}"))
    for path in ignored:
        notes.append(f"{path}: ignored (unsupported extension, expected {'/'.join(MAP_EXTENSIONS[path.parent.name])})")
    gt_mesh = scene / GT_MESH
    return SceneInventory(
        root=scene, meta=meta, images=images, image_sizes=sizes, sparse_dir=sparse_dir,
        sparse_format=sparse_format, maps=maps, missing_folders=missing,
        gt_mesh=gt_mesh if gt_mesh.is_file() else None, ignored_files=ignored,
    )


def _few(items: Sequence[str], n: int = 5) -> str:
    shown = ", ".join(f"'{s}'" for s in items[:n])
    return shown + (f", ... ({len(items) - n} more)" if len(items) > n else "")


def scan_scene(scene: Path) -> SceneInventory:
    """Checks the folder structure (files present and complete, sizes from headers); warns once per
    missing optional folder. Raises SceneDataError on the first problem (mentioning how many more)."""
    problems: List[SceneDataError] = []
    notes: List[str] = []
    inventory = _scan(Path(scene), problems, notes)
    if problems:
        raise _combined_error(problems)
    for note in notes:
        warnings.warn(note, SceneDataWarning, stacklevel=2)
    assert inventory is not None
    return inventory


def validate_scene(scene: Path, decode: bool = True, skip_folders: Sequence[str] = ()) -> ValidationReport:
    """Everything `scan_scene` checks, plus the sparse model and (`decode`) a full read of every image and map.
    Collects every problem instead of stopping at the first; emits no warnings (they are in the report).
    `skip_folders`: optional map folders not to look at (their loss is switched off)."""
    scene = Path(scene)
    problems: List[SceneDataError] = []
    notes: List[str] = []
    inventory = _scan(scene, problems, notes, skip_folders)
    report = ValidationReport(scene=scene, inventory=inventory, problems=problems, warnings=notes)
    if inventory is None:
        return report
    if inventory.sparse_dir is not None:
        model = _attempt(problems, read_colmap_model, inventory.sparse_dir)
        if model is not None:
            report.model = model
            problems += check_model_against_images(model, inventory.sparse_dir, inventory.images, inventory.image_sizes)
            registered = {Path(view.name).stem for view in model.views}
            unregistered = sorted(set(inventory.images) - registered)
            if unregistered:
                notes.append(f"{scene / IMAGES_DIR}: {len(unregistered)} image(s) are not in the sparse model and "
                             f"will be ignored: {_few(unregistered)}")
    if not decode:
        return report
    flagged = {p.path for p in problems if p.path is not None}
    for stem, path in inventory.images.items():
        if path not in flagged:
            _attempt(problems, read_image, path)
    for folder_name, files in inventory.maps.items():
        reader = MAP_READERS[folder_name]
        for stem, path in files.items():
            if path in flagged or stem not in inventory.image_sizes:
                continue
            _attempt(problems, reader, path, inventory.image_sizes[stem])
    return report


def check_scene_files(scene: Path, skip_folders: Sequence[str] = ()) -> None:
    """The checks that need no decoding, on every file of the scene (all views, held-out ones included):
    folder layout, the whole sparse model, image and map headers (size, rank, channels, dtype, truncation).
    Raises SceneDataError with the first problem and how many more; training runs it before anything else."""
    validate_scene(scene, decode=False, skip_folders=skip_folders).raise_if_problems()
