"""Do the wall directions of finished exports change with a direction setting? Recomputes structure.json's
`wall_directions` from its own wall segments (azimuth, inlier area, wall group: the fit's output, which the
direction settings do not touch) with the current defaults or with FitConfig fields given as a variant, and scores
the stored and the recomputed directions the way atlasgs-eval-structure does: true wall directions recovered within
2 deg one-to-one and, where the ground truth names buildings, the per-building facade directions within 2 deg.

    python benchmarks/wall_directions_from_segments.py --export NAME STRUCTURE_JSON SCENE [--export ...] \
        [--variant square_deg=0] [--out TABLE.md]

Only the direction record is recomputed (no mesh, no fit), so it takes a second per export and shows exactly what
a re-export of the same training would write for the directions; the stored settings of the merge
(direction_merge_deg, group_merge_deg) are kept.
"""

from __future__ import annotations

import argparse
import copy
import json
from dataclasses import replace
from pathlib import Path
from typing import List, Optional

import numpy as np

from wall_fit_seeds import parse_variant


def recomputed(structure: dict, settings: dict) -> dict:
    """A copy of `structure` whose wall_directions (and each segment's direction_index) are recomputed from its
    wall segments with FitConfig defaults, the stored merge angles and `settings`."""
    from atlasgs_ns.structure_export.planes import FitConfig, WallSegment
    from atlasgs_ns.structure_export.structure import wall_directions_record

    stored = structure.get("fit") or {}
    config = replace(FitConfig(), direction_merge_deg=stored.get("direction_merge_deg", FitConfig.direction_merge_deg),
                     group_merge_deg=stored.get("group_merge_deg", FitConfig.group_merge_deg), **settings)
    walls = structure["wall_segments"]
    segments = [WallSegment(normal=np.asarray(w["normal"], dtype=np.float64), offset=float(w["offset"]),
                            inlier_area=float(w["inlier_area_m2"]), rms=float(w["rms_m"]), num_cells=int(w["num_cells"]))
                for w in walls]
    groups = np.array([int(w.get("group", 0)) for w in walls], dtype=np.int64)
    records = wall_directions_record(segments, np.asarray(structure["gravity"], dtype=np.float64),
                                     config.direction_merge_deg, groups, config.group_merge_deg,
                                     config.square_deg, config.square_support)
    out = copy.deepcopy(structure)
    out["wall_directions"] = records
    for d, record in enumerate(records):
        for k in record["segment_indices"]:
            out["wall_segments"][k]["direction_index"] = d
    return out


def score(structure: dict, scene: Path) -> dict:
    """Directions recovered within 2 deg (one-to-one) and, with buildings, facade directions within 2 deg."""
    from atlasgs_ns.eval.eval_structure import (direction_errors_deg, facade_directions, facade_summary,
                                                match_walls, recovered_directions)
    from atlasgs_ns.eval.structure_truth import read_structure_truth

    truth = read_structure_truth(scene)
    pred = np.asarray([d["normal"] for d in structure["wall_directions"]], dtype=np.float64).reshape(-1, 3)
    recovered = recovered_directions(direction_errors_deg(pred, truth.wall_normals, truth.gravity))  # None: missed
    out = {"directions": sum(e is not None for e in recovered), "true": len(recovered),
           "errors": [None if e is None else round(e, 2) for e in recovered]}
    if any(w.group is not None for w in truth.walls):
        units = facade_directions(truth, match_walls(structure, truth), None)
        summary = facade_summary(units)
        out["facades"], out["facade_units"] = summary["recovered"], summary["true"]
        out["errors"] = [None if u["error_deg"] is None else round(u["error_deg"], 2) for u in units]
    return out


def _count(s: dict) -> str:
    return f"{s['facades']} / {s['facade_units']} facades" if "facades" in s else f"{s['directions']} / {s['true']}"


def main(argv: Optional[List[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", nargs=3, action="append", required=True, metavar=("NAME", "STRUCTURE_JSON", "SCENE"))
    ap.add_argument("--variant", default="default", help="`default` or FitConfig fields, e.g. square_deg=0")
    ap.add_argument("--out", type=Path, help="also write the table here")
    args = ap.parse_args(argv)
    settings = parse_variant(args.variant)
    for _, path, scene in args.export:
        if not Path(path).is_file():
            raise SystemExit(f"wall_directions_from_segments: error: {path}: no such file")
        if not (Path(scene) / "gt" / "planes.json").is_file():
            raise SystemExit(f"wall_directions_from_segments: error: {Path(scene) / 'gt' / 'planes.json'}: no such "
                             "file (the scene's ground truth)")
    lines = [f"variant: {args.variant}", "",
             "| export | stored | recomputed | errors stored (deg) | errors recomputed (deg) | squared (fitted -> set, m^2) |",
             "|---|---|---|---|---|---|"]
    for name, path, scene in args.export:
        structure = json.loads(Path(path).read_text())
        new = recomputed(structure, settings)
        before, after = score(structure, Path(scene)), score(new, Path(scene))
        squared = [f"{d['fitted_azimuth_deg']:.2f} -> {d['azimuth_deg']:.2f} ({d['support_area_m2']:.1f})"
                   for d in new["wall_directions"] if d.get("squared")]
        lines.append(f"| {name} | {_count(before)} | {_count(after)} | {before['errors']} | {after['errors']} | "
                     f"{'; '.join(squared) or '-'} |")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
