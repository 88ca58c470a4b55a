"""`ns-export atlasgs-mesh`: TSDF mesh of a trained atlasgs or splatfacto run, in the input's metric frame."""

from __future__ import annotations

import json
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Tuple

import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from scipy.spatial import cKDTree

from atlasgs_ns.data.contract import CLASS_NAMES
from atlasgs_ns.export.compact import DecimationError, available_decimator, decimate, planar_snapped
from atlasgs_ns.export.run_config import RunConfigError, read_run_config
from atlasgs_ns.export.scene_defaults import (CELLS_ACROSS, CROP_MARGIN_FRACTION, DEPTH_MARGIN, DEPTH_PERCENTILE,
                                              MIN_BOX_MARGIN, MIN_VOXEL_M, default_crop_margin, default_depth_trunc,
                                              default_voxel_size, exclude_outside_box, exclude_unsupported,
                                              input_scene_box, support_radius)
from atlasgs_ns.file_modes import replace_atomically
from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.fuse import fuse_tsdf
from atlasgs_ns.fusion.mesh_io import write_mesh
from atlasgs_ns.fusion.tsdf_torch import robust_depth_box
from atlasgs_ns.structure_export.planes import FitConfig
from atlasgs_ns.structure_export.structure import StructureError, read_structure


COMPACT_MESH = "mesh_compact.ply"


def learned_plane_status(pipeline) -> dict:
    """model/structure.py's planes_status of an atlasgs run (warned about loudly when a plane is missing); {} for a
    model without plane indicators (splatfacto)."""
    structure = getattr(pipeline.model, "structure", None)
    if structure is None or not hasattr(structure, "status"):
        return {}
    from atlasgs_ns.model.structure import warn_missing_planes

    status = structure.status()
    warn_missing_planes(status)
    return status


class ExportSettingsError(ValueError):
    """A bad export option, or rendered views that leave nothing to fuse."""


@dataclass
class ExportAtlasGSMesh:
    """Render depth and colour for the training views and fuse them into a triangle mesh (TSDF).

    The mesh is written in the frame and units of the scene's COLMAP model (sparse/0), not in
    nerfstudio's normalised frame. Works for atlasgs and splatfacto runs.
    """

    load_config: Path
    """Path to the run's config.yml."""
    output_dir: Path
    """Folder for mesh.ply and export.json (created; existing files are never overwritten unless --overwrite)."""
    voxel_size: Optional[float] = None
    """TSDF voxel size in scene units (metres). Default: follows the scene, the finer of (largest side of the
    rendered scene box / 1024) and (half a pixel's footprint at the median rendered depth), at least 1 cm
    (a room: 1 cm; a city block: a few cm). The value used is printed and written to export.json."""
    sdf_trunc: Optional[float] = None
    """Truncation distance in scene units; default 5 voxels."""
    depth_trunc: Optional[float] = None
    """Depth beyond this distance (scene units) is ignored. Default: 1.1 x the 99.9th percentile of the
    rendered depth of the training views (after --exclude-background); printed and written to export.json."""
    exclude_background: bool = True
    """Do not fuse pixels whose rendered point lies outside the box of the SfM points, aligned depth-prior points
    and cameras, grown by max(0.5, 5 % of its largest side) per side: the sky has neither, so what the model
    paints it with (and far floaters) stays out of the TSDF. Needs the atlasgs-data parser's SfM points (else skipped)."""
    exclude_sky: Optional[bool] = None
    """Do not fuse pixels whose rendered point is farther than one support cell (largest side of the SfM box / 64)
    from every SfM point and depth-prior point aligned to them: the surfels that paint the sky float inside the
    box, where neither input puts a surface. Default: on for urban scenes (scene.json "kind"), off indoors."""
    sky_radius: Optional[float] = None
    """Distance (scene units) from the SfM and depth-prior points beyond which --exclude-sky drops a pixel.
    Default: one support cell (largest side of the SfM box / 64)."""
    depth_output: Literal["auto", "depth", "depth_median"] = "auto"
    """Which rendered depth to fuse: 'auto' takes the median depth where the model renders one (atlasgs;
    less pulled towards faint surfels in front than the blended depth) and 'depth' otherwise (splatfacto)."""
    min_accumulation: float = 0.5
    """Pixels with less accumulated opacity are not fused."""
    crop_box: Optional[Tuple[float, float, float, float, float, float]] = None
    """xmin ymin zmin xmax ymax zmax in scene units; faces outside are removed. Default: the scene box below."""
    scene_box_margin: Optional[float] = None
    """Without --crop-box, fuse only inside the box of the rendered depth points (0.5-99.5th percentile per
    axis) grown by this many scene units per side: a few floaters far outside the scene would otherwise add
    blocks and stray faces far from it. Default: 10 % of that box's largest side, at least 0.5 (a room about
    0.6, a city block about 3). Negative: no automatic box."""
    min_cluster_triangles: int = 0
    """Remove connected components with fewer triangles (0 keeps everything)."""
    backend: Literal["auto", "open3d", "torch"] = "auto"
    """'open3d' (CPU), 'torch' (CPU or GPU, no open3d needed), or 'auto' (torch on CUDA, else open3d)."""
    max_blocks: Optional[int] = None
    """Torch backend: the most 8^3 voxel blocks its sparse TSDF may allocate around the rendered surface
    (default: what fits in half the free GPU and host memory, about 10 KB per block on the GPU and 18 KB on
    the host with colour)."""
    downscale: int = 1
    """Render the views at 1/downscale resolution."""
    semantic_mesh: bool = True
    """atlasgs runs: fuse the rendered class probabilities in the TSDF alongside colour (PLY vertex properties
    `label` and `prob_<class>`, plus mesh_semantic.ply coloured by class) and write structure.json and
    floorplan.svg/png. Runs without semantics (splatfacto) export a plain mesh either way."""
    snap_to_planes: bool = False
    """Project the vertices within --snap-tolerance of a fitted wall, floor or ceiling plane onto it
    (needs the semantic mesh; the report is in structure.json, 'snapping')."""
    snap_tolerance: float = 0.02
    """Largest distance (scene units) a vertex is moved by --snap-to-planes (and by --compact-planes)."""
    wall_fit_distance: Optional[float] = None
    """RANSAC inlier distance (scene units) of the wall, floor and ceiling plane fits of structure.json
    (default: 3 voxels, 3 cm indoors; the fits' cells, gaps and smallest wall area follow the voxel alike)."""
    target_faces: Optional[int] = None
    """Also write mesh_compact.ply beside mesh.ply: the mesh reduced to about this many faces by quadric edge
    collapse (fast-simplification, else open3d), keeping colours, labels and class probabilities, for viewers
    and engines that do not take millions of faces (e.g. 500000). mesh.ply stays at full resolution."""
    compact_planes: bool = True
    """mesh_compact.ply of a semantic export: before the decimation, project the vertices within --snap-tolerance
    of a fitted wall, floor or ceiling plane (structure.json) onto it, so that those regions fold into few large
    triangles and the face budget goes to the rest of the scene."""
    overwrite: bool = False

    def main(self) -> None:
        from atlasgs_ns.data.contract import SceneDataError
        from atlasgs_ns.engine.user_errors import exit_on_user_error

        with exit_on_user_error("ns-export atlasgs-mesh", (RunConfigError, SceneDataError, FileExistsError,
                                                           StructureError, ExportSettingsError, DecimationError)):
            self.export()

    def export(self) -> None:
        from nerfstudio.utils.eval_utils import eval_setup
        from nerfstudio.utils.rich_utils import CONSOLE

        from atlasgs_ns.export.render_views import render_depth_frames
        from atlasgs_ns.structure_export import export_step

        check_positive(voxel_size=self.voxel_size, depth_trunc=self.depth_trunc, sdf_trunc=self.sdf_trunc,
                       sky_radius=self.sky_radius, wall_fit_distance=self.wall_fit_distance,
                       target_faces=self.target_faces)
        mesh_path, compact_path = self.output_dir / "mesh.ply", self.output_dir / COMPACT_MESH
        outputs = [mesh_path] + ([self.output_dir / f for f in export_step.STRUCTURE_FILES] if self.semantic_mesh else [])
        if self.target_faces is not None:
            decimator = available_decimator()  # before the long part: a missing library is one clear line
            outputs.append(compact_path)
        for path in outputs:
            if path.exists() and not self.overwrite:
                raise FileExistsError(f"{path}: exists; pass --overwrite to replace it")
        if self.snap_to_planes and not self.semantic_mesh:
            raise StructureError("--snap-to-planes needs the semantic mesh's fitted planes; drop --semantic-mesh False")
        read_run_config(self.load_config)  # a clear error naming the file, before nerfstudio's YAML traceback
        seconds: Dict[str, float] = {}  # wall seconds of each phase, for export.json
        clock = [time.perf_counter()]

        def lap(phase: str) -> float:
            now = time.perf_counter()
            seconds[phase] = round(now - clock[0], 2)
            clock[0] = now
            return seconds[phase]

        from atlasgs_ns.engine.splatfacto_offline import make_lpips_lazy

        make_lpips_lazy()  # splatfacto builds LPIPS (a download) on load; exporting never uses it
        _, pipeline, _, _ = eval_setup(self.load_config, test_mode="inference")
        lap("load")
        planes = export_step.learned_planes(pipeline) if self.semantic_mesh else None
        plane_status = learned_plane_status(pipeline)
        if self.semantic_mesh and planes is None:
            if self.snap_to_planes:
                raise StructureError(f"{self.load_config}: this run's model ({type(pipeline.model).__name__}) has no "
                                     "semantics or plane indicators, so --snap-to-planes cannot be used")
            CONSOLE.print(f"{type(pipeline.model).__name__} renders no semantics: writing a plain mesh "
                          "(no labels, structure.json or floor plan)")
        with_semantics = planes is not None
        columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                   TimeRemainingColumn())
        with Progress(*columns, console=CONSOLE) as bar:
            total = len(pipeline.datamanager.train_dataset)
            task = bar.add_task("Rendering depth", total=total)

            def tick(indices):
                for i in indices:
                    yield i
                    bar.advance(task)

            frames = list(render_depth_frames(pipeline, self.depth_output, self.min_accumulation,
                                              self.downscale, progress=tick, semantics=with_semantics))
        lap("render")
        background = sky = None
        kind = self._scene_kind(pipeline)
        if self.exclude_background or self.exclude_sky or (self.exclude_sky is None and kind == "urban"):
            frames, background, sky = self._exclude_background(
                pipeline, frames, outside_box=self.exclude_background,
                unsupported=self.exclude_sky if self.exclude_sky is not None else kind == "urban",
                radius=self.sky_radius)
        depth_box = memoised_depth_box(frames)
        settings = resolve_fusion_settings(frames, self.voxel_size, self.depth_trunc, depth_box)
        for name, (value, source) in settings.items():
            CONSOLE.print(f"{name}: {value:.4g} ({source})")
        depth_trunc, voxel_size = settings["depth_trunc"][0], settings["voxel_size"][0]
        crop = None if self.crop_box is None else (tuple(self.crop_box[:3]), tuple(self.crop_box[3:]))
        if crop is None and (self.scene_box_margin is None or self.scene_box_margin >= 0):
            box = depth_box(depth_trunc)
            if box is not None:
                side = float(np.max(box[1] - box[0]))
                margin, source = ((self.scene_box_margin, "--scene-box-margin") if self.scene_box_margin is not None
                                  else (default_crop_margin(side), f"{CROP_MARGIN_FRACTION:.0%} of the rendered depth "
                                        f"box's side {side:.3g}, at least {MIN_BOX_MARGIN}"))
                settings["scene_box_margin"] = (margin, source)
                crop = (tuple(float(v) - margin for v in box[0]), tuple(float(v) + margin for v in box[1]))
                CONSOLE.print(f"Scene box of the rendered depth (+{margin:.3g} per side, {source}): "
                              f"{[round(v, 3) for v in crop[0]]} .. {[round(v, 3) for v in crop[1]]}")
        CONSOLE.print(f"Fusing {len(frames)} views (voxel {voxel_size:.4g}, backend {self.backend})")
        lap("settings")
        mesh = fuse_tsdf(frames, voxel_size=voxel_size, sdf_trunc=self.sdf_trunc, depth_trunc=depth_trunc,
                         backend=self.backend, crop_box=crop, min_cluster_triangles=self.min_cluster_triangles,
                         progress=True, max_blocks=self.max_blocks)
        if mesh.is_empty():
            raise RuntimeError("TSDF fusion produced an empty mesh: check --depth-trunc, --voxel-size and the run")
        CONSOLE.print(f"Fused mesh: {mesh.num_faces} faces, {mesh.num_vertices} vertices ({lap('fuse'):.0f} s)")
        structure_files = []
        if with_semantics:
            CONSOLE.print("Fitting the floor, ceiling and wall planes to the mesh (structure.json, floor plan)")
            mesh, structure_files = export_step.structure_step(
                mesh, frames, planes, self.output_dir, self.overwrite,
                self.snap_tolerance if self.snap_to_planes else None, self._fit_config(voxel_size),
                {"config": str(self.load_config), "mesh": mesh_path.name, "plane_indicators": plane_status},
                CONSOLE.print)
            CONSOLE.print(f"Structure step: {lap('structure'):.0f} s")
        write_mesh(mesh_path, mesh, overwrite=self.overwrite, class_names=CLASS_NAMES if with_semantics else None)
        lap("write")
        compact = None
        if self.target_faces is not None:
            planar = self.compact_planes and any(Path(f).name == "structure.json" for f in structure_files)
            source = planar_snapped(mesh, read_structure(self.output_dir / "structure.json"), self.snap_tolerance) \
                if planar else mesh
            small = decimate(source, self.target_faces, decimator)
            write_mesh(compact_path, small, overwrite=self.overwrite, class_names=CLASS_NAMES if with_semantics else None)
            compact = {"mesh": str(compact_path), "faces": small.num_faces, "vertices": small.num_vertices,
                       "target_faces": self.target_faces, "decimator": decimator, "planes_flattened": planar}
            CONSOLE.print(f"Compact mesh: {small.num_faces} faces ({decimator}, {lap('compact'):.0f} s) -> {compact_path}")
        info = {"mesh": str(mesh_path), "vertices": mesh.num_vertices, "faces": mesh.num_faces,
                "semantic": with_semantics, "structure_files": structure_files, "snapped": bool(self.snap_to_planes),
                "views": len(frames), "voxel_size": voxel_size, "depth_trunc": depth_trunc,
                "settings_source": {k: v[1] for k, v in settings.items()}, "background_excluded": background,
                "sky_excluded": sky, "scene_kind": kind, "compact": compact, "plane_indicators": plane_status,
                "depth_output": self.depth_output,
                "crop_box": None if crop is None else [list(crop[0]), list(crop[1])],
                "scene_box_margin": settings.get("scene_box_margin", (None,))[0],
                "config": str(self.load_config), "frame": "original COLMAP (sparse/0) world frame",
                "seconds": dict(seconds, total=round(sum(seconds.values()), 2))}
        replace_atomically(self.output_dir / "export.json", json.dumps(info, indent=2).encode("utf-8"))
        CONSOLE.print(f"[bold green]Wrote {mesh_path} ({mesh.num_faces} faces)")
        CONSOLE.print("Seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in info["seconds"].items()))

    def _fit_config(self, voxel_size: float) -> FitConfig:
        fit = FitConfig().for_voxel(voxel_size)
        return fit if self.wall_fit_distance is None else dataclasses.replace(fit, distance=self.wall_fit_distance)

    @staticmethod
    def _scene_kind(pipeline) -> str:
        """The kind the model trained with (atlasgs); else scene.json's, through the atlasgs-data parser's
        metadata (splatfacto); else indoor."""
        from atlasgs_ns.data.scene_metadata import SCENE_METADATA_KEY

        kind = getattr(pipeline.model, "scene_kind", None)
        if kind is None:
            scene = pipeline.datamanager.train_dataparser_outputs.metadata.get(SCENE_METADATA_KEY)
            kind = getattr(scene, "scene_kind", None)
        return kind or "indoor"

    @staticmethod
    def _exclude_background(pipeline, frames: List[DepthFrame], outside_box: bool, unsupported: bool,
                            radius: Optional[float] = None) -> Tuple[List[DepthFrame], Optional[dict], Optional[dict]]:
        """Frames without the pixels outside the scene box of the SfM and depth-prior points (`outside_box`) and without those far from the
        inputs' surface (`unsupported`), and what each removed (None: not applied or no SfM points)."""
        from nerfstudio.utils.rich_utils import CONSOLE

        from atlasgs_ns.export.render_views import prior_points_original, sfm_points_original

        points = sfm_points_original(pipeline)
        if points is None:
            CONSOLE.print("No SfM points in the run's dataparser outputs: background and sky exclusion skipped")
            return frames, None, None
        priors = prior_points_original(pipeline)
        box = input_scene_box(points, priors, np.stack([f.camera_center() for f in frames]))
        background = sky = None
        if outside_box:
            frames, background = _exclude_all(frames, lambda f: exclude_outside_box(f, box))
            CONSOLE.print(f"Background: {background['pixels']} rendered pixels ({background['percent']:.1f} %) lie "
                          f"outside the scene box of the SfM and depth-prior points {[round(v, 2) for v in box.lo]} .. "
                          f"{[round(v, 2) for v in box.hi]}; not fused")
            background["box"] = [box.lo.tolist(), box.hi.tolist()]
        if unsupported:
            support = points if priors is None else np.concatenate([points, priors[box.contains(priors)]])
            radius = support_radius(box) if radius is None else float(radius)
            tree = cKDTree(support)
            frames, sky = _exclude_all(frames, lambda f: exclude_unsupported(f, tree, radius))
            CONSOLE.print(f"Sky: {sky['pixels']} rendered pixels ({sky['percent']:.1f} %) lie farther than "
                          f"{radius:.3g} from all {len(support)} SfM and depth-prior points; not fused")
            sky.update({"radius": radius, "support_points": int(len(support)), "depth_priors": priors is not None})
        return frames, background, sky


def _exclude_all(frames: List[DepthFrame], exclude) -> Tuple[List[DepthFrame], dict]:
    """`exclude` (frame -> (frame, removed pixels)) over all frames; the share is of the valid pixels before."""
    valid = sum(int((f.clean_depth(np.inf) > 0).sum()) for f in frames)
    kept, removed = [], 0
    for frame in frames:
        frame, count = exclude(frame)
        kept.append(frame)
        removed += count
    return kept, {"pixels": removed, "percent": round(100.0 * removed / max(valid, 1), 2)}


def check_positive(**options: Optional[float]) -> None:
    """ExportSettingsError naming the first option that is set and not a positive number."""
    for name, value in options.items():
        if value is not None and not value > 0:
            raise ExportSettingsError(f"--{name.replace('_', '-')} must be positive, got {value}")


def memoised_depth_box(frames: List[DepthFrame]) -> Callable[[float], Optional[Tuple[np.ndarray, np.ndarray]]]:
    """depth_trunc -> robust_depth_box(frames, depth_trunc, 0.0), computed once per value: the voxel default and
    the crop box both need the box of the same frames."""
    boxes: Dict[float, Optional[Tuple[np.ndarray, np.ndarray]]] = {}

    def box(depth_trunc: float):
        if depth_trunc not in boxes:
            boxes[depth_trunc] = robust_depth_box(frames, depth_trunc, 0.0)
        return boxes[depth_trunc]

    return box


def resolve_fusion_settings(frames: List[DepthFrame], voxel_size: Optional[float], depth_trunc: Optional[float],
                            depth_box: Optional[Callable] = None) -> Dict[str, Tuple[float, str]]:
    """{"depth_trunc": (value, source), "voxel_size": (value, source)}: explicit values win, else the
    scene-following defaults of atlasgs_ns.export.scene_defaults. Raises ExportSettingsError for non-positive
    values or frames without valid depth. depth_box: depth_trunc -> the rendered depth's box (default
    robust_depth_box of the frames, without margin)."""
    check_positive(voxel_size=voxel_size, depth_trunc=depth_trunc)
    if not any((f.clean_depth(np.inf) > 0).any() for f in frames):
        raise ExportSettingsError("no rendered pixel has a valid depth (accumulation below --min-accumulation "
                                  "everywhere, or all background): nothing to fuse; is the run trained?")
    if depth_trunc is not None:
        trunc = (float(depth_trunc), "--depth-trunc")
    else:
        trunc = (default_depth_trunc(frames), f"{DEPTH_MARGIN} x the {DEPTH_PERCENTILE}th percentile of the rendered depth")
    if voxel_size is not None:
        voxel = (float(voxel_size), "--voxel-size")
    else:
        extent = (depth_box or memoised_depth_box(frames))(trunc[0])
        if extent is None:
            raise ExportSettingsError(f"no rendered depth is within --depth-trunc {trunc[0]}: nothing to fuse")
        side = float(np.max(extent[1] - extent[0]))
        voxel = (default_voxel_size(side), f"scene side {side:.3g} / {CELLS_ACROSS}, at least {MIN_VOXEL_M}")
    return {"depth_trunc": trunc, "voxel_size": voxel}
