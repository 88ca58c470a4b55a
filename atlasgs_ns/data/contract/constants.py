"""Constants of the scene directory contract v1: class ids, folder and file names, extensions, tolerances."""

from __future__ import annotations

from typing import Dict, Optional, Tuple

CLASS_NAMES: Tuple[str, ...] = ("other", "wall", "floor", "ceiling")
NUM_CLASSES = 4
IGNORE_LABEL = 255
VALID_LABELS = frozenset(range(NUM_CLASSES)) | {IGNORE_LABEL}

IMAGES_DIR = "images"
SEMANTICS_DIR = "semantics"
DEPTH_DIR = "depth_priors"
NORMALS_DIR = "normal_priors"
OPTIONAL_MAP_DIRS: Tuple[str, ...] = (SEMANTICS_DIR, DEPTH_DIR, NORMALS_DIR)
SCENE_JSON = "scene.json"
GT_MESH = "gt/mesh.ply"
SPARSE_DIR_CANDIDATES: Tuple[str, ...] = ("sparse/0", "colmap/sparse/0")
SPARSE_FILES: Tuple[str, ...] = ("cameras", "images", "points3D")

IMAGE_EXTENSIONS: Tuple[str, ...] = (".png", ".jpg", ".jpeg")
MAP_EXTENSIONS: Dict[str, Tuple[str, ...]] = {
    SEMANTICS_DIR: (".png", ".npy", ".npz"),
    DEPTH_DIR: (".npy", ".npz"),
    NORMALS_DIR: (".npy", ".npz", ".png"),
}
LOSSES_OFF_WHEN_MISSING: Dict[str, str] = {
    SEMANTICS_DIR: "semantic loss, semantic plane initialisation and the Atlanta-world losses",
    DEPTH_DIR: "depth prior loss",
    NORMALS_DIR: "normal prior loss",
}

SUPPORTED_CAMERA_MODELS: Tuple[str, ...] = ("SIMPLE_PINHOLE", "PINHOLE")
SCENE_KINDS: Tuple[str, ...] = ("indoor", "urban")
DEPTH_PRIOR_KINDS: Tuple[str, ...] = ("depth", "disparity")
UNITS_TO_METERS: Dict[str, Optional[float]] = {"meters": 1.0, "centimeters": 0.01, "millimeters": 0.001, "unknown": None}
UNIT_ALIASES: Dict[str, str] = {"m": "meters", "metres": "meters", "meter": "meters", "metre": "meters",
                                "cm": "centimeters", "mm": "millimeters"}

PROB_SUM_TOL = 1e-2
NORMAL_UNIT_TOL = 1e-2
PNG_NORMAL_TOL = 0.1
_NEGATIVE_TOL = 1e-6  # float rounding below zero that is still accepted (and clipped) for probabilities
