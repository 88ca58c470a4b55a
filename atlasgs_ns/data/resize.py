"""Resizing per-image maps to their (downscaled) image size, each with the right rule."""

from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np


def _size_matches(array: np.ndarray, hw: Tuple[int, int]) -> bool:
    return array.shape[0] == hw[0] and array.shape[1] == hw[1]


def resize_image(image: np.ndarray, hw: Tuple[int, int]) -> np.ndarray:
    """[H,W,C] uint8 -> [h,w,C] with area averaging (the right filter for downscaling)."""
    if _size_matches(image, hw):
        return image
    out = cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return out[..., None] if out.ndim == 2 and image.ndim == 3 else out


def resize_labels(labels: np.ndarray, hw: Tuple[int, int]) -> np.ndarray:
    """[H,W] uint8 labels -> [h,w], nearest neighbour so no label is invented."""
    if _size_matches(labels, hw):
        return labels
    return cv2.resize(labels, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)


def resize_probabilities(probs: np.ndarray, hw: Tuple[int, int]) -> np.ndarray:
    """[H,W,K] class probabilities -> [h,w,K], area-averaged and renormalised."""
    if _size_matches(probs, hw):
        return probs
    out = cv2.resize(probs.astype(np.float32), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return out / np.clip(out.sum(-1, keepdims=True), 1e-8, None)


def resize_masked(values: np.ndarray, valid: np.ndarray, hw: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Area-average [H,W] or [H,W,C] values over valid pixels only.

    A target pixel is valid only when every source pixel under it was valid, so invalid borders
    never leak into averaged depth or normals.
    """
    if _size_matches(values, hw):
        return values, valid
    weight = valid.astype(np.float32)
    filled = np.where(valid[..., None] if values.ndim == 3 else valid, values, 0).astype(np.float32)
    summed = cv2.resize(filled, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    coverage = cv2.resize(weight, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    new_valid = coverage > 1.0 - 1e-4
    denom = np.clip(coverage, 1e-8, None)
    out = summed / (denom[..., None] if summed.ndim == 3 else denom)
    out = np.where(new_valid[..., None] if out.ndim == 3 else new_valid, out, 0)
    return out.astype(np.float32), new_valid


def resize_normals(normals: np.ndarray, valid: np.ndarray, hw: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """[H,W,3] unit normals -> [h,w,3], averaged over valid pixels and renormalised."""
    out, new_valid = resize_masked(normals, valid, hw)
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    new_valid &= norm[..., 0] > 1e-6
    out = np.where(new_valid[..., None], out / np.clip(norm, 1e-8, None), 0).astype(np.float32)
    return out, new_valid
