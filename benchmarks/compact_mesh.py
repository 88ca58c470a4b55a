"""Size, time and F1 / CD cost of compact meshes of an export, against its full-resolution mesh.ply.

For an export folder (mesh.ply and structure.json of `ns-export atlasgs-mesh`) and its scene (gt/mesh.ply),
each face budget is decimated two ways: `quadric` (what --target-faces writes) and `planar` (the vertices within
the snap tolerance of the fitted wall, floor and ceiling planes projected onto them first, as --compact-planes
does, so those regions fold into few large triangles). Every mesh is scored with atlasgs-eval-mesh's metrics
(scene-kind defaults: 5 cm and 200k samples indoors).

    python benchmarks/compact_mesh.py --export EXPORT_DIR --scene SCENE --faces 500000 100000 20000 \
        --json benchmarks/results/2026-12-25_export/compact_demo.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def score(mesh_path: Path, scene: Path) -> dict:
    from atlasgs_ns.eval.eval_mesh import EvalMeshArgs, run_eval_mesh

    m = run_eval_mesh(EvalMeshArgs(pred=mesh_path, scene=scene))
    return {k: m[k] for k in ("F1", "Prec", "Recall", "CD", "Acc", "Comp", "threshold_m")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--export", type=Path, required=True)
    parser.add_argument("--scene", type=Path, required=True)
    parser.add_argument("--faces", type=int, nargs="+", default=[500_000, 100_000])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    from atlasgs_ns.data.contract import CLASS_NAMES
    from atlasgs_ns.export.compact import available_decimator, decimate, planar_snapped
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh
    from atlasgs_ns.fusion.mesh_io import read_mesh, write_mesh
    from atlasgs_ns.structure_export.structure import read_structure

    full_path = args.export / "mesh.ply"
    full = read_mesh(full_path)
    structure = read_structure(args.export / "structure.json")
    rows = [{"mesh": "full", "faces": full.num_faces, "mb": full_path.stat().st_size / 1e6, "seconds": 0.0,
             **score(full_path, args.scene)}]
    print(json.dumps(rows[-1]), file=sys.stderr)
    tolerance = ExportAtlasGSMesh.snap_tolerance
    with tempfile.TemporaryDirectory() as tmp:
        for budget in args.faces:
            for how in ("quadric", "planar"):
                started = time.perf_counter()
                source = planar_snapped(full, structure, tolerance) if how == "planar" else full
                small = decimate(source, budget)
                seconds = time.perf_counter() - started
                path = write_mesh(Path(tmp) / f"{how}_{budget}.ply", small, class_names=CLASS_NAMES)
                rows.append({"mesh": how, "target_faces": budget, "faces": small.num_faces,
                             "mb": path.stat().st_size / 1e6, "seconds": seconds, **score(path, args.scene)})
                print(json.dumps(rows[-1]), file=sys.stderr)
    f1 = rows[0]["F1"]
    print(f"| mesh | faces | MB | s | F1 (%) | F1 change (points) | CD (cm) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        name = r["mesh"] if r["mesh"] == "full" else f"{r['mesh']} {r['target_faces'] // 1000}k"
        print(f"| {name} | {r['faces']} | {r['mb']:.1f} | {r['seconds']:.1f} | {r['F1']:.2f} | {r['F1'] - f1:+.2f} | "
              f"{r['CD']:.2f} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": " ".join(sys.argv), "decimator": available_decimator(),
                "threads": os.environ.get("OMP_NUM_THREADS"), "export": str(args.export), "scene": str(args.scene)}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
