"""`structure.json`: the Atlanta frame, floor and ceiling, wall directions and wall segments of an export.

Everything is in the frame and units of the scene's sparse/0 (the mesh's frame). Planes follow the
paper's convention (floor d_f + n_g.p = 0, ceiling d_c - n_g.p = 0, n_g up), so heights along n_g are
-d_f (floor) and d_c (ceiling). The plan frame (origin on the floor, x and y horizontal) is the 2D frame
of the floor plan: p = origin + x x_axis + y y_axis + h up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
from jaxtyping import Float

from atlasgs_ns.atlanta.frames import PlaneEstimate
from atlasgs_ns.atlanta.wall_directions import (axial_difference_deg, axial_mean_deg, directions_from_angles_deg,
                                               horizontal_angles_deg, horizontal_basis)
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.structure_export.planes import (CEILING, FLOOR, FitConfig, FittedPlane, WallSegment,
                                                fit_class_plane, fit_sample, fit_wall_segments,
                                                pool_faces)

FORMAT = "atlasgs-structure"
VERSION = 4  # 2: num_faces -> num_cells (the fits run on pooled cells), wall_directions[].segments;
# 3: wall groups (wall_segments[].group, wall_directions[].groups and .segment_indices), directions merged
# per group, direction_index the direction a segment belongs to
# 4: wall_directions[].squared and .fitted_azimuth_deg (a weak direction set square to a stronger one of its group)
CONVENTION = ("planes n.p + d = 0 (|n| = 1); floor d_f + up.p = 0 and ceiling d_c - up.p = 0, so the floor lies at "
              "height -d_f and the ceiling at d_c along up; plan coordinates (x, y) of a point p are "
              "((p - origin).x_axis, (p - origin).y_axis); azimuths are angles of horizontal wall normals from "
              "x_axis towards y_axis, in [0, 180)")


class StructureError(ValueError):
    """The structured outputs cannot be made or read; the message says which input and why."""


class StructureFileError(StructureError):
    """A structure.json that cannot be used; the message names the file."""


def plan_frame(gravity: np.ndarray, floor_offset: Optional[float]) -> Dict[str, np.ndarray]:
    """Origin (the floor point nearest the world origin, or the origin without a floor) and axes."""
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    e1, e2 = horizontal_basis(g)
    origin = -(floor_offset or 0.0) * g
    return {"origin": origin, "x_axis": e1, "y_axis": e2, "up": g}


def to_plan(points: Float[np.ndarray, "n 3"], frame: Dict[str, np.ndarray]) -> Float[np.ndarray, "n 2"]:
    rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - frame["origin"]
    return np.stack([rel @ frame["x_axis"], rel @ frame["y_axis"]], axis=1)


def floor_outline(points: Float[np.ndarray, "n 2"], cell: float = 0.05, close_cells: int = 3
                  ) -> Float[np.ndarray, "k 2"]:
    """Outer boundary of the largest region covered by plan points: occupancy raster of `cell`, a
    morphological closing of `close_cells` (bridges the footprints of furniture), OpenCV's outer contour,
    simplified to `cell`. [0, 2] without points."""
    import cv2

    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) < 3:
        return np.zeros((0, 2))
    lo = points.min(0) - (close_cells + 2) * cell
    ij = np.floor((points - lo) / cell).astype(np.int64)
    shape = ij.max(0) + close_cells + 3
    grid = np.zeros((int(shape[1]), int(shape[0])), dtype=np.uint8)
    grid[ij[:, 1], ij[:, 0]] = 255
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_cells + 1, 2 * close_cells + 1))
    grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, kernel)
    contours, _ = cv2.findContours(grid, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    largest = max(contours, key=cv2.contourArea)
    simplified = cv2.approxPolyDP(largest, 1.0, True).reshape(-1, 2).astype(np.float64)
    return (simplified + 0.5) * cell + lo


def _polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _plane_record(plane: Optional[FittedPlane]) -> Optional[dict]:
    if plane is None:
        return None
    return {"normal": plane.normal.tolist(), "offset": plane.offset, "inlier_area_m2": plane.inlier_area,
            "rms_m": plane.rms, "num_cells": plane.num_cells}


def point_segment_distance(p: Float[np.ndarray, "... d"], a: Float[np.ndarray, "d"], b: Float[np.ndarray, "d"]):
    """Distance from the point(s) p to the segment a-b (any dimension): a float for one point, [...] for many."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _segment_distance_2d(a: Float[np.ndarray, "2 2"], b: Float[np.ndarray, "2 2"]) -> float:
    """Smallest distance between two 2D line segments (0 where they cross)."""
    def side(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    if side(a[0], a[1], b[0]) * side(a[0], a[1], b[1]) < 0 and side(b[0], b[1], a[0]) * side(b[0], b[1], a[1]) < 0:
        return 0.0
    return min(point_segment_distance(a[0], *b), point_segment_distance(a[1], *b),
               point_segment_distance(b[0], *a), point_segment_distance(b[1], *a))


def wall_groups(segments: Sequence[WallSegment], gravity: np.ndarray, link: float) -> np.ndarray:
    """int [S] group of each wall segment: the connected components of segments whose floor lines come within
    `link` of each other. A room's walls meet at corners and form one group; each building of a block its own."""
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    frame = plan_frame(g, None)
    lines = [to_plan(seg.endpoints(0.0, g), frame) for seg in segments]
    parent = list(range(len(segments)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(segments)):
        for j in range(i + 1, len(segments)):
            if _segment_distance_2d(lines[i], lines[j]) <= link:
                parent[root(i)] = root(j)
    roots = [root(i) for i in range(len(segments))]
    _, groups = np.unique(roots, return_inverse=True)
    return groups.astype(np.int64)


def _merge_azimuths(order: Sequence[int], azimuths: np.ndarray, areas: np.ndarray, merge_deg: float
                    ) -> List[List[int]]:
    """Greedy clusters of `order` (largest first): each joins the nearest cluster whose area-weighted circular
    mean azimuth lies within merge_deg, or starts one."""
    clusters: List[List[int]] = []
    means: List[float] = []
    for i in order:
        gaps = np.abs(axial_difference_deg(azimuths[i], np.array(means)))
        k = int(np.argmin(gaps)) if len(gaps) else -1
        if k < 0 or gaps[k] > merge_deg:
            clusters.append([i])
            means.append(float(azimuths[i]))
            continue
        clusters[k].append(i)
        means[k] = axial_mean_deg(azimuths[clusters[k]], areas[clusters[k]])
    return clusters


def _squared_to_stronger(azimuths: Float[np.ndarray, "d"], areas: Float[np.ndarray, "d"],
                         groups: Sequence[int], square_deg: float, square_support: float) -> Float[np.ndarray, "d"]:
    """[D] azimuths of per-group wall directions, each one within square_deg of square to a direction of its own
    group with at least square_support times its area set square to the strongest such direction."""
    out = np.array(azimuths, dtype=np.float64)
    if square_deg <= 0:
        return out
    for k in range(len(azimuths)):
        partners = [j for j in range(len(azimuths)) if j != k and groups[j] == groups[k]
                    and areas[j] >= square_support * areas[k]
                    and abs(axial_difference_deg(azimuths[k], azimuths[j] + 90.0)) <= square_deg]
        if partners:
            out[k] = (azimuths[max(partners, key=lambda j: areas[j])] + 90.0) % 180.0
    return out


def wall_directions_record(segments: Sequence[WallSegment], gravity: np.ndarray,
                           merge_deg: float = FitConfig.direction_merge_deg, groups: Optional[np.ndarray] = None,
                           group_merge_deg: float = FitConfig.group_merge_deg,
                           square_deg: float = FitConfig.square_deg,
                           square_support: float = FitConfig.square_support) -> List[dict]:
    """Wall directions of the fitted wall segments, largest support first. Within each wall group (`groups`
    [S], e.g. `wall_groups`; None: one group) each segment, largest first, joins the nearest direction within
    merge_deg of its azimuth (whose azimuth becomes the area-weighted circular mean of its members) or starts a
    new one: a room's parallel walls share a direction. The directions of different groups then join only
    within group_merge_deg: buildings a degree or two apart keep their own. Before that, a weak direction within
    square_deg of square to one of its group with square_support times its area is set square to it, and may
    then join that group's other direction (squared: True where any member was squared; fitted_azimuth_deg: the
    members' own area-weighted azimuth). support: share of the segments' inlier area;
    support_area_m2: that area; segment_indices: its members (indices into `segments`); groups: the wall groups
    it spans."""
    if not segments:
        return []
    g = np.asarray(gravity, dtype=np.float64)
    basis = horizontal_basis(g)
    groups = np.zeros(len(segments), dtype=np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    azimuths = horizontal_angles_deg(np.stack([s.normal for s in segments]), g)
    areas = np.array([s.inlier_area for s in segments])
    by_area = sorted(range(len(segments)), key=lambda i: -areas[i])
    per_group = [members for group in np.unique(groups)
                 for members in _merge_azimuths([i for i in by_area if groups[i] == group], azimuths, areas, merge_deg)]
    direction_areas = np.array([areas[m].sum() for m in per_group])
    fitted_azimuths = np.array([axial_mean_deg(azimuths[m], areas[m]) for m in per_group])
    direction_azimuths = _squared_to_stronger(fitted_azimuths, direction_areas, [int(groups[m[0]]) for m in per_group],
                                              square_deg, square_support)
    squared = np.abs(axial_difference_deg(direction_azimuths, fitted_azimuths)) > 1e-9
    used = azimuths.copy()  # a squared direction's members count at its azimuth
    for k in np.nonzero(squared)[0]:
        used[per_group[k]] = direction_azimuths[k]
    joined = _merge_azimuths(sorted(range(len(per_group)), key=lambda k: -direction_areas[k]), direction_azimuths,
                             direction_areas, group_merge_deg)
    total = float(areas.sum())
    records = []
    for cluster in joined:
        members = np.concatenate([per_group[k] for k in cluster])
        azimuth = axial_mean_deg(used[members], areas[members])
        area = float(areas[members].sum())
        records.append({"azimuth_deg": azimuth, "normal": directions_from_angles_deg(np.array([azimuth]), basis)[0].tolist(),
                        "support": area / total, "support_area_m2": area, "segments": len(members),
                        "segment_indices": sorted(int(i) for i in members),
                        "groups": sorted({int(groups[i]) for i in members}),
                        "squared": bool(squared[cluster].any()),
                        "fitted_azimuth_deg": axial_mean_deg(azimuths[members], areas[members])})
    return sorted(records, key=lambda r: -r["support_area_m2"])


def build_structure(mesh: TriangleMesh, planes: PlaneEstimate, camera_centres: Float[np.ndarray, "n 3"],
                    class_names: Sequence[str], config: FitConfig = FitConfig(), source: Optional[dict] = None) -> dict:
    """structure.json content from a semantic mesh (sparse/0 frame) and the learned plane indicators
    (`planes`, already mapped to that frame)."""
    if planes.gravity is None:
        raise StructureError("the run's plane indicators hold no valid gravity (no floor or ceiling was found in "
                         "training); structure.json needs it")
    if mesh.vertex_probs is None:
        raise StructureError("the mesh has no class probabilities; structure.json needs the semantic mesh")
    g = np.asarray(planes.gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    frame = plan_frame(g, planes.floor_offset)
    centres = np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)
    inside = centres.mean(0) if len(centres) else None
    faces = fit_sample(mesh, config)  # all faces of a mesh up to config.sample_faces, else a weighted sample
    cells = pool_faces(faces, config)
    segments = fit_wall_segments(cells, g, inside, config)
    floor_fit = fit_class_plane(cells, FLOOR, g, config)
    ceiling_fit = fit_class_plane(cells, CEILING, g, config)
    floor_height = None if planes.floor_offset is None else -float(planes.floor_offset)
    ceiling_height = None if planes.ceiling_offset is None else float(planes.ceiling_offset)
    base = floor_height if floor_height is not None else 0.0
    groups = wall_groups(segments, g, config.group_link)
    directions = wall_directions_record(segments, g, config.direction_merge_deg, groups, config.group_merge_deg,
                                        config.square_deg, config.square_support)
    walls = []
    direction_of = {k: d for d, record in enumerate(directions) for k in record["segment_indices"]}
    for k, (seg, group) in enumerate(zip(segments, groups)):
        ends = seg.endpoints(base, g)
        azimuth = float(horizontal_angles_deg(seg.normal, g)[0])  # the plan frame's axes are horizontal_basis(g)
        walls.append({"normal": seg.normal.tolist(), "offset": seg.offset, "azimuth_deg": azimuth,
                      "tilt_deg": seg.tilt_deg, "endpoints": ends.tolist(), "endpoints_plan": to_plan(ends, frame).tolist(),
                      "length_m": seg.length, "height_range": list(seg.height_range),
                      "inlier_area_m2": seg.inlier_area, "rms_m": seg.rms, "num_cells": seg.num_cells,
                      "group": int(group), "direction_index": direction_of[k]})
    labels, areas = faces.labels, faces.areas
    # the outline from every floor vertex (one vectorised pass, the only one over the whole mesh): a sample of a
    # large floor would leave gaps wider than the outline's closing
    floor_vertices = mesh.vertex_labels == FLOOR
    outline = floor_outline(to_plan(mesh.vertices[floor_vertices], frame)) if floor_vertices.any() else np.zeros((0, 2))
    return {
        "format": FORMAT,
        "version": VERSION,
        "frame": "world frame and units of the scene's sparse/0 (metres for metric scenes)",
        "convention": CONVENTION,
        "source": dict(source or {}),
        "gravity": g.tolist(),
        "floor": None if floor_height is None else {"offset": float(planes.floor_offset), "height": floor_height,
                                                     "source": planes.source},
        "ceiling": None if ceiling_height is None else {"offset": ceiling_height, "height": ceiling_height,
                                                         "source": planes.source},
        "room_height_m": None if floor_height is None or ceiling_height is None else ceiling_height - floor_height,
        "mesh_planes": {"floor": _plane_record(floor_fit), "ceiling": _plane_record(ceiling_fit)},
        "plan_frame": {k: v.tolist() for k, v in frame.items()},
        "wall_directions": directions,
        "wall_segments": walls,
        "floor_outline_plan": outline.tolist(),
        "floor_outline_area_m2": _polygon_area(outline),
        "camera_path_plan": to_plan(centres, frame).tolist(),
        "class_area_m2": {name: float(areas[labels == c].sum()) for c, name in enumerate(class_names)},
        "fit": {"distance_m": config.distance, "cell_m": config.cell, "faces": mesh.num_faces,
                "sampled_faces": len(faces.areas), "max_wall_tilt_deg": config.max_wall_tilt_deg,
                "min_area_m2": config.min_area, "gap_m": config.gap, "consume_band": config.consume_band,
                "merge_distance_m": config.merge_distance, "direction_band": config.direction_band,
                "direction_trim": config.direction_trim, "direction_merge_deg": config.direction_merge_deg,
                "group_link_m": config.group_link, "group_merge_deg": config.group_merge_deg,
                "square_deg": config.square_deg, "square_support": config.square_support},
    }


_REQUIRED = {"format": str, "version": int, "gravity": list, "plan_frame": dict, "wall_directions": list,
             "wall_segments": list, "floor_outline_plan": list, "camera_path_plan": list}
_SEGMENT_KEYS = ("normal", "offset", "endpoints", "endpoints_plan", "inlier_area_m2", "rms_m")


def validate_structure(data: dict, path: Path) -> dict:
    """Checks the keys and shapes every reader relies on; StructureFileError naming `path` otherwise."""
    if not isinstance(data, dict):
        raise StructureFileError(f"{path}: not a JSON object")
    for key, kind in _REQUIRED.items():
        if key not in data:
            raise StructureFileError(f"{path}: missing key '{key}' (not a structure.json of ns-export atlasgs-mesh?)")
        if not isinstance(data[key], kind):
            raise StructureFileError(f"{path}: '{key}' must be a {kind.__name__}, got {type(data[key]).__name__}")
    if data["format"] != FORMAT:
        raise StructureFileError(f"{path}: format is {data['format']!r}, expected {FORMAT!r}")
    if data["version"] > VERSION:
        raise StructureFileError(f"{path}: version {data['version']} is newer than this reader ({VERSION})")
    if np.asarray(data["gravity"], dtype=np.float64).shape != (3,):
        raise StructureFileError(f"{path}: 'gravity' must hold 3 numbers")
    for name in ("floor", "ceiling"):
        plane = data.get(name)
        if plane is not None and not (isinstance(plane, dict) and isinstance(plane.get("offset"), (int, float))):
            raise StructureFileError(f"{path}: '{name}' must be null or an object with a numeric 'offset'")
    for i, seg in enumerate(data["wall_segments"]):
        missing = [k for k in _SEGMENT_KEYS if k not in seg]
        if missing:
            raise StructureFileError(f"{path}: wall_segments[{i}] lacks {missing}")
        if np.asarray(seg["normal"], dtype=np.float64).shape != (3,) or \
                np.asarray(seg["endpoints_plan"], dtype=np.float64).shape != (2, 2):
            raise StructureFileError(f"{path}: wall_segments[{i}] needs a normal [3] and endpoints_plan [2, 2]")
    for i, d in enumerate(data["wall_directions"]):
        if "azimuth_deg" not in d or np.asarray(d.get("normal"), dtype=np.float64).shape != (3,):
            raise StructureFileError(f"{path}: wall_directions[{i}] needs azimuth_deg and a normal [3]")
    return data


def read_structure(path: Path) -> dict:
    """Parses and validates a structure.json; StructureFileError naming the file on any problem."""
    import json

    path = Path(path)
    if not path.is_file():
        raise StructureFileError(f"{path}: not found (export the run with ns-export atlasgs-mesh first)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StructureFileError(f"{path}: not readable as JSON ({err})") from None
    return validate_structure(data, path)
