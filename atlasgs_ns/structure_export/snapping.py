"""`--snap-to-planes`: vertices near a fitted wall, floor or ceiling plane are projected onto it.

A vertex is a candidate for a plane when its distance is within the tolerance, its class (where the mesh
has class probabilities) is the plane's, and, for a wall segment, it lies within the segment's extent
(grown by the tolerance) along the wall and in height. Of several candidates the nearest plane wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
from jaxtyping import Float

from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.structure_export.planes import CEILING, FLOOR, WALL


@dataclass
class SnapPlane:
    """n.p + d = 0 for vertices of class `label`; `along`/`t_range` and `up`/`h_range` limit its extent."""

    normal: Float[np.ndarray, "3"]
    offset: float
    label: int
    along: Optional[np.ndarray] = None
    t_range: Optional[Tuple[float, float]] = None
    up: Optional[np.ndarray] = None
    h_range: Optional[Tuple[float, float]] = None


def planes_from_structure(structure: dict) -> List[SnapPlane]:
    """The wall segments and the floor and ceiling planes fitted to the mesh (structure['mesh_planes'])."""
    up = np.asarray(structure["gravity"], dtype=np.float64)
    planes = []
    for seg in structure["wall_segments"]:
        n = np.asarray(seg["normal"], dtype=np.float64)
        along = np.cross(up, n)
        along /= np.linalg.norm(along)
        ends = np.asarray(seg["endpoints"], dtype=np.float64)
        t = sorted(float(v) for v in ends @ along)
        planes.append(SnapPlane(n, float(seg["offset"]), WALL, along, (t[0], t[1]), up, tuple(seg["height_range"])))
    for name, label in (("floor", FLOOR), ("ceiling", CEILING)):
        fit = (structure.get("mesh_planes") or {}).get(name)
        if fit is not None:
            planes.append(SnapPlane(np.asarray(fit["normal"], dtype=np.float64), float(fit["offset"]), label))
    return planes


def snap_to_planes(mesh: TriangleMesh, planes: List[SnapPlane], tolerance: float) -> Tuple[TriangleMesh, dict]:
    """(snapped copy of the mesh, report: vertices moved, their share, mean / median / max displacement)."""
    if not tolerance > 0:
        raise ValueError(f"snap tolerance must be > 0, got {tolerance}")
    v = mesh.vertices
    labels = mesh.vertex_labels
    best = np.full(len(v), np.inf)
    target = np.full(len(v), -1)
    signed = np.zeros(len(v))
    for k, plane in enumerate(planes):
        dist = v @ plane.normal + plane.offset
        ok = np.abs(dist) <= tolerance
        if labels is not None:
            ok &= labels == plane.label
        if plane.along is not None:
            t = v @ plane.along
            ok &= (t >= plane.t_range[0] - tolerance) & (t <= plane.t_range[1] + tolerance)
        if plane.up is not None:
            h = v @ plane.up
            ok &= (h >= plane.h_range[0] - tolerance) & (h <= plane.h_range[1] + tolerance)
        better = ok & (np.abs(dist) < best)
        best[better], target[better], signed[better] = np.abs(dist[better]), k, dist[better]
    moved = target >= 0
    new = v.copy()
    for k, plane in enumerate(planes):
        sel = target == k
        new[sel] -= signed[sel, None] * plane.normal[None]
    shift = np.linalg.norm(new - v, axis=1)[moved]
    per_class = {name: int(((target >= 0) & np.isin(target, [k for k, p in enumerate(planes) if p.label == c])).sum())
                 for name, c in (("wall", WALL), ("floor", FLOOR), ("ceiling", CEILING))}
    report = {"tolerance_m": float(tolerance), "planes": len(planes), "vertices": int(len(v)),
              "moved": int(moved.sum()), "moved_share": float(moved.mean()) if len(v) else 0.0,
              "mean_shift_m": float(shift.mean()) if len(shift) else 0.0,
              "median_shift_m": float(np.median(shift)) if len(shift) else 0.0,
              "max_shift_m": float(shift.max()) if len(shift) else 0.0, "moved_per_class": per_class}
    return TriangleMesh(new, mesh.faces.copy(), mesh.vertex_colors, mesh.vertex_probs), report
