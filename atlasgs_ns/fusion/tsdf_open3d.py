"""TSDF fusion with open3d's legacy `ScalableTSDFVolume` (tested with open3d 0.19.0).

open3d rounds projections to the nearest pixel (pixel centres at integer coordinates), while our
frames follow the COLMAP/nerfstudio convention (centres at +0.5), so cx and cy are shifted by -0.5.
open3d 0.20.0's legacy volume returns empty meshes from valid input (`TSDF_BROKEN_OPEN3D`): the package's
requirements exclude it, backend 'auto' passes it over, and an empty result from non-empty input raises
instead of passing silently. Class probabilities (frames with semantics) are fused at the extracted
vertices by the volume's own observation rule (`vertex_features.py`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.vertex_features import fuse_vertex_semantics


TSDF_BROKEN_OPEN3D = frozenset({"0.20.0"})
"""open3d releases whose ScalableTSDFVolume returns empty meshes (pyproject.toml excludes them too)."""


def open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except Exception:  # ImportError, or OSError for a missing libusb
        return False
    return True


def open3d_version() -> str:
    """Version of the installed open3d ('' when it is not installed), from its metadata (no import)."""
    from importlib import metadata

    try:
        return metadata.version("open3d")
    except metadata.PackageNotFoundError:
        return ""


def open3d_tsdf_works(version: str) -> bool:
    """False for the releases in TSDF_BROKEN_OPEN3D (local suffixes such as '+cpu' are ignored)."""
    return version.split("+")[0] not in TSDF_BROKEN_OPEN3D


def fuse_tsdf_open3d(
    frames: Sequence[DepthFrame],
    voxel_size: float,
    sdf_trunc: float,
    depth_trunc: float,
    progress: bool = True,
) -> TriangleMesh:
    import open3d as o3d

    integ = o3d.pipelines.integration
    with_color = all(f.rgb is not None for f in frames)
    volume = integ.ScalableTSDFVolume(
        voxel_length=float(voxel_size),
        sdf_trunc=float(sdf_trunc),
        color_type=integ.TSDFVolumeColorType.RGB8 if with_color else integ.TSDFVolumeColorType.NoColor,
    )
    n_valid = 0
    for frame in tqdm(frames, desc="TSDF fusion (open3d)", disable=not progress, leave=False):
        depth = frame.clean_depth(depth_trunc)
        n_valid += int((depth > 0).sum())
        if with_color:
            color = np.clip(np.round(frame.rgb * 255.0), 0, 255).astype(np.uint8)
        else:
            color = np.zeros(depth.shape + (3,), dtype=np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color)),
            o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0,
            depth_trunc=float(depth_trunc),
            convert_rgb_to_intensity=False,
        )
        K = frame.K
        intrinsic = o3d.camera.PinholeCameraIntrinsic(
            frame.width, frame.height, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5
        )
        volume.integrate(rgbd, intrinsic, np.ascontiguousarray(frame.viewmat, dtype=np.float64))
    o3d_mesh = volume.extract_triangle_mesh()
    vertices = np.asarray(o3d_mesh.vertices, dtype=np.float64)
    faces = np.asarray(o3d_mesh.triangles, dtype=np.int64)
    if n_valid > 1000 and len(faces) == 0:
        raise RuntimeError(
            f"open3d {o3d.__version__} ScalableTSDFVolume returned an empty mesh from {n_valid} valid depth "
            "pixels; open3d 0.20.0's legacy TSDF is known to do this (use open3d 0.19.0 or backend='torch')"
        )
    colors = np.asarray(o3d_mesh.vertex_colors, dtype=np.float64) if with_color and len(vertices) else None
    mesh = TriangleMesh(vertices, faces, colors).compact()
    if all(f.semantics is not None for f in frames):  # open3d's volume has no channels for them
        probs = fuse_vertex_semantics(mesh.vertices, frames, sdf_trunc, depth_trunc)
        mesh = TriangleMesh(mesh.vertices, mesh.faces, mesh.vertex_colors, probs)
    return mesh
