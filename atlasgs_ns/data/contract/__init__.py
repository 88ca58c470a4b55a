"""Scene directory contract v1 (docs/data.md): one namespace for its readers.

Every reader checks what it reads against the contract and raises `SceneDataError` naming the file and
the problem. The modules, one job each:
  constants       class ids, folder and file names, extensions, tolerances
  errors          SceneDataError, SceneDataWarning
  scene_json      scene.json (kind, units, depth-prior kind)
  folders         images and per-image map files keyed by stem; the absent-folder notice
  colmap_binary   bounds-checked walk over COLMAP .bin files (truncation is an error, not a crash)
  sparse_model    where the COLMAP model is, its format, and the one reader of it with every check
  file_decoding   image and array files: completeness, decoding, sizes and headers
  map_readers     semantic labels, depth and normal priors (the decisions the contract leaves open)
  validation      whole-scene inventory and validation (`scan_scene`, `validate_scene`, `check_scene_files`)
  scene_kind      the scene kind a method trains with, from scene.json and the method's own kind
"""

from atlasgs_ns.data.contract.constants import (
    CLASS_NAMES, DEPTH_DIR, DEPTH_PRIOR_KINDS, GT_MESH, IGNORE_LABEL, IMAGE_EXTENSIONS, IMAGES_DIR,
    LOSSES_OFF_WHEN_MISSING, MAP_EXTENSIONS, NORMAL_UNIT_TOL, NORMALS_DIR, NUM_CLASSES, OPTIONAL_MAP_DIRS,
    PNG_NORMAL_TOL, PROB_SUM_TOL, SCENE_JSON, SCENE_KINDS, SEMANTICS_DIR, SPARSE_DIR_CANDIDATES, SPARSE_FILES,
    SUPPORTED_CAMERA_MODELS, UNIT_ALIASES, UNITS_TO_METERS, VALID_LABELS)
from atlasgs_ns.data.contract.errors import SceneDataError, SceneDataWarning
from atlasgs_ns.data.contract.file_decoding import image_size, peek_map_hw, read_image
from atlasgs_ns.data.contract.folders import list_images, list_map_files, missing_folder_message, warn_missing_folder
from atlasgs_ns.data.contract.map_readers import (
    MAP_READERS, check_map_header, encode_normal_png, read_depth_prior, read_normal_prior, read_semantics)
from atlasgs_ns.data.contract.scene_json import SceneMeta, read_scene_json
from atlasgs_ns.data.contract.scene_kind import SceneKind, resolve_scene_kind
from atlasgs_ns.data.contract.sparse_model import (
    ColmapCamera, ColmapModel, ColmapView, check_model_against_images, find_sparse_dir, read_colmap_model,
    sparse_model_format)
from atlasgs_ns.data.contract.validation import (
    SceneInventory, ValidationReport, check_scene_files, scan_scene, validate_scene)

__all__ = [
    "CLASS_NAMES", "DEPTH_DIR", "DEPTH_PRIOR_KINDS", "GT_MESH", "IGNORE_LABEL", "IMAGE_EXTENSIONS", "IMAGES_DIR",
    "LOSSES_OFF_WHEN_MISSING", "MAP_EXTENSIONS", "NORMAL_UNIT_TOL", "NORMALS_DIR", "NUM_CLASSES", "OPTIONAL_MAP_DIRS",
    "PNG_NORMAL_TOL", "PROB_SUM_TOL", "SCENE_JSON", "SCENE_KINDS", "SEMANTICS_DIR", "SPARSE_DIR_CANDIDATES",
    "SPARSE_FILES", "SUPPORTED_CAMERA_MODELS", "UNIT_ALIASES", "UNITS_TO_METERS", "VALID_LABELS",
    "SceneDataError", "SceneDataWarning", "image_size", "peek_map_hw", "read_image", "list_images", "list_map_files",
    "missing_folder_message", "warn_missing_folder", "MAP_READERS", "check_map_header", "encode_normal_png",
    "read_depth_prior", "read_normal_prior", "read_semantics", "SceneMeta", "read_scene_json", "SceneKind",
    "resolve_scene_kind", "ColmapCamera", "ColmapModel", "ColmapView", "check_model_against_images",
    "find_sparse_dir", "read_colmap_model", "sparse_model_format", "SceneInventory", "ValidationReport",
    "check_scene_files", "scan_scene", "validate_scene",
]
