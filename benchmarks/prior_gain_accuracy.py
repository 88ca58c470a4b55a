"""How well the aligned depth priors alone place the walls, with and without the smooth gain (data/prior_gain.py).

For each scene and each gain grid (0 = the image's scale and shift only), every view's prior is aligned as the
dataparser aligns it (to its own SfM points, or to the other views' seeds), and compared with the exact depth:
the median relative depth error over all valid pixels and over the true wall pixels, and, for each true wall
segment, the horizontal direction of the aligned priors back-projected on its pixels (all views pooled), against
the wall's true direction. No training: what the depth term is asked to reproduce. Needs scenes made by
atlasgs-make-scene (gt/depth, gt/semantics, gt/planes.json).

    python benchmarks/prior_gain_accuracy.py --scene urban=scenes/urban_small --scene small=scenes/small \
        --nodes 0 4 5 6 --out OUT.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Dict, List

import numpy as np

from atlasgs_ns.file_modes import replace_atomically

WALL = 1
ON_WALL_M = 0.05  # a pixel belongs to a true wall when its exact depth point lies this close to the wall's plane
MARGIN_M = 0.3  # ... and this far inside the wall's ends, above the ground and below its top (away from corners)
MIN_PIXELS = 50  # a view contributes to a wall with at least this many of its pixels
STRIDE = 2  # every STRIDE-th pixel is back-projected


def wall_pixels(points: np.ndarray, segment: dict, up: np.ndarray, floor_offset: float) -> np.ndarray:
    """[P] whether the exact depth points [P, 3] lie on the inner part of a true wall segment (gt/planes.json;
    heights along `up` above the floor d_f + up.p = 0)."""
    normal, ends = np.asarray(segment["normal"]), np.asarray(segment["endpoints"])
    along = np.cross(up, normal)
    lo, hi = sorted(ends @ along)
    t, height = points @ along, points @ up + floor_offset
    return ((np.abs(points @ normal + segment["offset"]) < ON_WALL_M) & (t > lo + MARGIN_M) & (t < hi - MARGIN_M)
            & (height > MARGIN_M) & (height < segment["height"] - MARGIN_M))


def horizontal_direction_error_deg(points: np.ndarray, normal: np.ndarray, up: np.ndarray) -> float:
    """Angle between the horizontal normal of the line fitted (PCA) to the points' plan positions and `normal`."""
    from atlasgs_ns.atlanta.wall_directions import horizontal_basis
    from atlasgs_ns.eval.eval_structure import angle_deg

    basis = horizontal_basis(up)
    plan = points @ basis.T
    fitted = np.linalg.svd(plan - plan.mean(0), full_matrices=False)[2][1] @ basis
    return angle_deg(fitted, normal, sign_free=True)


def measure(scene: Path, nodes: int, smoothness: float) -> dict:
    import cv2

    from atlasgs_ns.data import contract
    from atlasgs_ns.data.colmap_model import read_colmap_model
    from atlasgs_ns.data.prior_seeds import backproject, depth_prior_seed_points

    kind = json.loads((scene / "scene.json").read_text())["depth_prior"]
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    files = contract.list_map_files(scene / "depth_priors")
    stems = [Path(v.name).stem for v in views]
    _, _, alignments = depth_prior_seed_points(model, views, [files[s] for s in stems], None, kind, 8,
                                               gain_nodes=nodes, gain_smoothness=smoothness)
    truth = json.loads((scene / "gt" / "planes.json").read_text())
    segments, floor_offset = truth["wall_segments"], float(truth["floor_offset"] or 0.0)
    up = np.asarray(truth["gravity"], dtype=np.float64) / np.linalg.norm(truth["gravity"])
    pooled: Dict[int, List[np.ndarray]] = {k: [] for k in range(len(segments))}
    errors_all, errors_wall = [], []
    for view, stem, alignment in zip(views, stems, alignments):
        if alignment is None:
            continue
        prior, valid = contract.read_depth_prior(files[stem], (view.height, view.width))
        exact = np.load(scene / "gt" / "depth" / f"{stem}.npy")
        labels = cv2.imread(str(scene / "gt" / "semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        depth = alignment.depth(prior, kind)
        ok = valid & (exact > 0) & (depth > 0)
        relative = np.abs(depth / np.where(ok, exact, 1.0) - 1.0)
        errors_all.append(np.median(relative[ok]))
        if (ok & (labels == WALL)).any():
            errors_wall.append(np.median(relative[ok & (labels == WALL)]))
        exact_points, _ = backproject(exact, ok, view, STRIDE)
        prior_points, _ = backproject(depth, ok, view, STRIDE)
        for k, segment in enumerate(segments):
            on = wall_pixels(exact_points, segment, up, floor_offset)
            if on.sum() >= MIN_PIXELS:
                pooled[k].append(prior_points[on])
    walls = {k: horizontal_direction_error_deg(np.concatenate(p), np.asarray(segments[k]["normal"]), up)
             for k, p in pooled.items() if p}
    directions = np.array(list(walls.values()))
    return {"nodes": nodes, "smoothness": smoothness, "views": len(errors_all),
            "median_relative_error_pct": 100 * float(np.median(errors_all)),
            "median_relative_error_walls_pct": 100 * float(np.median(errors_wall)) if errors_wall else None,
            "walls": len(walls), "wall_direction_error_deg": walls,
            "mean_wall_direction_error_deg": float(directions.mean()) if len(directions) else None,
            "max_wall_direction_error_deg": float(directions.max()) if len(directions) else None,
            "walls_over_2_deg": int((directions > 2.0).sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", action="append", required=True, help="NAME=FOLDER (repeatable)")
    parser.add_argument("--nodes", type=int, nargs="+", default=[0, 4, 5, 6])
    parser.add_argument("--smoothness", type=float, default=0.1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    scenes = dict(item.split("=", 1) for item in args.scene)
    results = {name: [measure(Path(folder), n, args.smoothness) for n in args.nodes] for name, folder in scenes.items()}
    print("| scene | gain nodes | views | median depth error % (walls) | walls | wall direction error deg: mean / max "
          "| over 2 deg |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        for r in rows:
            print(f"| {name} | {r['nodes'] or 'none'} | {r['views']} | {r['median_relative_error_pct']:.2f} "
                  f"({r['median_relative_error_walls_pct']:.2f}) | {r['walls']} | "
                  f"{r['mean_wall_direction_error_deg']:.2f} / {r['max_wall_direction_error_deg']:.2f} | "
                  f"{r['walls_over_2_deg']} |")
    replace_atomically(args.out, json.dumps({"scenes": scenes, "results": results}, indent=2).encode())


if __name__ == "__main__":
    main()
