"""Scene directory contract v1 (DESIGN.md section 2): constants, paths, readers and validators.

Every reader checks what it reads against the contract and raises `SceneDataError` naming the file
and the problem. `scan_scene` checks the folder structure (cheap: file lists and headers only),
`validate_scene` additionally decodes every file and collects *all* problems for `atlasgs-check-data`.

Decisions the contract leaves open (documented here, tested in tests/test_contract.py):
- Soft semantic labels: a pixel whose 4 probabilities are all zero is "ignore"; every other pixel must
  sum to 1 (within PROB_SUM_TOL).
- PNG normal maps: pure black (0, 0, 0) is "invalid". It decodes to (-1, -1, -1), which no unit normal
  can quantise to, so it is unambiguous (mid-grey, the encoding of the zero vector, is not: 127 and 128
  are both plausible). Valid pixels are renormalised after decoding; a decoded norm further than
  PNG_NORMAL_TOL from 1 (8-bit quantisation gives < 0.01) means the file is not a normal map.
- Depth priors must be [H, W]; [H, W, 1] or [1, H, W] is rejected rather than guessed.
pycolmap is imported lazily (only `read_sparse_model` needs it), so the readers work without it.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import cv2
import numpy as np

# ----------------------------------------------------------------------------------------------
# Constants
# ----------------------------------------------------------------------------------------------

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


class SceneDataError(ValueError):
    """A scene file breaks the contract. The message always starts with the offending path.

    `SceneDataError(path, problem)` formats "path: problem"; `SceneDataError(message)` keeps the message
    as is (for callers that format it themselves).
    """

    def __init__(self, path_or_message, problem: Optional[str] = None):
        if problem is None:
            self.path: Optional[Path] = None
            self.problem = str(path_or_message)
            super().__init__(str(path_or_message))
        else:
            self.path = Path(path_or_message)
            self.problem = problem
            super().__init__(f"{path_or_message}: {problem}")


class SceneDataWarning(UserWarning):
    """An optional part of the scene is missing; the matching loss is switched off."""


# ----------------------------------------------------------------------------------------------
# scene.json
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneMeta:
    kind: Literal["indoor", "urban"] = "indoor"
    units: str = "meters"
    """Canonical unit name, one of UNITS_TO_METERS."""
    depth_prior: Literal["depth", "disparity"] = "depth"
    path: Optional[Path] = None
    """scene.json, or None when the scene has none (all defaults)."""
    extra: Dict[str, object] = field(default_factory=dict)
    """Keys the contract does not define (e.g. generator parameters), kept as read."""

    @property
    def meters_per_unit(self) -> Optional[float]:
        return UNITS_TO_METERS[self.units]


def _choice(path: Path, data: dict, key: str, allowed: Sequence[str], default: str) -> str:
    value = data.get(key, default)
    if not isinstance(value, str):
        raise SceneDataError(path, f'"{key}" must be a string, one of {list(allowed)}; got {value!r}')
    if value not in allowed:
        raise SceneDataError(path, f'unknown "{key}" value {value!r}; expected one of {list(allowed)}')
    return value


def read_scene_json(scene: Path) -> SceneMeta:
    """Reads SCENE/scene.json; a missing file means all defaults (indoor, meters, depth)."""
    path = Path(scene) / SCENE_JSON
    if not path.exists():
        return SceneMeta()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise SceneDataError(path, f"not UTF-8 text ({err})") from None
    except json.JSONDecodeError as err:
        raise SceneDataError(path, f"invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    if not isinstance(data, dict):
        raise SceneDataError(path, f"must hold a JSON object, got {type(data).__name__}")
    kind = _choice(path, data, "kind", SCENE_KINDS, "indoor")
    depth_prior = _choice(path, data, "depth_prior", DEPTH_PRIOR_KINDS, "depth")
    units = data.get("units", "meters")
    if not isinstance(units, str):
        raise SceneDataError(path, f'"units" must be a string; got {units!r}')
    units = UNIT_ALIASES.get(units.lower(), units.lower())
    if units not in UNITS_TO_METERS:
        raise SceneDataError(path, f'unknown "units" value {data["units"]!r}; expected one of {list(UNITS_TO_METERS)}')
    extra = {k: v for k, v in data.items() if k not in ("kind", "units", "depth_prior")}
    return SceneMeta(kind=kind, units=units, depth_prior=depth_prior, path=path, extra=extra)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# Folders and file lists
# ----------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------
# Sparse model
# ----------------------------------------------------------------------------------------------


def sparse_model_format(sparse_dir: Path) -> Literal["bin", "txt"]:
    """'bin' or 'txt' for a folder holding cameras, images and points3D in one format (bin preferred)."""
    sparse_dir = Path(sparse_dir)
    for ext in ("bin", "txt"):
        if all((sparse_dir / f"{name}.{ext}").is_file() for name in SPARSE_FILES):
            return ext  # type: ignore[return-value]
    present = sorted(p.name for p in sparse_dir.iterdir() if p.stem in SPARSE_FILES) if sparse_dir.is_dir() else []
    raise SceneDataError(
        sparse_dir,
        "incomplete COLMAP model: needs cameras, images and points3D, all .bin or all .txt; "
        f"found {present or 'none of them'}",
    )


def find_sparse_dir(scene: Path) -> Path:
    """SCENE/sparse/0, else SCENE/colmap/sparse/0 (as ns-process-data writes); it must hold a full model."""
    scene = Path(scene)
    for candidate in SPARSE_DIR_CANDIDATES:
        folder = scene / candidate
        if folder.is_dir():
            sparse_model_format(folder)
            return folder
    tried = " or ".join(str(scene / c) for c in SPARSE_DIR_CANDIDATES)
    raise SceneDataError(scene, f"no COLMAP sparse model: expected {tried}")


class _BinaryCursor:
    """Bounds-checked little-endian reads over a COLMAP .bin file (pycolmap aborts on truncated files)."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.offset = 0

    def need(self, nbytes: int, what: str) -> None:
        if nbytes < 0 or self.offset + nbytes > len(self.data):
            raise SceneDataError(
                self.path,
                f"truncated or corrupt COLMAP binary: {what} needs {nbytes} bytes at byte {self.offset} "
                f"of {len(self.data)}",
            )

    def read(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        self.need(size, what)
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def skip(self, nbytes: int, what: str) -> None:
        self.need(nbytes, what)
        self.offset += nbytes

    def count(self, min_record_bytes: int, what: str) -> int:
        (n,) = self.read("Q", f"number of {what}")
        self.need(n * min_record_bytes, f"{n} {what}")
        return n

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise SceneDataError(
                self.path, f"corrupt COLMAP binary: {len(self.data) - self.offset} unexpected bytes after the last record"
            )


def _camera_num_params(model_id: int, path: Path) -> int:
    import pycolmap

    try:
        camera = pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1)
    except (ValueError, TypeError):
        raise SceneDataError(path, f"corrupt COLMAP binary: unknown camera model id {model_id}") from None
    return len(camera.params)


def _check_colmap_binary(sparse_dir: Path) -> None:
    """Walks every record of the .bin files so truncation is reported instead of crashing pycolmap."""
    path = sparse_dir / "cameras.bin"
    cur = _BinaryCursor(path)
    for _ in range(cur.count(24, "cameras")):
        _, model_id, _, _ = cur.read("IiQQ", "camera record")
        cur.skip(8 * _camera_num_params(model_id, path), "camera parameters")
    cur.finish()

    cur = _BinaryCursor(sparse_dir / "images.bin")
    for _ in range(cur.count(73, "images")):
        cur.skip(64, "image pose record")
        end = cur.data.find(b"\0", cur.offset)
        if end < 0:
            cur.need(len(cur.data) + 1 - cur.offset, "image name")
        cur.offset = end + 1
        (num_points2d,) = cur.read("Q", "number of 2D points")
        cur.skip(24 * num_points2d, f"{num_points2d} 2D points")
    cur.finish()

    cur = _BinaryCursor(sparse_dir / "points3D.bin")
    for _ in range(cur.count(51, "3D points")):
        cur.skip(43, "3D point record")
        (track_length,) = cur.read("Q", "track length")
        cur.skip(8 * track_length, f"track of {track_length} elements")
    cur.finish()

    if (sparse_dir / "rigs.bin").is_file():
        cur = _BinaryCursor(sparse_dir / "rigs.bin")
        for _ in range(cur.count(8, "rigs")):
            _, num_sensors = cur.read("II", "rig record")
            if num_sensors > 0:
                cur.skip(8, "reference sensor")
            for _ in range(max(int(num_sensors) - 1, 0)):
                _, _, has_pose = cur.read("iIB", "rig sensor")
                cur.skip(56 if has_pose else 0, "sensor pose")
        cur.finish()
    if (sparse_dir / "frames.bin").is_file():
        cur = _BinaryCursor(sparse_dir / "frames.bin")
        for _ in range(cur.count(68, "frames")):
            cur.skip(64, "frame record")
            (num_data,) = cur.read("I", "number of frame data ids")
            cur.skip(16 * num_data, "frame data ids")
        cur.finish()


def read_sparse_model(sparse_dir: Path):
    """Reads and checks the COLMAP model in `sparse_dir` -> pycolmap.Reconstruction.

    Checks: files complete and not truncated, only SIMPLE_PINHOLE/PINHOLE cameras, at least one
    registered image and one 3D point, finite positions, and every observation listed in images.*
    backed by a 3D point in points3D.* (catches a text file cut at a line boundary).
    """
    import pycolmap

    sparse_dir = Path(sparse_dir)
    fmt = sparse_model_format(sparse_dir)
    if fmt == "bin":
        _check_colmap_binary(sparse_dir)
    rec = pycolmap.Reconstruction()
    try:
        rec.read_binary(str(sparse_dir)) if fmt == "bin" else rec.read_text(str(sparse_dir))
    except Exception as err:  # pycolmap raises ValueError/IndexError/RuntimeError on malformed files
        raise SceneDataError(sparse_dir, f"cannot read the COLMAP {fmt} model ({type(err).__name__}: {err})") from None

    cameras_file, images_file, points_file = (sparse_dir / f"{n}.{fmt}" for n in SPARSE_FILES)
    for camera_id, camera in rec.cameras.items():
        if camera.model_name not in SUPPORTED_CAMERA_MODELS:
            raise SceneDataError(
                cameras_file,
                f"camera {camera_id} has model {camera.model_name}; only undistorted "
                f"{'/'.join(SUPPORTED_CAMERA_MODELS)} cameras are supported (run `colmap image_undistorter`)",
            )
    if rec.num_reg_images() == 0:
        raise SceneDataError(images_file, "the model has no registered images")
    if rec.num_points3D() == 0:
        raise SceneDataError(points_file, "the model has no 3D points (SfM points seed the Gaussians)")
    xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64)
    if not np.isfinite(xyz).all():
        raise SceneDataError(points_file, f"{int((~np.isfinite(xyz)).any(1).sum())} 3D points have non-finite positions")
    seen_in_images = sum(int(im.num_points3D) for im in rec.images.values())
    in_tracks = sum(int(p.track.length()) for p in rec.points3D.values())
    if seen_in_images != in_tracks:
        raise SceneDataError(
            points_file,
            f"inconsistent with {images_file.name}: the images list {seen_in_images} observations of 3D points, "
            f"the tracks {in_tracks} (truncated file?)",
        )
    return rec


def check_model_against_images(rec, sparse_dir: Path, images: Dict[str, Path],
                               image_sizes: Dict[str, Tuple[int, int]]) -> List[SceneDataError]:
    """Every registered image must have a file in images/ whose size equals its camera's size."""
    problems: List[SceneDataError] = []
    images_file = Path(sparse_dir) / ("images.bin" if (Path(sparse_dir) / "images.bin").is_file() else "images.txt")
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        stem = Path(image.name).stem
        if stem not in images:
            problems.append(SceneDataError(images_file, f"registered image '{image.name}' has no file in images/"))
            continue
        camera = rec.cameras[image.camera_id]
        hw = image_sizes.get(stem)
        if hw is not None and hw != (camera.height, camera.width):
            problems.append(SceneDataError(
                images[stem],
                f"image is {hw[0]}x{hw[1]} (HxW) but its camera {image.camera_id} in {images_file.name} is "
                f"{camera.height}x{camera.width}; images must not be resized",
            ))
    return problems


# ----------------------------------------------------------------------------------------------
# Low-level file reading
# ----------------------------------------------------------------------------------------------


def _read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as err:
        raise SceneDataError(path, f"cannot read file ({err.strerror or err})") from None


def _fully_decodes_with_pil(data: bytes) -> bool:
    import io

    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
        return True
    except (OSError, SyntaxError, ValueError):
        return False


def _check_complete(path: Path, data: bytes) -> None:
    """PNG must end with its IEND chunk, JPEG with its end-of-image marker; otherwise it was cut short
    (cv2 decodes a cut JPEG without complaint). Files with trailing bytes after the end marker are
    accepted when PIL can decode them fully."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise SceneDataError(path, "not a PNG file (bad signature)")
        if b"IEND" not in data[-16:] and not _fully_decodes_with_pil(data):
            raise SceneDataError(path, "truncated PNG file (no IEND chunk at the end)")
    elif suffix in (".jpg", ".jpeg"):
        if not data.startswith(b"\xff\xd8"):
            raise SceneDataError(path, "not a JPEG file (bad signature)")
        if b"\xff\xd9" not in data[-64:] and not _fully_decodes_with_pil(data):
            raise SceneDataError(path, "truncated JPEG file (no end-of-image marker)")


def _decode_image(path: Path, flags: int) -> np.ndarray:
    data = _read_bytes(path)
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise SceneDataError(path, "cannot be decoded as an image (corrupt file)")
    return image


def _check_complete_cheap(path: Path) -> None:
    """`_check_complete` from the first and last bytes; the whole file is read only when they look wrong."""
    suffix = path.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        return
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, f.seek(0, os.SEEK_END) - 64))
            tail = f.read()
    except OSError as err:
        raise SceneDataError(path, f"cannot read file ({err.strerror or err})") from None
    signature, marker, window = ((b"\x89PNG\r\n\x1a\n", b"IEND", 16) if suffix == ".png" else (b"\xff\xd8", b"\xff\xd9", 64))
    if not head.startswith(signature) or marker not in tail[-window:]:
        _check_complete(path, _read_bytes(path))


def image_size(path: Path) -> Tuple[int, int]:
    """(H, W) of an image or PNG map from its header (no decoding); a file cut short is an error."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            width, height = image.size
    except (OSError, UnidentifiedImageError, SyntaxError) as err:
        _check_complete(Path(path), _read_bytes(path))  # names truncation when that is the cause
        raise SceneDataError(path, f"cannot be read as an image, corrupt or not an image ({err})") from None
    _check_complete_cheap(Path(path))
    return int(height), int(width)


def read_image(path: Path) -> np.ndarray:
    """uint8 RGB [H, W, 3] (grey images are expanded, alpha is dropped)."""
    image = _decode_image(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _load_array(path: Path) -> np.ndarray:
    """The array of a .npy file, or the single array of a .npz file."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.files)
            if len(keys) != 1:
                raise SceneDataError(path, f"a .npz map must hold exactly one array, found {len(keys)}: {keys}")
            return archive[keys[0]]
    except SceneDataError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as err:
        raise SceneDataError(path, f"cannot be loaded, truncated or corrupt ({type(err).__name__}: {err})") from None


def _read_npy_header(f, path: Path, available: Optional[int]) -> Tuple[Tuple[int, ...], np.dtype]:
    """(shape, dtype) of the .npy stream `f` from its header; `available`: the stream's size in bytes, which
    must hold all the data the header announces (a file cut short is caught without reading it)."""
    version = np.lib.format.read_magic(f)
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in readers:
        array = _load_array(path)  # rare format 3.0: read it whole
        return tuple(array.shape), array.dtype
    shape, _, dtype = readers[version](f)
    if available is not None and not dtype.hasobject:
        needed = f.tell() + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if available < needed:
            raise SceneDataError(path, f"truncated or corrupt: its header announces a {tuple(shape)} {dtype} "
                                 f"array, {needed} bytes in all, but it has {available} bytes")
    return tuple(shape), dtype


def _peek_array_header(path: Path) -> Tuple[Tuple[int, ...], np.dtype]:
    """(shape, dtype) of a .npy/.npz array from its header only; a truncated file is an error."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            with open(path, "rb") as f:
                return _read_npy_header(f, path, path.stat().st_size)
        with zipfile.ZipFile(path) as archive:
            infos = [i for i in archive.infolist() if i.filename.endswith(".npy")]
            if len(infos) != 1:
                keys = [i.filename[:-4] for i in infos]
                raise SceneDataError(path, f"a .npz map must hold exactly one array, found {len(keys)}: {keys}")
            with archive.open(infos[0]) as f:
                return _read_npy_header(f, path, infos[0].file_size)
    except SceneDataError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as err:
        raise SceneDataError(path, f"cannot be loaded, truncated or corrupt ({type(err).__name__}: {err})") from None


def _peek_array_shape(path: Path) -> Tuple[int, ...]:
    """Shape of a .npy/.npz array from its header only."""
    return _peek_array_header(path)[0]


def peek_map_hw(path: Path) -> Tuple[int, int]:
    """(H, W) of a per-image map from its header (PNG or npy/npz), for cheap size checks."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        return image_size(path)
    shape = _peek_array_shape(path)
    if len(shape) < 2:
        raise SceneDataError(path, f"expected an [H, W, ...] array, got shape {shape}")
    return int(shape[0]), int(shape[1])


# What each map folder's files must look like, checked from their headers: array rank and last dimension
# (None: [H, W]) for npy/npz, PIL modes for PNG.
_ARRAY_LAYOUT: Dict[str, Tuple[int, Optional[int], str]] = {
    SEMANTICS_DIR: (3, NUM_CLASSES, f"[H, W, {NUM_CLASSES}] class probabilities"),
    DEPTH_DIR: (2, None, "[H, W]"),
    NORMALS_DIR: (3, 3, "[H, W, 3] normals"),
}
_PNG_MODES: Dict[str, Tuple[Tuple[str, ...], str]] = {
    SEMANTICS_DIR: (("L", "P", "1"), "a single-channel 8-bit label PNG"),
    NORMALS_DIR: (("RGB",), "an 8-bit RGB normal PNG"),
}


def check_map_header(path: Path, folder: str) -> Tuple[int, int]:
    """Checks a map of `folder` from its header only (format, rank, channels, dtype, not truncated) -> (H, W).

    The same rules as the readers below, without decoding: cheap enough to run on every file before training."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        from PIL import Image

        hw = image_size(path)
        modes, what = _PNG_MODES[folder]
        with Image.open(path) as image:
            mode = image.mode
        if mode not in modes:
            raise SceneDataError(path, f"PNG mode {mode}: expected {what}")
        return hw
    shape, dtype = _peek_array_header(path)
    rank, channels, what = _ARRAY_LAYOUT[folder]
    if len(shape) != rank or (channels is not None and shape[-1] != channels):
        raise SceneDataError(path, f"wrong shape {shape}: expected {what}")
    if not np.issubdtype(dtype, np.floating):
        raise SceneDataError(path, f"wrong dtype {dtype}: expected a float array")
    return int(shape[0]), int(shape[1])


def _check_hw(path: Path, shape: Tuple[int, ...], hw: Tuple[int, int], expected: str) -> None:
    if tuple(shape[:2]) != tuple(hw):
        raise SceneDataError(path, f"wrong size: shape {tuple(shape)}, expected {expected} with H, W = {tuple(hw)} (its image)")


def _check_float(path: Path, array: np.ndarray) -> None:
    if not np.issubdtype(array.dtype, np.floating):
        raise SceneDataError(path, f"wrong dtype {array.dtype}: expected a float array")


def _first_pixel(mask: np.ndarray) -> str:
    y, x = np.argwhere(mask)[0][:2]
    return f"first at (row {y}, col {x})"


# ----------------------------------------------------------------------------------------------
# Per-image map readers
# ----------------------------------------------------------------------------------------------


def _decode_label_png(path: Path) -> np.ndarray:
    """Label PNG -> its stored values; palette PNGs give their indices (cv2 would expand the colours)."""
    data = _read_bytes(path)
    _check_complete(path, data)
    is_palette = len(data) > 25 and data[12:16] == b"IHDR" and data[25] == 3
    if is_palette:
        import io

        from PIL import Image

        with Image.open(io.BytesIO(data)) as image:
            return np.array(image)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SceneDataError(path, "cannot be decoded as an image (corrupt file)")
    return image


def read_semantics(path: Path, hw: Tuple[int, int]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Semantic pseudo-labels -> (labels uint8 [H, W] with 255 = ignore, probs float32 [H, W, 4] or None).

    PNG: single-channel (or palette) uint8 labels in {0, 1, 2, 3, 255}. npy/npz: float [H, W, 4] probabilities in
    CLASS_NAMES order; labels are their argmax, and all-zero pixels are ignore.
    """
    path = Path(path)
    if path.suffix.lower() == ".png":
        labels = _decode_label_png(path)
        if labels.dtype != np.uint8:
            raise SceneDataError(path, f"wrong dtype {labels.dtype}: semantic PNGs must be 8-bit")
        if labels.ndim != 2:
            raise SceneDataError(path, f"expected a single-channel label PNG, got {labels.shape[2]} channels")
        _check_hw(path, labels.shape, hw, "[H, W]")
        bad = ~np.isin(labels, np.array(sorted(VALID_LABELS), dtype=np.uint8))
        if bad.any():
            values = np.unique(labels[bad])
            raise SceneDataError(
                path, f"labels out of range: {int(bad.sum())} pixels have values {values[:8].tolist()}, "
                f"allowed are 0-{NUM_CLASSES - 1} and {IGNORE_LABEL} (ignore); {_first_pixel(bad)}"
            )
        return labels, None

    probs = _load_array(path)
    _check_float(path, probs)
    if probs.ndim != 3 or probs.shape[2] != NUM_CLASSES:
        raise SceneDataError(path, f"wrong shape {probs.shape}: expected [H, W, {NUM_CLASSES}] class probabilities")
    _check_hw(path, probs.shape, hw, f"[H, W, {NUM_CLASSES}]")
    probs = probs.astype(np.float32, copy=False)
    finite = np.isfinite(probs).all(-1)
    if not finite.all():
        raise SceneDataError(path, f"{int((~finite).sum())} pixels hold NaN or inf probabilities; {_first_pixel(~finite)}")
    if (probs < -_NEGATIVE_TOL).any():
        raise SceneDataError(path, f"negative probabilities (min {float(probs.min()):.4g})")
    probs = np.maximum(probs, 0.0)
    total = probs.sum(-1)
    ignore = total == 0
    off = ~ignore & (np.abs(total - 1.0) > PROB_SUM_TOL)
    if off.any():
        raise SceneDataError(
            path, f"probabilities of {int(off.sum())} pixels do not sum to 1 (within {PROB_SUM_TOL}), "
            f"e.g. {float(total[off][0]):.4g}; {_first_pixel(off)}"
        )
    labels = np.where(ignore, IGNORE_LABEL, probs.argmax(-1)).astype(np.uint8)
    return labels, probs


def read_depth_prior(path: Path, hw: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Monocular depth (or disparity) -> (float32 [H, W], valid bool [H, W]).

    0 and non-finite values are invalid pixels (set to 0 in the output); negative values, a wrong
    shape or dtype, or a map without any valid pixel are errors.
    """
    path = Path(path)
    depth = _load_array(path)
    _check_float(path, depth)
    if depth.ndim != 2:
        raise SceneDataError(path, f"wrong number of dimensions: shape {depth.shape}, expected [H, W]")
    _check_hw(path, depth.shape, hw, "[H, W]")
    depth = depth.astype(np.float32, copy=False)
    finite = np.isfinite(depth)
    negative = finite & (depth < 0)
    if negative.any():
        raise SceneDataError(path, f"{int(negative.sum())} negative values (min {float(depth[negative].min()):.4g}); "
                             f"{_first_pixel(negative)}")
    valid = finite & (depth > 0)
    if not valid.any():
        raise SceneDataError(path, "no valid pixel: every value is 0 or non-finite")
    return np.where(valid, depth, 0.0).astype(np.float32), valid


def encode_normal_png(normals: np.ndarray, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """Unit normals float [H, W, 3] -> uint8 RGB [H, W, 3] with rgb = round((n + 1) / 2 * 255);
    invalid pixels (`valid` False, or all-zero normals when `valid` is None) become (0, 0, 0)."""
    normals = np.asarray(normals, dtype=np.float64)
    if valid is None:
        valid = np.any(normals != 0, axis=-1)
    rgb = np.clip(np.rint((normals + 1.0) * 0.5 * 255.0), 0, 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def read_normal_prior(path: Path, hw: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Monocular normals (OpenCV camera frame) -> (unit normals float32 [H, W, 3], valid bool [H, W]).

    npy/npz: float [H, W, 3], all-zero = invalid, every other pixel unit length within NORMAL_UNIT_TOL.
    PNG: 8-bit RGB, n = 2 * rgb / 255 - 1, renormalised; (0, 0, 0) = invalid (see module docstring).
    Invalid pixels are all-zero in the output.
    """
    path = Path(path)
    if path.suffix.lower() == ".png":
        bgr = _decode_image(path, cv2.IMREAD_UNCHANGED)
        if bgr.dtype != np.uint8:
            raise SceneDataError(path, f"wrong dtype {bgr.dtype}: normal PNGs must be 8-bit")
        if bgr.ndim != 3 or bgr.shape[2] != 3:
            channels = 1 if bgr.ndim == 2 else bgr.shape[2]
            raise SceneDataError(path, f"expected a 3-channel RGB normal PNG, got {channels} channel(s)")
        _check_hw(path, bgr.shape, hw, "[H, W, 3]")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        valid = np.any(rgb != 0, axis=-1)
        normals = rgb.astype(np.float32) * (2.0 / 255.0) - 1.0
        tolerance = PNG_NORMAL_TOL
    else:
        normals = _load_array(path)
        _check_float(path, normals)
        if normals.ndim != 3 or normals.shape[2] != 3:
            raise SceneDataError(path, f"wrong shape {normals.shape}: expected [H, W, 3] normals")
        _check_hw(path, normals.shape, hw, "[H, W, 3]")
        normals = normals.astype(np.float32, copy=False)
        nonfinite = ~np.isfinite(normals).all(-1)
        if nonfinite.any():
            raise SceneDataError(path, f"{int(nonfinite.sum())} pixels hold NaN or inf normals; {_first_pixel(nonfinite)}")
        valid = np.any(normals != 0, axis=-1)
        tolerance = NORMAL_UNIT_TOL
    if not valid.any():
        raise SceneDataError(path, "no valid pixel: every normal is the invalid value")
    norm = np.linalg.norm(normals, axis=-1)
    off = valid & (np.abs(norm - 1.0) > tolerance)
    if off.any():
        raise SceneDataError(
            path, f"{int(off.sum())} valid pixels are not unit normals (|n| = {float(norm[off][0]):.3f}, "
            f"tolerance {tolerance}); {_first_pixel(off)}"
        )
    normals = np.where(valid[..., None], normals / np.maximum(norm, 1e-12)[..., None], 0.0).astype(np.float32)
    return normals, valid


MAP_READERS = {SEMANTICS_DIR: read_semantics, DEPTH_DIR: read_depth_prior, NORMALS_DIR: read_normal_prior}


# ----------------------------------------------------------------------------------------------
# Whole-scene inventory and validation
# ----------------------------------------------------------------------------------------------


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
    reconstruction: object = None
    """pycolmap.Reconstruction when the model could be read."""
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
        rec = _attempt(problems, read_sparse_model, inventory.sparse_dir)
        if rec is not None:
            report.reconstruction = rec
            problems += check_model_against_images(rec, inventory.sparse_dir, inventory.images, inventory.image_sizes)
            registered = {Path(im.name).stem for im in rec.images.values()}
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
