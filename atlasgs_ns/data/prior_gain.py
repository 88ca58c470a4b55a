"""A smooth per-image gain on the aligned depth prior, fitted to the reference depths (beyond the paper).

A monocular depth network is affine-invariant only roughly: after the best scale and shift its depth is still
off by a few per cent, and the error varies smoothly across the image. A wall seen by few views then comes out
turned (the simulated priors' smooth 4 % warp turned a facade of the city block by 5.3 deg). After the image's
scale and shift, the log ratio of each reference depth (SfM point) to the aligned prior is fitted by a bilinear
field on a `nodes` x `nodes` grid spanning the image, least squares with a penalty on the differences of
neighbouring nodes (so that nodes without references follow their neighbours) and a small pull towards 0. The
aligned depth is then multiplied by exp(field). The grid is in image fractions, so any downscale shares it.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

MIN_REFERENCES_PER_NODE = 2.0
"""No gain (all zeros) for an image with fewer references than this per grid node: the field would be noise."""
RIDGE = 1e-3
"""Pull of every node towards 0, relative to the neighbour-difference penalty (keeps the system regular)."""


def hat_weights(t: Float[Tensor, "m"], nodes: int) -> Float[Tensor, "m nodes"]:
    """Linear interpolation weights of positions `t` in [0, 1] on `nodes` nodes at 0, 1/(nodes-1), ..., 1."""
    x = t.clamp(0.0, 1.0)[:, None] * (nodes - 1)
    node = torch.arange(nodes, dtype=t.dtype, device=t.device)
    return (1.0 - (x - node[None, :]).abs()).clamp_min(0.0)


def _neighbour_penalty(nodes: int) -> Float[np.ndarray, "k k"]:
    """D^T D for D the differences of horizontally and vertically neighbouring nodes (row-major grid)."""
    index = np.arange(nodes * nodes).reshape(nodes, nodes)
    pairs = np.concatenate([np.stack([index[:, :-1].ravel(), index[:, 1:].ravel()], 1),
                            np.stack([index[:-1, :].ravel(), index[1:, :].ravel()], 1)])
    diff = np.zeros((len(pairs), nodes * nodes))
    diff[np.arange(len(pairs)), pairs[:, 0]] = 1.0
    diff[np.arange(len(pairs)), pairs[:, 1]] = -1.0
    return diff.T @ diff


def fit_log_gain(xy: Float[np.ndarray, "m 2"], log_ratio: Float[np.ndarray, "m"], width: int, height: int,
                 nodes: int, smoothness: float) -> Float[np.ndarray, "nodes nodes"]:
    """Node values [nodes, nodes] (rows: image y) of the bilinear field that best fits `log_ratio`
    (log reference depth / aligned prior depth) at COLMAP pixel coordinates `xy`. All zeros when `nodes` < 2
    or there are fewer than MIN_REFERENCES_PER_NODE references per node."""
    if nodes < 2 or len(log_ratio) < MIN_REFERENCES_PER_NODE * nodes * nodes:
        return np.zeros((max(nodes, 1), max(nodes, 1)))
    position = torch.from_numpy(np.asarray(xy, dtype=np.float64) / np.array([width, height]))
    wx, wy = hat_weights(position[:, 0], nodes).numpy(), hat_weights(position[:, 1], nodes).numpy()
    design = (wy[:, :, None] * wx[:, None, :]).reshape(len(log_ratio), -1)
    penalty = smoothness * (_neighbour_penalty(nodes) + RIDGE * np.eye(nodes * nodes))
    values = np.linalg.solve(design.T @ design + penalty, design.T @ np.asarray(log_ratio, dtype=np.float64))
    return values.reshape(nodes, nodes)


def _pixel_centres(pixels: int, like: Tensor) -> Float[Tensor, "pixels"]:
    """Positions in [0, 1] of the centres of `pixels` pixels across an image."""
    return (torch.arange(pixels, dtype=like.dtype, device=like.device) + 0.5) / pixels


def gain_field(log_gain: Float[Tensor, "g g"], height: int, width: int) -> Float[Tensor, "height width"]:
    """exp of the bilinear field of the node values at the pixel centres of a height x width image (on the
    node values' device; nothing crosses to the host)."""
    nodes = log_gain.shape[0]
    if nodes < 2:
        return torch.ones(height, width, dtype=log_gain.dtype, device=log_gain.device)
    rows = hat_weights(_pixel_centres(height, log_gain), nodes)
    cols = hat_weights(_pixel_centres(width, log_gain), nodes)
    return torch.exp(rows @ log_gain @ cols.T)


def gain_field_np(log_gain: Float[np.ndarray, "g g"], height: int, width: int) -> Float[np.ndarray, "height width"]:
    return gain_field(torch.from_numpy(np.asarray(log_gain, dtype=np.float64)), height, width).numpy()
