"""How much do the exported wall directions depend on the RANSAC seed, and does a fit setting help beyond that?
Refits structure.json from finished exports (their mesh_semantic.ply, gravity and plane heights) for each seed
and each fit variant, scores every refit with atlasgs-eval-structure, and prints one row per export, variant and
seed plus the mean per variant.

    python benchmarks/wall_fit_seeds.py --export EXPORT_DIR SCENE [--export ...] --seeds 0 1 2 3 \
        --variant default --variant consume_band=1 --out OUT_DIR

A variant is `default` or comma-separated FitConfig fields (`consume_band=3,refine_band=2`), applied after the
export's voxel scaling (FitConfig.for_voxel). Camera centres (which side of a wall is inside) are those of the
scene's COLMAP model (sparse/0). Counted: the true wall directions recovered within 2 deg (one-to-one) and, on scenes
whose ground truth names buildings, the per-building facade directions within 2 deg.

Export with `--snap-to-planes False` to compare fits: a snapped mesh_semantic.ply has its walls moved onto the
planes of the fit that exported it, thinner than the mesh an export fits, and favours fits that find the same
planes (urban-small, 2026-12-18: a fit refitted a snapped PLY to 12.25 of 14 facades over four seeds, and its own
export of the same training got 9). Such exports are flagged in the output.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import fields, replace
from pathlib import Path
from typing import Dict, List

import numpy as np


def parse_variant(text: str) -> Dict[str, object]:
    """`default` or `name=value,...` of FitConfig fields (ints, floats, or strings such as ransac_backend=numpy)."""
    from atlasgs_ns.structure_export.planes import FitConfig

    if text == "default":
        return {}
    known = {f.name: f.type for f in fields(FitConfig)}
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name not in known or not value:
            raise SystemExit(f"--variant {text}: {name!r} is not a FitConfig field=value")
        kind = known[name]
        out[name] = int(value) if kind in (int, "int") else float(value) if kind in (float, "float") else value
    return out


def refit(export_dir: Path, scene: Path, out_dir: Path, seed: int, settings: Dict[str, float]) -> dict:
    """structure.json of `export_dir`'s semantic mesh refitted with `settings` and `seed` into `out_dir`, scored."""
    from atlasgs_ns.atlanta.frames import PlaneEstimate
    from atlasgs_ns.data.contract import CLASS_NAMES
    from atlasgs_ns.eval.eval_mesh import find_sparse_dir, load_colmap_cameras
    from atlasgs_ns.eval.eval_structure import evaluate_structure
    from atlasgs_ns.fusion import read_mesh
    from atlasgs_ns.structure_export.planes import FitConfig
    from atlasgs_ns.structure_export.structure import build_structure

    old = json.loads((export_dir / "structure.json").read_text())
    voxel = float(json.loads((export_dir / "export.json").read_text())["voxel_size"])
    fit = replace(FitConfig().for_voxel(voxel), seed=seed, **settings)
    planes = PlaneEstimate(np.asarray(old["gravity"], dtype=np.float64),
                           None if old["floor"] is None else old["floor"]["offset"],
                           None if old["ceiling"] is None else old["ceiling"]["offset"], source="learned plane indicators")
    centres = np.stack([-c.viewmat[:3, :3].T @ c.viewmat[:3, 3] for c in load_colmap_cameras(find_sparse_dir(scene))])
    structure = build_structure(read_mesh(export_dir / "mesh_semantic.ply"), planes, centres, CLASS_NAMES, fit)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "structure.json").write_text(json.dumps(structure))
    if not (out_dir / "mesh.ply").exists():
        os.symlink((export_dir / "mesh_semantic.ply").resolve(), out_dir / "mesh.ply")
    metrics = evaluate_structure(out_dir, scene)
    (out_dir / "eval_structure.json").write_text(json.dumps(metrics, default=float))
    return metrics


def counts(metrics: dict) -> dict:
    walls = metrics["wall_direction_error_deg"]
    row = {"directions": f"{walls['recovered']} / {walls['true']}", "recovered": walls["recovered"],
           "segments": metrics["wall_segment_error"]["exported"]}
    facades = metrics.get("facade_direction_summary")
    if facades:
        row["facades"] = f"{facades['recovered']} / {facades['true']}"
        row["facades_recovered"] = facades["recovered"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", nargs=2, action="append", required=True, metavar=("EXPORT_DIR", "SCENE"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--variant", action="append", default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    variants = args.variant or ["default"]
    settings = {v: parse_variant(v) for v in variants}
    rows: List[dict] = []
    for export_dir, _ in args.export:
        if "snapping" in json.loads((Path(export_dir) / "structure.json").read_text()):
            print(f"note: {export_dir} was exported with --snap-to-planes: its refits favour the planes it was "
                  "snapped to (see this script's docstring)")
    for export_dir, scene in args.export:
        for variant in variants:
            for seed in args.seeds:
                name = f"{Path(export_dir).name}__{variant.replace(',', '_').replace('=', '')}__s{seed}"
                row = {"export": export_dir, "variant": variant, "seed": seed,
                       **counts(refit(Path(export_dir), Path(scene), args.out / name, seed, settings[variant]))}
                rows.append(row)
                print(f"| {export_dir} | {variant} | {seed} | {row['directions']} | {row.get('facades', '-')} | "
                      f"{row['segments']} |", flush=True)
    print("\n| export | variant | seeds | mean directions recovered | mean facades recovered |\n|---|---|---|---|---|")
    for export_dir, _ in args.export:
        for variant in variants:
            mine = [r for r in rows if r["export"] == export_dir and r["variant"] == variant]
            facades = [r["facades_recovered"] for r in mine if "facades_recovered" in r]
            print(f"| {export_dir} | {variant} | {len(mine)} | {np.mean([r['recovered'] for r in mine]):.2f} | "
                  + (f"{np.mean(facades):.2f} |" if facades else "- |"))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "wall_fit_seeds.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
