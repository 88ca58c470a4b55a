"""TSDF fusion of depth frames into triangle meshes (open3d and pure-torch backends) and mesh I/O."""

from atlasgs_ns.fusion.frames import DepthFrame
from atlasgs_ns.fusion.fuse import choose_fusion_backend, fuse_tsdf
from atlasgs_ns.fusion.mesh import TriangleMesh, concatenate_meshes, sample_surface_points
from atlasgs_ns.fusion.mesh_io import MeshFileError, read_mesh, write_mesh
from atlasgs_ns.fusion.postprocess import crop_mesh, remove_small_components

__all__ = [
    "DepthFrame",
    "MeshFileError",
    "TriangleMesh",
    "choose_fusion_backend",
    "concatenate_meshes",
    "crop_mesh",
    "fuse_tsdf",
    "read_mesh",
    "remove_small_components",
    "sample_surface_points",
    "write_mesh",
]
