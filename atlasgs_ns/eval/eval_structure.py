"""`atlasgs-eval-structure --run-dir EXPORT --scene SCENE`: an export's structure.json and semantic mesh
against the scene's ground truth (gt/planes.json, gt/mesh.ply + gt/face_labels.npy, gt/semantics/).

Metrics (all in the frame and units of sparse/0):
- gravity: angle between the exported and the true up vector (degrees).
- floor / ceiling: signed height error (exported minus true, along the true up vector) of the exported
  plane at the point of the true plane below (above) the mean camera centre.
- wall directions: true directions (wall_normals) matched one-to-one to exported ones (Hungarian, on the
  sign-free angle between their horizontal parts); errors in degrees. "recovered": how many true
  directions pair one-to-one with an exported one within DIRECTION_TOLERANCE_DEG, in the largest pairing
  that uses only such pairs (the unbounded match above may trade a close pair for the sum). Each true direction also gets the
  area of its walls that the sparse/0 cameras see (true mesh ray-cast into every view): a direction with
  less than SEEN_AREA_M2 seen cannot be recovered from the photos, and the summary counts it apart.
- wall segments: each true wall is matched to the exported segment with a normal within 10 deg whose
  line passes nearest its midpoint (within 0.5 m); offset error = signed distance of the true midpoint
  from the exported plane (positive: the exported wall lies on the side its normal points to, inside the
  room or out in the street), the angle, and the direction error: the angle between the true wall and the
  exported wall direction its segment belongs to (structure.json's direction_index).
- facade directions (truth whose walls name a building, e.g. the generator's city blocks): the directions
  scored per building, so that a facade is never paired with another building's direction. Each true
  direction of a building (its facades within SEEN_DIRECTION_DEG) takes the smallest direction error of
  its facades; recovered within DIRECTION_TOLERANCE_DEG; seen: the cameras see SEEN_AREA_M2 of its facades.
- labels: per-class accuracy (recall) of the mesh labels, (a) in 3D: each exported face's label against
  the label of the nearest true face (faces within 5 cm of the truth, weighted by area); (b) in the
  views: the exported mesh ray-cast into every sparse/0 camera against gt/semantics/, beside the input
  pseudo-labels semantics/ on the same pixels; (c) in the views on the surface: (b) restricted to the
  pixels where the mesh's hit lies within LABEL_DISTANCE_M of the true depth (gt/depth/), so that a
  pixel where the ray meets the wrong surface (a furniture silhouette the mesh misses) counts against
  the geometry, scored by the mesh metrics, and not against the labels.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from atlasgs_ns.data import contract
from atlasgs_ns.eval.depth_render import pixel_rays_camera
from atlasgs_ns.eval.eval_mesh import EvalInputError, find_sparse_dir, load_colmap_cameras
from atlasgs_ns.eval.semantic_iou import ConfusionMatrix
from atlasgs_ns.eval.structure_truth import StructureTruth, TruthError, read_structure_truth, read_true_mesh
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.mesh_io import MeshFileError, read_mesh
from atlasgs_ns.structure_export.atomic import write_json
from atlasgs_ns.structure_export.planes import face_probs
from atlasgs_ns.structure_export.structure import StructureError, point_segment_distance, read_structure

WALL = 1  # class index of walls (data.contract.CLASS_NAMES)
MATCH_ANGLE_DEG = 10.0
MATCH_DISTANCE_M = 0.5
LABEL_DISTANCE_M = 0.05
DIRECTION_TOLERANCE_DEG = 2.0
"""A true wall direction is recovered when an exported one lies within this (one-to-one)."""
SEEN_AREA_M2 = 1.0
"""A true wall direction counts as seen when the cameras see at least this much of its walls."""
SEEN_DIRECTION_DEG = 1.0
"""A true wall face belongs to the true direction within this angle of its normal."""


@dataclass
class EvalStructureArgs:
    """Score an export's structure.json and semantic mesh against a scene's structure ground truth."""

    run_dir: Path
    """Export folder of ns-export atlasgs-mesh (structure.json and mesh.ply with class probabilities)."""
    scene: Path
    """Scene folder with gt/planes.json (and gt/mesh.ply, gt/face_labels.npy, gt/semantics/ for the labels)."""
    output: Optional[Path] = None
    """Write the metrics as JSON here (default RUN_DIR/eval_structure.json)."""
    overwrite: bool = False


def angle_deg(a: np.ndarray, b: np.ndarray, sign_free: bool = False) -> float:
    """Angle between two vectors in degrees (sign_free: between their lines, at most 90)."""
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, abs(c) if sign_free else max(-1.0, c))))


def _horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    h = np.asarray(v, dtype=np.float64) - (np.asarray(v) @ up) * up
    return h / np.linalg.norm(h)


def plane_height_error(g_pred: np.ndarray, value_pred: float, g_true: np.ndarray, value_true: float,
                       centre: np.ndarray, kind: str) -> float:
    """Signed error along g_true of the exported floor (kind 'floor': d + g.p = 0) or ceiling ('ceiling':
    d - g.p = 0) at the true plane's point nearest `centre`."""
    sign = 1.0 if kind == "floor" else -1.0
    q = centre - (g_true @ centre + sign * value_true) * g_true  # the true plane: g.p = -sign * d
    return float(-(g_pred @ q + sign * value_pred) / (g_pred @ g_true))


def direction_errors_deg(pred: np.ndarray, true: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[T, P] sign-free angles (degrees) between the horizontal parts of true [T, 3] and exported [P, 3] directions."""
    return np.array([[angle_deg(_horizontal(t, up), _horizontal(p, up), sign_free=True) for p in pred]
                     for t in true]).reshape(len(true), len(pred))


def recovered_directions(cost: np.ndarray, tolerance_deg: float = DIRECTION_TOLERANCE_DEG) -> List[Optional[float]]:
    """Per true direction (row of `cost`, direction_errors_deg), the error of the exported one it is paired with in
    the largest one-to-one pairing that uses only pairs within tolerance_deg (ties: the smallest total error), or None."""
    from scipy.optimize import linear_sum_assignment

    out: List[Optional[float]] = [None] * cost.shape[0]
    if cost.size == 0:
        return out
    rows, cols = linear_sum_assignment(np.where(cost <= tolerance_deg, cost, 1e6))
    for r, c in zip(rows, cols):
        if cost[r, c] <= tolerance_deg:
            out[int(r)] = float(cost[r, c])
    return out


def match_directions(cost: np.ndarray) -> List[dict]:
    """Per true direction (row of `cost`, direction_errors_deg), its exported match in the one-to-one pairing of
    the smallest total error, and that error."""
    from scipy.optimize import linear_sum_assignment

    if cost.size == 0:
        return [{"true_index": i, "pred_index": None, "error_deg": None} for i in range(cost.shape[0])]
    rows, cols = linear_sum_assignment(cost)
    found = {int(r): int(c) for r, c in zip(rows, cols)}
    return [{"true_index": i, "pred_index": found.get(i), "error_deg": None if i not in found else float(cost[i, found[i]])}
            for i in range(cost.shape[0])]


def match_walls(structure: dict, truth: StructureTruth) -> List[dict]:
    up = truth.gravity
    segments, directions = structure["wall_segments"], structure.get("wall_directions", [])
    out = []
    for i, wall in enumerate(truth.walls):
        best, best_dist = None, math.inf
        mid = wall.midpoint
        for k, seg in enumerate(segments):
            n = np.asarray(seg["normal"], dtype=np.float64)
            if angle_deg(_horizontal(n, up), _horizontal(wall.normal, up), sign_free=True) > MATCH_ANGLE_DEG:
                continue
            ends = np.asarray(seg["endpoints"], dtype=np.float64)
            flat = [e - (e @ up) * up for e in (mid, ends[0], ends[1])]
            dist = point_segment_distance(*flat)
            if dist < best_dist and dist <= MATCH_DISTANCE_M:
                best, best_dist = k, dist
        row = {"true_index": i, "true_length_m": wall.length, "pred_index": best}
        if best is not None:
            seg = segments[best]
            n, d = np.asarray(seg["normal"], dtype=np.float64), float(seg["offset"])
            if n @ wall.normal < 0:
                n, d = -n, -d
            row.update({"offset_error_m": float(-(n @ mid + d)),  # > 0: exported wall inside the room
                        "angle_error_deg": angle_deg(n, wall.normal), "pred_length_m": float(seg["length_m"])})
            index = seg.get("direction_index")
            if index is not None and 0 <= int(index) < len(directions):
                direction = np.asarray(directions[int(index)]["normal"], dtype=np.float64)
                row["direction_error_deg"] = angle_deg(_horizontal(direction, up), _horizontal(wall.normal, up),
                                                       sign_free=True)
        out.append(row)
    return out


def facade_directions(truth: StructureTruth, walls: List[dict], seen_per_wall: Optional[np.ndarray]) -> List[dict]:
    """Per building and true direction (walls [W] rows of match_walls, truth.walls with their group): its facades,
    the smallest direction error among them (None: none matched) and, with `seen_per_wall` [W], their seen area.
    Empty when no true wall names a building."""
    up = truth.gravity
    units: List[dict] = []
    for i, wall in enumerate(truth.walls):
        if wall.group is None:
            continue
        flat = _horizontal(wall.normal, up)
        unit = next((u for u in units if u["building"] == wall.group
                     and angle_deg(u["_flat"], flat, sign_free=True) <= SEEN_DIRECTION_DEG), None)
        if unit is None:
            unit = {"building": wall.group, "_flat": flat, "walls": []}
            units.append(unit)
        unit["walls"].append(i)
    out = []
    for unit in units:
        errors = [walls[i]["direction_error_deg"] for i in unit["walls"] if "direction_error_deg" in walls[i]]
        row = {"building": unit["building"], "walls": unit["walls"], "error_deg": min(errors) if errors else None}
        if seen_per_wall is not None:
            row["seen_area_m2"] = float(sum(seen_per_wall[i] for i in unit["walls"]))
        out.append(row)
    return out


def facade_summary(units: List[dict]) -> dict:
    """How many of the per-building directions are recovered (within DIRECTION_TOLERANCE_DEG), over all and over
    the seen ones (seen area >= SEEN_AREA_M2), and the largest error of the matched seen ones."""
    def ok(u):
        return u["error_deg"] is not None and u["error_deg"] <= DIRECTION_TOLERANCE_DEG

    seen = [u for u in units if u.get("seen_area_m2", math.inf) >= SEEN_AREA_M2]
    errors = [u["error_deg"] for u in seen if u["error_deg"] is not None]
    return {"true": len(units), "recovered": sum(ok(u) for u in units), "seen": len(seen),
            "seen_recovered": sum(ok(u) for u in seen), "seen_max": max(errors) if errors else None,
            "buildings": len({u["building"] for u in units}), "tolerance_deg": DIRECTION_TOLERANCE_DEG}


def _mean_camera_centre(scene: Path) -> np.ndarray:
    cams = load_colmap_cameras(find_sparse_dir(scene))
    return np.mean([-c.viewmat[:3, :3].T @ c.viewmat[:3, 3] for c in cams], axis=0)


def _per_class(matrix: np.ndarray) -> Dict[str, float]:
    """Per-class accuracy (recall, %) and the overall accuracy from a confusion matrix [truth, predicted]."""
    out = {}
    for c, name in enumerate(contract.CLASS_NAMES):
        total = matrix[c].sum()
        out[name] = float(100.0 * matrix[c, c] / total) if total > 0 else float("nan")
    out["overall"] = float(100.0 * np.trace(matrix) / max(matrix.sum(), 1e-12))
    return out


def labels_3d(mesh: TriangleMesh, gt: TriangleMesh, gt_labels: np.ndarray) -> dict:
    """Area-weighted confusion of the exported faces' labels against the nearest true face's label."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.faces.astype(np.uint32)))
    centroids = mesh.vertices[mesh.faces].mean(axis=1).astype(np.float32)
    result = scene.compute_closest_points(o3d.core.Tensor(centroids))
    nearest = result["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(result["points"].numpy() - centroids, axis=1)
    near = dist <= LABEL_DISTANCE_M
    truth, pred, area = gt_labels[nearest[near]].astype(np.int64), face_probs(mesh).argmax(1)[near], mesh.face_areas()[near]
    k = contract.NUM_CLASSES
    matrix = np.bincount(truth * k + pred, weights=area, minlength=k * k).reshape(k, k)
    return {"accuracy_pct": _per_class(matrix), "area_within_m2": float(area.sum()),
            "area_beyond_m2": float(mesh.face_areas()[~near].sum()), "distance_m": LABEL_DISTANCE_M}


def _sparse_rays(view, hw: tuple) -> np.ndarray:
    """float32 [H*W, 6] camera-centre / direction rays of a COLMAP view at label-map size hw."""
    K = view.K * np.array([[hw[1] / view.width], [hw[0] / view.height], [1.0]])
    R, t = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
    dirs = pixel_rays_camera(K, hw[1], hw[0]) @ R
    return np.concatenate([np.broadcast_to(-R.T @ t, dirs.shape), dirs], -1).astype(np.float32).reshape(-1, 6)


def seen_faces(scene: Path, gt: TriangleMesh) -> np.ndarray:
    """bool [F]: the faces of the true mesh that some sparse/0 camera sees (ray-cast at the cameras' resolution)."""
    import open3d as o3d

    from atlasgs_ns.data.contract.sparse_model import read_colmap_model

    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.faces.astype(np.uint32)))
    seen = np.zeros(gt.num_faces, dtype=bool)
    for view in read_colmap_model(find_sparse_dir(scene), need_points=False).views:
        ids = raycast.cast_rays(o3d.core.Tensor(_sparse_rays(view, (view.height, view.width))))["primitive_ids"].numpy()
        seen[ids[ids != o3d.t.geometry.RaycastingScene.INVALID_ID].astype(np.int64)] = True
    return seen


def seen_area_per_wall(truth: StructureTruth, gt: TriangleMesh, gt_labels: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """float [W]: seen area (m^2) of each true wall: the seen wall faces on its plane (within SEEN_DIRECTION_DEG and
    MATCH_DISTANCE_M / 10) whose foot lies on its floor segment."""
    up = truth.gravity
    walls = seen & (gt_labels == WALL)
    centroids = gt.vertices[gt.faces[walls]].mean(1)
    normals, areas = gt.face_normals()[walls], gt.face_areas()[walls]
    near = MATCH_DISTANCE_M / 10
    flat = centroids - np.outer(centroids @ up, up)
    out = np.zeros(len(truth.walls))
    for i, wall in enumerate(truth.walls):
        foot = point_segment_distance(flat, *(e - (e @ up) * up for e in wall.endpoints))
        member = ((np.abs(normals @ wall.normal) >= np.cos(np.radians(SEEN_DIRECTION_DEG)))
                  & (np.abs(centroids @ wall.normal + wall.offset) <= near) & (foot <= near))
        out[i] = float(areas[member].sum())
    return out


def seen_wall_area(truth: StructureTruth, gt: TriangleMesh, gt_labels: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """float [K] area (m^2) of the true wall faces (gt [F faces], gt_labels [F]) of each true direction that some
    sparse/0 camera sees (`seen`: seen_faces)."""
    walls = seen & (gt_labels == WALL)
    up = truth.gravity
    wall_normals = gt.face_normals()[walls]
    flat = wall_normals - np.outer(wall_normals @ up, up)
    flat /= np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)
    true_flat = np.stack([_horizontal(t, up) for t in truth.wall_normals])
    cos = np.abs(flat @ true_flat.T)  # [faces, K], sign-free
    nearest = cos.argmax(1)
    member = cos[np.arange(len(flat)), nearest] >= np.cos(np.radians(SEEN_DIRECTION_DEG))
    area = gt.face_areas()[walls]
    return np.bincount(nearest[member], weights=area[member], minlength=len(truth.wall_normals)).astype(np.float64)


def direction_summary(matches: List[dict], seen: Optional[np.ndarray], exported: int) -> dict:
    """Max / mean matched error over all true directions, how many are recovered (matches' recovered_error_deg),
    and, with `seen`, the same over the seen ones (seen area >= SEEN_AREA_M2)."""
    errors = [m["error_deg"] for m in matches if m["error_deg"] is not None]
    out = {"max": max(errors) if errors else None, "mean": float(np.mean(errors)) if errors else None,
           "true": len(matches), "exported": exported,
           "recovered": sum(m["recovered_error_deg"] is not None for m in matches),
           "recovered_tolerance_deg": DIRECTION_TOLERANCE_DEG}
    if seen is not None:
        seen_idx = [i for i in range(len(matches)) if seen[i] >= SEEN_AREA_M2]
        seen_errors = [matches[i]["error_deg"] for i in seen_idx if matches[i]["error_deg"] is not None]
        out.update({"seen": len(seen_idx), "seen_matched": len(seen_errors),
                    "seen_max": max(seen_errors) if seen_errors else None, "seen_area_min_m2": SEEN_AREA_M2})
    return out


def labels_in_views(mesh: TriangleMesh, scene: Path) -> dict:
    """Mesh labels ray-cast into the sparse/0 cameras vs gt/semantics/, and the pseudo-labels semantics/
    on the same pixels (those the mesh covers)."""
    import open3d as o3d

    from atlasgs_ns.data.contract.sparse_model import read_colmap_model

    gt_dir, pseudo_dir = scene / "gt" / "semantics", scene / "semantics"
    for folder in (gt_dir, pseudo_dir):
        if not folder.is_dir():
            raise TruthError(f"{folder}: missing; the label scores in the views need it")
    gt_files, pseudo_files = contract.list_map_files(gt_dir), contract.list_map_files(pseudo_dir)
    model = read_colmap_model(find_sparse_dir(scene), need_points=False)
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    face_labels = face_probs(mesh).argmax(1)
    depth_files = {path.stem: path for path in sorted((scene / "gt" / "depth").glob("*.npy"))}  # optional
    ours, pseudo = ConfusionMatrix(), ConfusionMatrix()
    ours_on_surface, pseudo_on_surface = ConfusionMatrix(), ConfusionMatrix()
    used = with_depth = 0
    for view in sorted(model.views, key=lambda v: v.name):
        stem = Path(view.name).stem
        if stem not in gt_files or stem not in pseudo_files:
            continue
        hw = contract.peek_map_hw(gt_files[stem])
        truth, _ = contract.read_semantics(gt_files[stem], hw)
        given, _ = contract.read_semantics(pseudo_files[stem], contract.peek_map_hw(pseudo_files[stem]))
        if given.shape != truth.shape:
            from atlasgs_ns.data.resize import resize_labels

            given = resize_labels(given, truth.shape)
        rays = _sparse_rays(view, hw).reshape(hw[0], hw[1], 6)
        cast = raycast.cast_rays(o3d.core.Tensor(rays))
        ids = cast["primitive_ids"].numpy().astype(np.int64)
        hit = ids != o3d.t.geometry.RaycastingScene.INVALID_ID
        rendered = np.where(hit, face_labels[np.where(hit, ids, 0)], 0)
        ours.add(truth.astype(np.int64), rendered, hit)
        pseudo.add(truth.astype(np.int64), given.astype(np.int64), hit)
        used += 1
        if stem in depth_files:
            true_depth = np.load(depth_files[stem])
            if true_depth.shape != hw:
                raise TruthError(f"{depth_files[stem]}: depth map {true_depth.shape} does not match its label map {hw}")
            on_surface = hit & (true_depth > 0) & (np.abs(cast["t_hit"].numpy() - true_depth) <= LABEL_DISTANCE_M)
            ours_on_surface.add(truth.astype(np.int64), rendered, on_surface)
            pseudo_on_surface.add(truth.astype(np.int64), given.astype(np.int64), on_surface)
            with_depth += 1
    if used == 0:
        raise TruthError(f"{gt_dir}: no label map matches an image of the COLMAP model")
    result = {"mesh_labels_pct": _per_class(ours.matrix), "pseudo_labels_pct": _per_class(pseudo.matrix), "views": used}
    if with_depth:  # t_hit is z-depth: the rays' directions have camera z = 1
        result.update({"mesh_labels_on_surface_pct": _per_class(ours_on_surface.matrix),
                       "pseudo_labels_on_surface_pct": _per_class(pseudo_on_surface.matrix),
                       "on_surface_pct_of_covered": 100.0 * ours_on_surface.matrix.sum() / max(ours.matrix.sum(), 1),
                       "views_with_depth": with_depth})
    return result


def evaluate_structure(run_dir: Path, scene: Path) -> dict:
    """All metrics; raises StructureError / TruthError / MeshFileError naming the file."""
    structure = read_structure(Path(run_dir) / "structure.json")
    mesh_path = Path(run_dir) / "mesh.ply"
    mesh = read_mesh(mesh_path)
    if mesh.vertex_probs is None:
        raise StructureError(f"{mesh_path}: no class probabilities (prob_<class> vertex properties); export the "
                             "run with --semantic-mesh True (an atlasgs run)")
    truth = read_structure_truth(scene)
    g_pred = np.asarray(structure["gravity"], dtype=np.float64)
    g_pred /= np.linalg.norm(g_pred)
    centre = _mean_camera_centre(Path(scene))
    out: dict = {"run_dir": str(run_dir), "scene": str(scene), "gravity_error_deg": angle_deg(g_pred, truth.gravity)}
    for kind, true_value in (("floor", truth.floor_offset), ("ceiling", truth.ceiling_offset)):
        pred = structure.get(kind)
        out[f"{kind}_height_error_m"] = None if pred is None or true_value is None else plane_height_error(
            g_pred, float(pred["offset"]), truth.gravity, true_value, centre, kind)
        fit = (structure.get("mesh_planes") or {}).get(kind)
        if fit is not None and true_value is not None:  # the plane fitted to the mesh: n.p + d = 0, n up
            n = np.asarray(fit["normal"], dtype=np.float64)
            value = float(fit["offset"]) if kind == "floor" else -float(fit["offset"])
            out[f"{kind}_mesh_fit_height_error_m"] = plane_height_error(n, value, truth.gravity, true_value, centre, kind)
    pred_dirs = np.asarray([d["normal"] for d in structure["wall_directions"]], dtype=np.float64).reshape(-1, 3)
    gt_mesh, gt_labels = read_true_mesh(Path(scene))
    cost = direction_errors_deg(pred_dirs, truth.wall_normals, truth.gravity)
    out["wall_directions"] = match_directions(cost)
    seen = visible = None
    if gt_mesh is not None and len(truth.wall_normals):
        visible = seen_faces(Path(scene), gt_mesh)
        seen = seen_wall_area(truth, gt_mesh, gt_labels, visible)
        for match in out["wall_directions"]:
            match["seen_area_m2"] = float(seen[match["true_index"]])
    recovered = recovered_directions(cost)
    for match, error in zip(out["wall_directions"], recovered):
        match["recovered_error_deg"] = error
    out["wall_direction_error_deg"] = direction_summary(out["wall_directions"], seen, len(pred_dirs))
    out["walls"] = match_walls(structure, truth)
    offsets = [abs(w["offset_error_m"]) for w in out["walls"] if w["pred_index"] is not None]
    out["wall_segment_error"] = {"source": truth.walls_source, "true": len(truth.walls), "matched": len(offsets),
                                 "exported": len(structure["wall_segments"]),
                                 "mean_abs_offset_m": float(np.mean(offsets)) if offsets else None,
                                 "max_abs_offset_m": max(offsets) if offsets else None}
    if any(w.group is not None for w in truth.walls):
        seen_walls = None if visible is None else seen_area_per_wall(truth, gt_mesh, gt_labels, visible)
        out["facade_directions"] = facade_directions(truth, out["walls"], seen_walls)
        out["facade_direction_summary"] = facade_summary(out["facade_directions"])
    if gt_mesh is not None:
        out["labels_3d"] = labels_3d(mesh, gt_mesh, gt_labels)
    out["labels_in_views"] = labels_in_views(mesh, Path(scene))
    return out


def format_table(m: dict) -> str:
    def cm(v):
        return "n/a" if v is None else f"{v * 100:+.2f} cm"

    lines = [f"gravity error          {m['gravity_error_deg']:.3f} deg",
             f"floor height error     {cm(m['floor_height_error_m'])}   (mesh fit {cm(m.get('floor_mesh_fit_height_error_m'))})",
             f"ceiling height error   {cm(m['ceiling_height_error_m'])}   (mesh fit {cm(m.get('ceiling_mesh_fit_height_error_m'))})"]
    wd = m["wall_direction_error_deg"]
    lines.append(f"wall directions        {wd['true']} true, {wd['exported']} exported; matched errors (deg): "
                 + ", ".join("n/a" if d["error_deg"] is None else f"{d['error_deg']:.2f}" for d in m["wall_directions"]))
    if "recovered" in wd:
        lines.append(f"  recovered             {wd['recovered']} of {wd['true']} within {wd['recovered_tolerance_deg']:g} deg "
                     "(one-to-one, only pairs within it)")
    if "seen" in wd:
        seen_max = "n/a" if wd["seen_max"] is None else f"{wd['seen_max']:.2f}"
        lines.append(f"  seen by the cameras   {wd['seen']} of them (>= {wd['seen_area_min_m2']:g} m^2 of wall seen), "
                     f"{wd['seen_matched']} matched, max error {seen_max} deg; seen m^2: "
                     + ", ".join(f"{d['seen_area_m2']:.1f}" for d in m["wall_directions"]))
    ws = m["wall_segment_error"]
    lines.append(f"wall segments          {ws['matched']}/{ws['true']} true walls matched ({ws['exported']} exported); "
                 f"offset errors (cm): " + ", ".join("n/a" if w["pred_index"] is None else f"{w['offset_error_m'] * 100:+.1f}"
                                                     for w in m["walls"]))
    if "facade_direction_summary" in m:
        fs = m["facade_direction_summary"]
        seen_max = "n/a" if fs["seen_max"] is None else f"{fs['seen_max']:.2f}"
        lines.append(f"facade directions      per building ({fs['buildings']} buildings): {fs['recovered']} of {fs['true']} "
                     f"within {fs['tolerance_deg']:g} deg; seen {fs['seen_recovered']} of {fs['seen']}, max error {seen_max} deg")
        lines.append("  building: errors (deg) [seen m^2]  " + "; ".join(
            f"{u['building']}: " + ("none" if u["error_deg"] is None else f"{u['error_deg']:.2f}")
            + (f" [{u['seen_area_m2']:.1f}]" if "seen_area_m2" in u else "") for u in m["facade_directions"]))
    names = list(contract.CLASS_NAMES) + ["overall"]
    lines.append("per-class accuracy %   " + " ".join(f"{n:>8}" for n in names))
    rows = []
    if "labels_3d" in m:
        rows.append(("mesh (3D, area)", m["labels_3d"]["accuracy_pct"]))
    views = m["labels_in_views"]
    rows += [("mesh (in views)", views["mesh_labels_pct"]), ("pseudo-labels", views["pseudo_labels_pct"])]
    if "mesh_labels_on_surface_pct" in views:
        rows += [("mesh (on surface)", views["mesh_labels_on_surface_pct"]),
                 ("pseudo (on surface)", views["pseudo_labels_on_surface_pct"])]
    for name, row in rows:
        lines.append(f"  {name:<20} " + " ".join(f"{row[n]:8.2f}" for n in names))
    if "on_surface_pct_of_covered" in views:
        lines.append(f"  on surface: the {views['on_surface_pct_of_covered']:.1f} % of the covered pixels where the mesh lies "
                     f"within {LABEL_DISTANCE_M * 100:g} cm of the true depth")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    import tyro

    args = tyro.cli(EvalStructureArgs, args=argv)
    output = args.output or Path(args.run_dir) / "eval_structure.json"
    if output.exists() and not args.overwrite:
        print(f"atlasgs-eval-structure: error: {output}: exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        metrics = evaluate_structure(Path(args.run_dir), Path(args.scene))
    except (StructureError, TruthError, MeshFileError, EvalInputError, contract.SceneDataError) as err:
        print(f"atlasgs-eval-structure: error: {err}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    write_json(output, metrics, overwrite=args.overwrite)
    print(f"wrote {output}")
    return 0


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
