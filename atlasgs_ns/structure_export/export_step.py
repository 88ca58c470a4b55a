"""The structured part of `ns-export atlasgs-mesh` for atlasgs runs: semantic mesh files, structure.json,
the floor plan and optional snapping, from the fused semantic mesh and the run's learned plane indicators."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from atlasgs_ns.atlanta.frames import PlaneEstimate
from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.mesh_io import write_mesh
from atlasgs_ns.model.visualise import CLASS_COLORS
from atlasgs_ns.structure_export.atomic import write_json
from atlasgs_ns.structure_export.floorplan import write_floorplan
from atlasgs_ns.structure_export.planes import FitConfig
from atlasgs_ns.structure_export.snapping import planes_from_structure, snap_to_planes
from atlasgs_ns.data.contract import CLASS_NAMES
from atlasgs_ns.structure_export.structure import StructureError, build_structure

STRUCTURE_FILES = ("mesh_semantic.ply", "structure.json", "floorplan.svg", "floorplan.png")


def learned_planes(pipeline) -> Optional[PlaneEstimate]:
    """The model's plane indicators (the learned gravity, floor and ceiling offsets) in the sparse/0 frame,
    or None for a model without them (splatfacto)."""
    terms = getattr(pipeline.model, "structure", None)
    planes = getattr(terms, "planes", None)
    if planes is None or not hasattr(planes, "to_original"):
        return None
    meta = pipeline.datamanager.train_dataparser_outputs
    estimate = planes.to_original(meta.dataparser_transform, float(meta.dataparser_scale))
    estimate.source = "learned plane indicators"
    return estimate


def class_coloured(mesh: TriangleMesh) -> TriangleMesh:
    """The mesh with vertex colours by most probable class."""
    palette = np.asarray(CLASS_COLORS, dtype=np.float64)
    return TriangleMesh(mesh.vertices, mesh.faces, palette[mesh.vertex_labels], mesh.vertex_probs)


@dataclass
class StructureResult:
    mesh: TriangleMesh
    structure: dict
    written: List[Path]


def write_structure_outputs(mesh: TriangleMesh, frames: Sequence[DepthFrame], planes: PlaneEstimate,
                            output_dir: Path, class_names: Sequence[str], overwrite: bool = False,
                            snap_tolerance: Optional[float] = None, fit: FitConfig = FitConfig(),
                            source: Optional[dict] = None) -> StructureResult:
    """Builds structure.json from the semantic mesh, snaps the mesh when `snap_tolerance` is given, and
    writes mesh_semantic.ply, structure.json and floorplan.svg/png. Returns the (snapped) mesh for mesh.ply."""
    centres = np.stack([f.camera_center() for f in frames]) if frames else np.zeros((0, 3))
    structure = build_structure(mesh, planes, centres, class_names, fit, source)
    if snap_tolerance is not None:
        mesh, report = snap_to_planes(mesh, planes_from_structure(structure), snap_tolerance)
        structure["snapping"] = report
    written = [write_mesh(output_dir / "mesh_semantic.ply", class_coloured(mesh), overwrite, class_names),
               write_json(output_dir / "structure.json", structure, overwrite)]
    written += list(write_floorplan(structure, output_dir, overwrite, title=Path(output_dir).name))
    return StructureResult(mesh, structure, written)


def structure_step(mesh: TriangleMesh, frames: Sequence[DepthFrame], planes: PlaneEstimate, output_dir: Path,
                   overwrite: bool, snap_tolerance: Optional[float], fit: FitConfig, source: dict,
                   say: Callable[[str], None] = print) -> Tuple[TriangleMesh, List[str]]:
    """`write_structure_outputs` for the exporter: (mesh for mesh.ply, files written). Without a usable
    structure (say no valid gravity) only snapping is an error; otherwise the export goes on without it."""
    try:
        result = write_structure_outputs(mesh, frames, planes, output_dir, CLASS_NAMES, overwrite, snap_tolerance,
                                         fit, source)
    except StructureError as err:
        if snap_tolerance is not None:
            raise
        say(f"No structure.json or floor plan: {err}")
        return mesh, []
    structure = result.structure
    if "snapping" in structure:
        snap = structure["snapping"]
        say(f"Snapped {snap['moved']} of {snap['vertices']} vertices onto {snap['planes']} planes "
            f"(mean {snap['mean_shift_m'] * 100:.2f} cm, max {snap['max_shift_m'] * 100:.2f} cm)")
    say(f"{len(structure['wall_segments'])} wall segments, {len(structure['wall_directions'])} wall directions "
        "-> structure.json, floorplan.svg/png, mesh_semantic.ply")
    return result.mesh, [str(p) for p in result.written]
