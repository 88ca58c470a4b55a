"""`ns-export atlasgs-mesh`: TSDF mesh of a trained atlasgs or splatfacto run, in the input's metric frame."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple

from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from atlasgs_ns.export.run_config import RunConfigError, read_run_config
from atlasgs_ns.fusion.fuse import fuse_tsdf
from atlasgs_ns.fusion.mesh_io import write_mesh
from atlasgs_ns.fusion.tsdf_torch import robust_depth_box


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
    voxel_size: float = 0.01
    """TSDF voxel size in scene units (metres)."""
    sdf_trunc: Optional[float] = None
    """Truncation distance in scene units; default 5 voxels."""
    depth_trunc: float = 8.0
    """Depth beyond this distance (scene units) is ignored."""
    depth_output: Literal["auto", "depth", "depth_median"] = "auto"
    """Which rendered depth to fuse: 'auto' takes the median depth where the model renders one (atlasgs;
    less pulled towards faint surfels in front than the blended depth) and 'depth' otherwise (splatfacto)."""
    min_accumulation: float = 0.5
    """Pixels with less accumulated opacity are not fused."""
    crop_box: Optional[Tuple[float, float, float, float, float, float]] = None
    """xmin ymin zmin xmax ymax zmax in scene units; faces outside are removed. Default: the scene box below."""
    scene_box_margin: float = 0.5
    """Without --crop-box, fuse only inside the box of the rendered depth points (0.5-99.5th percentile per
    axis) grown by this many scene units per side: a few floaters far outside the scene would otherwise add
    blocks and stray faces far from it. Negative: no automatic box."""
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
    overwrite: bool = False

    def main(self) -> None:
        from atlasgs_ns.data.contract import SceneDataError
        from atlasgs_ns.user_errors import exit_on_user_error

        with exit_on_user_error("ns-export atlasgs-mesh", (RunConfigError, SceneDataError, FileExistsError)):
            self.export()

    def export(self) -> None:
        from nerfstudio.utils.eval_utils import eval_setup
        from nerfstudio.utils.rich_utils import CONSOLE

        from atlasgs_ns.export.render_views import render_depth_frames

        mesh_path = self.output_dir / "mesh.ply"
        if mesh_path.exists() and not self.overwrite:
            raise FileExistsError(f"{mesh_path}: exists; pass --overwrite to replace it")
        read_run_config(self.load_config)  # a clear error naming the file, before nerfstudio's YAML traceback
        from atlasgs_ns.bench.offline import make_lpips_lazy

        make_lpips_lazy()  # splatfacto builds LPIPS (a download) on load; exporting never uses it
        _, pipeline, _, _ = eval_setup(self.load_config, test_mode="inference")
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
                                              self.downscale, progress=tick))
        crop = None if self.crop_box is None else (tuple(self.crop_box[:3]), tuple(self.crop_box[3:]))
        if crop is None and self.scene_box_margin >= 0:
            box = robust_depth_box(frames, self.depth_trunc, self.scene_box_margin)
            if box is not None:
                crop = (tuple(float(v) for v in box[0]), tuple(float(v) for v in box[1]))
                CONSOLE.print(f"Scene box of the rendered depth (+{self.scene_box_margin} per side): "
                              f"{[round(v, 3) for v in crop[0]]} .. {[round(v, 3) for v in crop[1]]}")
        CONSOLE.print(f"Fusing {len(frames)} views (voxel {self.voxel_size}, backend {self.backend})")
        mesh = fuse_tsdf(frames, voxel_size=self.voxel_size, sdf_trunc=self.sdf_trunc, depth_trunc=self.depth_trunc,
                         backend=self.backend, crop_box=crop, min_cluster_triangles=self.min_cluster_triangles,
                         progress=True, max_blocks=self.max_blocks)
        if mesh.is_empty():
            raise RuntimeError("TSDF fusion produced an empty mesh: check --depth-trunc, --voxel-size and the run")
        write_mesh(mesh_path, mesh, overwrite=self.overwrite)
        info = {"mesh": str(mesh_path), "vertices": mesh.num_vertices, "faces": mesh.num_faces,
                "views": len(frames), "voxel_size": self.voxel_size, "depth_output": self.depth_output,
                "crop_box": None if crop is None else [list(crop[0]), list(crop[1])],
                "config": str(self.load_config), "frame": "original COLMAP (sparse/0) world frame"}
        tmp = self.output_dir / ".export.json.tmp"
        tmp.write_text(json.dumps(info, indent=2))
        os.replace(tmp, self.output_dir / "export.json")
        CONSOLE.print(f"[bold green]Wrote {mesh_path} ({mesh.num_faces} faces)")
