"""Mesh reconstruction metrics of the paper's appendix (after MonoSDF / ManhattanSDF).

Protocol of `evaluate_mesh`:
  1. Sample `n_samples` points uniformly by area on the predicted mesh P and on the GT mesh P*,
     each with a fresh generator seeded with `seed` (identical meshes give identical samples).
  2. Render the GT mesh's z-depth from every camera and keep the samples of both meshes that pass
     the visibility rule of `atlasgs_ns.eval.culling` (in some camera's image, in front of it, and
     no more than `depth_tolerance` (default: `threshold`) behind the GT surface seen there, and no
     farther than `max_depth` from it; `max_depth_percentile` sets it from the GT depth the cameras see).
  3. With d(p) = distance from a kept pred sample to the nearest kept GT sample and d*(p*) the reverse:
       Acc = mean d (cm), Comp = mean d* (cm), CD = (Acc + Comp) / 2 (cm),
       Prec = mean[d < threshold] (%), Recall = mean[d* < threshold] (%), F1 = 2 P R / (P + R) (%).
"""

from __future__ import annotations

from typing import Literal, Optional, Sequence

import numpy as np
import torch

from atlasgs_ns.eval.culling import visible_mask
from atlasgs_ns.eval.depth_render import as_cameras, render_depth
from atlasgs_ns.eval.nearest import NNBackend, nearest_distances
from atlasgs_ns.eval.scale import depth_percentile
from atlasgs_ns.fusion.mesh import TriangleMesh, sample_surface_points
from atlasgs_ns.fusion.tsdf_open3d import open3d_available
from atlasgs_ns.fusion.tsdf_torch import resolve_device

EvalBackend = Literal["auto", "open3d", "torch"]
METRIC_KEYS = ("Acc", "Comp", "CD", "Prec", "Recall", "F1")


def choose_eval_backends(
    backend: EvalBackend, nn_backend: Optional[NNBackend], device: torch.device
) -> tuple[str, str]:
    """(depth render backend, nearest-neighbour backend).

    'open3d': RaycastingScene + open3d KD-tree; 'torch': torch z-buffer + torch brute force;
    'auto': open3d ray casting if it imports (else torch), and torch NN on CUDA, else scipy cKDTree.
    `nn_backend` overrides the nearest-neighbour choice.
    """
    if backend == "open3d":
        if not open3d_available():
            raise ImportError("evaluation backend 'open3d' requested but open3d does not import; use 'torch'")
        render, nn = "open3d", "open3d"
    elif backend == "torch":
        render, nn = "torch", "torch"
    elif backend == "auto":
        render = "open3d" if open3d_available() else "torch"
        nn = "torch" if device.type == "cuda" else "scipy"
    else:
        raise ValueError(f"unknown evaluation backend {backend!r}; expected 'auto', 'open3d' or 'torch'")
    return render, nn_backend or nn


def evaluate_mesh(
    pred: TriangleMesh,
    gt: TriangleMesh,
    cameras: Sequence,
    threshold: float = 0.05,
    n_samples: int = 200_000,
    seed: int = 0,
    backend: EvalBackend = "auto",
    nn_backend: Optional[NNBackend] = None,
    depth_tolerance: Optional[float] = None,
    device: Optional[str | torch.device] = "auto",
    max_depth: Optional[float] = None,
    max_depth_percentile: Optional[float] = None,
) -> dict:
    """Acc, Comp, CD (cm) and Prec, Recall, F1 (%) of `pred` against `gt`, protocol in the module doc.

    cameras: sequence of (K [3, 3], viewmat [4, 4] world->camera OpenCV, width, height).
    max_depth (metres) wins over max_depth_percentile (of the valid GT depth over all cameras); neither: no limit.
    Returns the six metrics plus threshold_m, max_depth_m, n_pred_points / n_gt_points (kept samples) and the
    backends used. Raises ValueError for empty meshes, no cameras or nothing visible.
    """
    if pred.is_empty():
        raise ValueError("predicted mesh has no faces")
    if gt.is_empty():
        raise ValueError("ground-truth mesh has no faces")
    if threshold <= 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    cams = as_cameras(cameras)
    if not cams:
        raise ValueError("evaluate_mesh needs at least one camera for visibility culling")
    dev = resolve_device(device)
    render_backend, nn = choose_eval_backends(backend, nn_backend, dev)
    tol = threshold if depth_tolerance is None else float(depth_tolerance)

    if max_depth is not None and not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    if max_depth_percentile is not None and not 0 < max_depth_percentile <= 100:
        raise ValueError(f"max_depth_percentile must be in (0, 100], got {max_depth_percentile}")

    gt_depths = render_depth(gt, cams, backend=render_backend, device=dev)
    if max_depth is None and max_depth_percentile is not None:
        max_depth = depth_percentile(gt_depths, max_depth_percentile)
    far = None if max_depth is None or not np.isfinite(max_depth) else float(max_depth)
    pred_pts = sample_surface_points(pred, n_samples, seed)
    gt_pts = sample_surface_points(gt, n_samples, seed)
    pred_pts = pred_pts[visible_mask(pred_pts, cams, gt_depths, tol, device=dev, max_depth=far)]
    gt_pts = gt_pts[visible_mask(gt_pts, cams, gt_depths, tol, device=dev, max_depth=far)]
    if len(gt_pts) == 0:
        raise ValueError("no ground-truth surface is visible from the cameras (check poses and frames)")
    if len(pred_pts) == 0:
        raise ValueError("no predicted surface is visible from the cameras (is the mesh in the scene's frame?)")

    d_pred = nearest_distances(pred_pts, gt_pts, backend=nn, device=dev)
    d_gt = nearest_distances(gt_pts, pred_pts, backend=nn, device=dev)
    acc, comp = float(d_pred.mean()), float(d_gt.mean())
    prec, recall = float((d_pred < threshold).mean()), float((d_gt < threshold).mean())
    f1 = 0.0 if prec + recall == 0 else 2.0 * prec * recall / (prec + recall)
    return {
        "Acc": 100.0 * acc,
        "Comp": 100.0 * comp,
        "CD": 100.0 * (acc + comp) / 2.0,
        "Prec": 100.0 * prec,
        "Recall": 100.0 * recall,
        "F1": 100.0 * f1,
        "threshold_m": float(threshold),
        "max_depth_m": far,
        "n_samples": int(n_samples),
        "n_pred_points": int(len(pred_pts)),
        "n_gt_points": int(len(gt_pts)),
        "render_backend": render_backend,
        "nn_backend": nn,
        "accuracy_histogram": distance_histogram(d_pred),
        "completeness_histogram": distance_histogram(d_gt),
    }


HISTOGRAM_EDGES_CM = (0.0, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0, float("inf"))


def distance_histogram(distances_m) -> dict:
    """Fraction of points per distance bin (cm): the per-point error distribution behind Acc / Comp."""
    import numpy as np

    d_cm = 100.0 * np.asarray(distances_m, dtype=np.float64)
    counts, _ = np.histogram(d_cm, bins=np.array(HISTOGRAM_EDGES_CM))
    return {"edges_cm": [e if np.isfinite(e) else None for e in HISTOGRAM_EDGES_CM],
            "fraction": (counts / max(len(d_cm), 1)).round(6).tolist()}


def format_metrics_table(metrics: dict) -> str:
    """Two-line text table of the six metrics (units in the header)."""
    head = ["Acc[cm]", "Comp[cm]", "CD[cm]", "Prec[%]", "Recall[%]", "F1[%]"]
    vals = [f"{metrics[k]:.3f}" if k in ("Acc", "Comp", "CD") else f"{metrics[k]:.2f}" for k in METRIC_KEYS]
    width = [max(len(h), len(v)) for h, v in zip(head, vals)]
    return "\n".join(
        "  ".join(s.rjust(w) for s, w in zip(row, width)) for row in (head, vals)
    )
