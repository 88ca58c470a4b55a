"""Readers and header checks of the per-image maps: semantic labels, depth priors, normal priors.

Decisions the contract leaves open (tested in tests/test_contract.py):
- Soft semantic labels: a pixel whose 4 probabilities are all zero is "ignore"; every other pixel must
  sum to 1 (within PROB_SUM_TOL).
- PNG normal maps: pure black (0, 0, 0) is "invalid". It decodes to (-1, -1, -1), which no unit normal
  can quantise to, so it is unambiguous (mid-grey, the encoding of the zero vector, is not: 127 and 128
  are both plausible). Valid pixels are renormalised after decoding; a decoded norm further than
  PNG_NORMAL_TOL from 1 (8-bit quantisation gives < 0.01) means the file is not a normal map.
- Depth priors must be [H, W]; [H, W, 1] or [1, H, W] is rejected rather than guessed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

import cv2
import numpy as np

from atlasgs_ns.data.contract.constants import (
    _NEGATIVE_TOL, DEPTH_DIR, IGNORE_LABEL, NORMAL_UNIT_TOL, NORMALS_DIR, NUM_CLASSES, PNG_NORMAL_TOL, PROB_SUM_TOL,
    SEMANTICS_DIR, VALID_LABELS)
from atlasgs_ns.data.contract.errors import SceneDataError
from atlasgs_ns.data.contract.file_decoding import (
    _check_complete, _decode_image, _load_array, _peek_array_header, _read_bytes, image_size)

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
