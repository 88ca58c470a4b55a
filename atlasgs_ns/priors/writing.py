"""Atomic writes of prior maps and of scene.json.

Maps are written to a hidden temporary file in their folder (the contract ignores dot-files) and
moved into place with os.replace. A `MapWriter` can defer the moves to `commit()`, so that a run that
changes what the maps mean (depth -> disparity) never leaves a half-converted folder behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, List, Tuple

import cv2
import numpy as np

from atlasgs_ns.data.contract import MAP_EXTENSIONS, SCENE_JSON, SceneDataError, read_scene_json
from atlasgs_ns.file_modes import replace_atomically

TMP_PREFIX = ".atlasgs-priors-"


def _encode(path: Path, data: np.ndarray) -> bytes:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        import io

        buffer = io.BytesIO()
        np.save(buffer, np.ascontiguousarray(data), allow_pickle=False)
        return buffer.getvalue()
    if suffix == ".png":
        image = cv2.cvtColor(data, cv2.COLOR_RGB2BGR) if data.ndim == 3 else data
        ok, encoded = cv2.imencode(".png", image)
        if not ok:
            raise SceneDataError(path, "PNG encoding failed")
        return encoded.tobytes()
    raise ValueError(f"{path}: only .npy and .png maps are written")


class MapWriter:
    """Writes <folder>/<stem>.<ext> maps (RGB arrays for colour PNGs); replaces a stem's file of another
    extension (e.g. labels .png by probabilities .npy) only at the same time as its new file lands."""

    def __init__(self, folder: Path, defer: bool = False):
        self.folder = Path(folder)
        self.defer = defer
        self.pending: List[Tuple[Path, Path]] = []
        self.folder.mkdir(parents=True, exist_ok=True)
        for stale in self.folder.glob(f"{TMP_PREFIX}*"):  # left by an interrupted run
            stale.unlink()

    def write(self, stem: str, ext: str, data: np.ndarray) -> Path:
        path = self.folder / f"{stem}{ext}"
        tmp = self.folder / f"{TMP_PREFIX}{stem}{ext}.{os.getpid()}"
        tmp.write_bytes(_encode(path, data))
        self.pending.append((tmp, path))
        if not self.defer:
            self.commit()
        return path

    def commit(self) -> None:
        for tmp, path in self.pending:
            for other in MAP_EXTENSIONS.get(self.folder.name, ()):
                twin = path.with_suffix(other)
                if other != path.suffix and twin.exists():
                    twin.unlink()
            os.replace(tmp, path)
        self.pending = []

    def discard(self) -> None:
        for tmp, _ in self.pending:
            tmp.unlink(missing_ok=True)
        self.pending = []


def update_scene_json(scene: Path, updates: Dict[str, object], provenance: Dict[str, str]) -> Path:
    """Sets top-level `updates` and merges `provenance` into the "priors" object of SCENE/scene.json,
    keeping every other key; creates the file when absent. Written atomically."""
    path = Path(scene) / SCENE_JSON
    read_scene_json(scene)  # refuses a malformed file before touching it
    data = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    data.update(updates)
    priors = data.get("priors") if isinstance(data.get("priors"), dict) else {}
    data["priors"] = {**priors, **provenance}
    replace_atomically(path, (json.dumps(data, indent=2) + "\n").encode("utf-8"))
    return path
