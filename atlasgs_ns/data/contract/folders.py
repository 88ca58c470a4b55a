"""Folder contents: images and per-image map files keyed by stem, and the notice for an absent optional folder."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

from atlasgs_ns.data.contract.constants import IMAGE_EXTENSIONS, IMAGES_DIR, LOSSES_OFF_WHEN_MISSING, MAP_EXTENSIONS
from atlasgs_ns.data.contract.errors import SceneDataError, SceneDataWarning


def _list_stems(folder: Path, extensions: Sequence[str]) -> Tuple[Dict[str, Path], List[Path]]:
    """Files of `folder` with one of `extensions` (case-insensitive) keyed by stem, plus ignored files.

    Raises when one stem appears with two extensions (which one is meant would be a guess).
    """
    found: Dict[str, Path] = {}
    ignored: List[Path] = []
    for path in sorted(folder.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        if path.suffix.lower() not in extensions:
            ignored.append(path)
            continue
        if path.stem in found:
            raise SceneDataError(path, f"duplicate stem '{path.stem}': also {found[path.stem].name}; keep one")
        found[path.stem] = path
    return found, ignored


def list_images(scene: Path) -> Dict[str, Path]:
    """SCENE/images/<stem>.png|jpg|jpeg keyed by stem."""
    folder = Path(scene) / IMAGES_DIR
    if not folder.is_dir():
        raise SceneDataError(folder, "missing: the scene needs an images/ folder")
    images, _ = _list_stems(folder, IMAGE_EXTENSIONS)
    if not images:
        raise SceneDataError(folder, f"no images ({'/'.join(IMAGE_EXTENSIONS)}) found")
    return images


def list_map_files(folder: Path) -> Dict[str, Path]:
    """The per-image maps of one optional folder (semantics/, depth_priors/, normal_priors/) keyed by stem."""
    folder = Path(folder)
    if folder.name not in MAP_EXTENSIONS:
        raise ValueError(f"{folder}: not one of the map folders {list(MAP_EXTENSIONS)}")
    files, _ = _list_stems(folder, MAP_EXTENSIONS[folder.name])
    return files


def missing_folder_message(folder: Path) -> str:
    folder = Path(folder)
    return f"{folder}: not found, {LOSSES_OFF_WHEN_MISSING[folder.name]} switched off"


def warn_missing_folder(folder: Path) -> None:
    """One warning saying which loss is off because an optional map folder is absent."""
    warnings.warn(missing_folder_message(folder), SceneDataWarning, stacklevel=2)

