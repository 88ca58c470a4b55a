"""Simulated monocular priors and pseudo-labels, derived from the exact render with a known error model.

All randomness comes from the `rng` passed in (seeded per image), so priors are reproducible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

IGNORE_LABEL = 255


@dataclass(frozen=True)
class PriorErrorModel:
    """Parameters of the simulated errors (recorded in scene.json)."""

    depth_log_scale_range: float = 1.0  # scale s = exp(U(-r, r))
    depth_shift_range: float = 0.5  # shift b = U(0, r) * s * median(depth)
    depth_warp: float = 0.04  # relative amplitude of the smooth multiplicative warp
    depth_noise: float = 0.0  # relative per-pixel noise (mono networks are smooth; keeps the compact copy small)
    depth_object_range: float = 0.0  # per view, each object's depth times 1 + U(-r, r) (a mono net misjudges objects)
    depth_edge_blur_px: float = 0.0  # Gaussian sigma (pixels) smearing the depth across its discontinuities
    normal_smooth_deg: float = 6.0  # amplitude of the smooth angular error field
    normal_pixel_deg: float = 8.0  # per-pixel angular noise on a random subset of pixels
    normal_pixel_fraction: float = 0.03  # that subset: sparse speckle keeps the 8-bit PNGs small
    label_jitter_px: float = 3.0  # amplitude of the smooth boundary displacement
    label_blobs: int = 2  # max wrong-label blobs per image
    label_blob_radius: float = 0.06  # max blob radius as a fraction of the image width

    def to_dict(self) -> dict:
        return asdict(self)


def smooth_field(rng: np.random.Generator, height: int, width: int, channels: int = 1, cells: int = 4) -> np.ndarray:
    """Low-frequency random field [H, W, C] in about [-1, 1]: a coarse Gaussian grid, bicubically upsampled."""
    coarse = rng.normal(0.0, 1.0, (cells + 1, cells + 1, channels)).astype(np.float32)
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    return field.reshape(height, width, channels) / 1.5


def blur_across_edges(x: np.ndarray, valid: np.ndarray, sigma: float, jump: float = 0.05) -> np.ndarray:
    """x [H, W] smeared by a Gaussian of `sigma` pixels within ~2 sigma of its discontinuities (neighbours whose
    values differ by more than `jump` relative), unchanged elsewhere; invalid pixels neither give nor take."""
    xv = np.where(valid, x, 0.0).astype(np.float64)
    ratio_x = np.abs(np.diff(xv, axis=1)) > jump * np.maximum(xv[:, 1:], xv[:, :-1])
    ratio_y = np.abs(np.diff(xv, axis=0)) > jump * np.maximum(xv[1:], xv[:-1])
    edges = np.zeros(x.shape, np.float32)
    edges[:, 1:] += ratio_x & valid[:, 1:] & valid[:, :-1]
    edges[:, :-1] += ratio_x & valid[:, 1:] & valid[:, :-1]
    edges[1:] += ratio_y & valid[1:] & valid[:-1]
    edges[:-1] += ratio_y & valid[1:] & valid[:-1]
    size = int(2 * np.ceil(3 * sigma) + 1)
    band = cv2.dilate((edges > 0).astype(np.uint8), np.ones((size, size), np.uint8)).astype(np.float32)
    weight = np.clip(cv2.GaussianBlur(band, (size, size), sigma) * 1.5, 0.0, 1.0) * valid
    mass = cv2.GaussianBlur(valid.astype(np.float64), (size, size), sigma)
    blurred = cv2.GaussianBlur(xv, (size, size), sigma) / np.maximum(mass, 1e-9)
    return np.where(valid, (1 - weight) * xv + weight * blurred, 0.0)


def depth_prior(depth: np.ndarray, rng: np.random.Generator, model: PriorErrorModel, disparity: bool,
                objects: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Metric z-depth [H, W] (0 = no hit) -> affine-invariant prior [H, W] float32 (0 = invalid).

    prior = s * blur(x * (1 + object error)) * (1 + warp) * (1 + noise) + b with x = depth (or 1/depth for
    disparity); the object error (per object id of `objects` [H, W], model.depth_object_range) and the blur
    across depth edges (model.depth_edge_blur_px) are off by default and then draw nothing from rng.
    Returns the prior and the per-image parameters {scale, shift}.
    """
    valid = depth > 0
    h, w = depth.shape
    x = np.zeros_like(depth, dtype=np.float64)
    x[valid] = 1.0 / depth[valid] if disparity else depth[valid]
    scale = float(np.exp(rng.uniform(-model.depth_log_scale_range, model.depth_log_scale_range)))
    median = float(np.median(x[valid])) if valid.any() else 1.0
    shift = float(rng.uniform(0.0, model.depth_shift_range) * scale * median)
    warp = 1.0 + model.depth_warp * smooth_field(rng, h, w)[..., 0]
    noise = 1.0 + model.depth_noise * rng.standard_normal((h, w))
    params = {"scale": scale, "shift": shift}
    if model.depth_object_range > 0:
        if objects is None:
            raise ValueError("depth_object_range needs the per-pixel object ids")
        ids = np.unique(objects[valid])
        factors = 1.0 + rng.uniform(-model.depth_object_range, model.depth_object_range, len(ids))
        x = np.where(valid, x * factors[np.searchsorted(ids, objects)].reshape(h, w) if len(ids) else x, 0.0)
        params["object_factors"] = {str(int(k)): float(f) for k, f in zip(ids, factors)}
    if model.depth_edge_blur_px > 0:
        x = blur_across_edges(x, valid, model.depth_edge_blur_px)
    prior = np.where(valid, scale * x * warp * noise + shift, 0.0)
    return prior.astype(np.float32), params


def normal_prior(normals: np.ndarray, K: np.ndarray, rng: np.random.Generator, model: PriorErrorModel) -> np.ndarray:
    """Exact camera-frame normals [H, W, 3] (0 = no hit), intrinsics K [3, 3] -> noisy unit normals [H, W, 3] float32,
    still facing the camera (n . ray < 0); invalid pixels stay all zero."""
    h, w, _ = normals.shape
    valid = np.linalg.norm(normals, axis=-1) > 0.5
    perturb = np.radians(model.normal_smooth_deg) * smooth_field(rng, h, w, 3)
    speckle = rng.random((h, w, 1)) < model.normal_pixel_fraction
    perturb += np.radians(model.normal_pixel_deg) * rng.standard_normal((h, w, 3)) * speckle
    noisy = normals + perturb
    noisy /= np.maximum(np.linalg.norm(noisy, axis=-1, keepdims=True), 1e-12)
    # keep them facing the camera: the pixel ray is K^-1 (u, v, 1)
    jj, ii = np.meshgrid((np.arange(w) + 0.5 - K[0, 2]) / K[0, 0], (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1])
    ray = np.stack([jj, ii, np.ones_like(jj)], -1)
    facing = np.sum(noisy * ray, -1, keepdims=True)
    noisy = np.where(facing > 0, normals, noisy)  # rare at grazing angles: fall back to the exact normal
    return np.where(valid[..., None], noisy, 0.0).astype(np.float32)


def pseudo_labels(labels: np.ndarray, rng: np.random.Generator, model: PriorErrorModel, num_classes: int = 4) -> np.ndarray:
    """Exact labels [H, W] uint8 -> simulated network labels [H, W] uint8: class boundaries displaced
    by a smooth random warp (jitter of a few pixels, only near boundaries) plus a few blobs of a wrong
    class. Ignore (255) pixels stay ignore."""
    h, w = labels.shape
    disp = model.label_jitter_px * smooth_field(rng, h, w, 2, cells=8)
    map_x, map_y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped = cv2.remap(labels, map_x + disp[..., 0], map_y + disp[..., 1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    out = np.where(labels == IGNORE_LABEL, IGNORE_LABEL, np.where(warped == IGNORE_LABEL, labels, warped)).astype(np.uint8)
    for _ in range(int(rng.integers(0, model.label_blobs + 1))):
        center = (int(rng.integers(w)), int(rng.integers(h)))
        axes = (int(rng.integers(3, max(4, model.label_blob_radius * w))), int(rng.integers(3, max(4, model.label_blob_radius * w))))
        mask = np.zeros((h, w), np.uint8)
        cv2.ellipse(mask, center, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        inside = (mask > 0) & (out != IGNORE_LABEL)
        if inside.any():
            true_class = int(np.bincount(out[inside], minlength=num_classes).argmax())
            wrong = int((true_class + rng.integers(1, num_classes)) % num_classes)
            out[inside] = wrong
    return out
