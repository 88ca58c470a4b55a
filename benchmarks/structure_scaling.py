"""Seconds and peak memory of the export's structure step against the mesh's face count.

Meshes: `atlasgs_ns.synth.dense_room` (a rotated L-shaped room, surface noise of 0.3 grid steps, 10 % wrong
labels) at each face count. Each size runs in a fresh subprocess, so its peak memory is its own. "fit" is
`build_structure` (sampling, pooling, the plane fits, the floor outline); "step" is the exporter's structure step,
`write_structure_outputs` (the same fit again, plus mesh_semantic.ply, structure.json and the floor plan). Peak
memory is the process's peak RSS above its RSS once the mesh was built. Times are wall seconds and, in brackets,
the process's CPU seconds (what a shared machine's load does not inflate). `--sample-faces` sets
FitConfig.sample_faces (a value above every face count fits the whole mesh); `--export DIR` times an exported
mesh.ply instead, with the planes its structure.json was built with; `--code DIR` runs the structure step of
another checkout (e.g. a worktree of an older commit) on the same meshes (the room generator is always this
checkout's).

    python benchmarks/structure_scaling.py --faces 1e6 4e6 12e6 --json benchmarks/results/2026-12-25_export/after.json
    git worktree add /tmp/before COMMIT && python benchmarks/structure_scaling.py --code /tmp/before --json .../before.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CODE = Path(os.environ.get("STRUCTURE_SCALING_CODE", REPO))
if str(CODE) not in sys.path:
    sys.path.insert(0, str(CODE))


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux


def _current_rss_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def measure(faces: int, sample_faces: int, write: bool, export: Optional[Path] = None) -> dict:
    """One size, in this process: the room (or the mesh of `export`, an export folder), then the timed structure
    fit (and the step's files when `write`)."""
    from dataclasses import replace

    from atlasgs_ns.atlanta.frames import PlaneEstimate
    from atlasgs_ns.atlanta.ransac import open3d_available
    from atlasgs_ns.data.contract import CLASS_NAMES
    from atlasgs_ns.structure_export.export_step import write_structure_outputs
    from atlasgs_ns.structure_export.planes import FitConfig
    from atlasgs_ns.structure_export.structure import build_structure
    import importlib.util

    if export is not None:  # an exported mesh and the planes its structure.json was built with
        from atlasgs_ns.fusion.mesh_io import read_mesh

        mesh = read_mesh(export / "mesh.ply")
        saved = json.loads((export / "structure.json").read_text())
        planes = PlaneEstimate(np.asarray(saved["gravity"]), saved["floor"]["offset"], saved["ceiling"]["offset"],
                               source="export")
        centres = np.zeros((0, 3))
    else:
        spec = importlib.util.spec_from_file_location("dense_room", REPO / "atlasgs_ns" / "synth" / "dense_room.py")
        generator = importlib.util.module_from_spec(spec)
        sys.modules["dense_room"] = generator  # its dataclass looks its module up
        spec.loader.exec_module(generator)
        room = generator.dense_room(faces)
        mesh, centres = room.mesh, room.centre[None]
        planes = PlaneEstimate(room.up, 0.0, generator.HEIGHT, source="dense room")
    open3d_available()  # the import is the exporter's, not the step's
    config = replace(FitConfig(), sample_faces=sample_faces) if sample_faces else FitConfig()
    base = _current_rss_gb()
    started, cpu = time.perf_counter(), time.process_time()
    structure = build_structure(mesh, planes, centres, CLASS_NAMES, config)
    fit_s, fit_cpu = time.perf_counter() - started, time.process_time() - cpu
    out = {"faces": mesh.num_faces, "sample_faces": getattr(config, "sample_faces", None), "fit_s": fit_s, "fit_cpu_s": fit_cpu,
           "wall_azimuths_deg": [round(d["azimuth_deg"], 2) for d in structure["wall_directions"]],
           "wall_segments": len(structure["wall_segments"]),
           "floor_offset": structure["mesh_planes"]["floor"]["offset"],
           "ceiling_offset": structure["mesh_planes"]["ceiling"]["offset"],
           "walls": [{k: seg[k] for k in ("azimuth_deg", "offset", "length_m", "inlier_area_m2")}
                     for seg in structure["wall_segments"]]}
    if write:
        with tempfile.TemporaryDirectory() as tmp:
            started, cpu = time.perf_counter(), time.process_time()
            write_structure_outputs(mesh, [], planes, Path(tmp), CLASS_NAMES, fit=config)
            out.update(step_s=time.perf_counter() - started, step_cpu_s=time.process_time() - cpu)
    out["peak_above_mesh_gb"] = _rss_gb() - base
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--faces", type=float, nargs="+", default=[1e6, 4e6, 12e6])
    parser.add_argument("--sample-faces", type=float, default=None, help="FitConfig.sample_faces (default: its own)")
    parser.add_argument("--no-write", action="store_true", help="time the fit only, not the step's files")
    parser.add_argument("--export", type=Path, default=None,
                        help="an export folder: its mesh.ply (and the planes of its structure.json) instead of the room")
    parser.add_argument("--code", type=Path, default=REPO, help="checkout whose atlasgs_ns runs the step")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    sample = int(args.sample_faces) if args.sample_faces is not None else 0  # 0: FitConfig's own
    if args.one is not None:
        print(json.dumps(measure(int(args.one), sample, not args.no_write, args.export)))
        return 0
    rows = []
    for faces in [0] if args.export else args.faces:
        cmd = [sys.executable, __file__, "--one", str(faces), "--sample-faces", str(sample)] + \
              (["--no-write"] if args.no_write else []) + (["--export", str(args.export)] if args.export else [])
        env = dict(os.environ, STRUCTURE_SCALING_CODE=str(args.code.resolve()),
                   PYTHONPATH=os.pathsep.join([str(args.code.resolve()), os.environ.get("PYTHONPATH", "")]))
        done = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if done.returncode != 0:
            print(done.stderr[-2000:], file=sys.stderr)
            return done.returncode
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        rows[-1]["load_avg_1min"] = os.getloadavg()[0]
        print(json.dumps(rows[-1]), file=sys.stderr)
    print("| faces | fit s (CPU s) | step s (CPU s) | peak GB above the mesh | wall directions (deg) | load |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        step = f"{r['step_s']:.1f} ({r['step_cpu_s']:.1f})" if "step_s" in r else "-"
        print(f"| {r['faces'] / 1e6:.1f} M | {r['fit_s']:.1f} ({r['fit_cpu_s']:.1f}) | {step} | "
              f"{r['peak_above_mesh_gb']:.2f} | {', '.join(f'{a:.1f}' for a in r['wall_azimuths_deg'])} | "
              f"{r['load_avg_1min']:.1f} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        head = subprocess.run(["git", "-C", str(args.code), "rev-parse", "HEAD"], capture_output=True, text=True)
        meta = {"command": " ".join(sys.argv), "code_commit": head.stdout.strip(), "code_dirty": subprocess.run(
                    ["git", "-C", str(args.code), "status", "--porcelain", "atlasgs_ns"], capture_output=True,
                    text=True).stdout.strip() != "", "threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count()}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
