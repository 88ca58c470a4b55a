"""TSDF fusion (open3d and torch backends), mesh I/O and post-processing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from atlasgs_ns.eval.depth_render import PinholeCamera, render_depth
from atlasgs_ns.eval.mesh_metrics import evaluate_mesh
from atlasgs_ns.fusion import (
    DepthFrame,
    MeshFileError,
    TriangleMesh,
    concatenate_meshes,
    crop_mesh,
    fuse_tsdf,
    read_mesh,
    remove_small_components,
    write_mesh,
)
from atlasgs_ns.fusion.primitives import box_mesh, look_at_viewmat, rectangle_mesh
from atlasgs_ns.fusion.tsdf_open3d import open3d_available

BACKENDS = ["open3d", "torch"]
needs_open3d = pytest.mark.skipif(not open3d_available(), reason="open3d does not import")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _backend_param(backend):
    return pytest.param(backend, marks=needs_open3d) if backend == "open3d" else backend


@pytest.fixture(scope="module")
def room():
    """A 2 x 1.5 x 1.2 m room (inward normals) with a 40 cm box on the floor, 6 cameras, exact depth."""
    gt = concatenate_meshes(
        [box_mesh([0, 0, 0], [2.0, 1.5, 1.2], cell=0.1, inward=True), box_mesh([0.8, 0.5, 0.0], [1.2, 0.9, 0.4], cell=0.05)]
    )
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    cams = []
    for a in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        eye = np.array([1.0, 0.75, 0.8]) + 0.45 * np.array([np.cos(a), 0.7 * np.sin(a), 0])
        target = np.array([1.0, 0.75, 0.3]) + np.array([np.cos(a + 2), np.sin(a + 2), 0])
        cams.append(PinholeCamera(K, look_at_viewmat(eye, target), 160, 120))
    depths = render_depth(gt, cams, backend="torch", device="cpu")
    rgb = np.broadcast_to(np.array([0.2, 0.4, 0.6], dtype=np.float32), (120, 160, 3))
    frames = [DepthFrame(depth=d, K=c.K, viewmat=c.viewmat, rgb=rgb) for d, c in zip(depths, cams)]
    return gt, cams, frames


@pytest.mark.parametrize("backend", [_backend_param(b) for b in BACKENDS])
def test_fusion_recovers_room_within_1cm(room, backend):
    gt, cams, frames = room
    mesh = fuse_tsdf(frames, voxel_size=0.01, backend=backend, device="cpu", progress=False)
    assert mesh.num_faces > 50_000, f"{backend} fusion returned {mesh.num_faces} faces"
    m = evaluate_mesh(mesh, gt, cams, n_samples=200_000, backend="auto", device="cpu")
    # Measured (open3d 0.19 / torch): Acc ~0.50 / 0.50 cm, Comp ~0.41 / 0.41 cm; most of it is the
    # point-to-point sampling floor of 200k samples, the surface error itself is ~1 mm.
    assert m["Acc"] < 1.0 and m["Comp"] < 1.0, m
    assert m["F1"] > 99.0, m
    assert m["n_pred_points"] > 100_000 and m["n_gt_points"] > 50_000


@pytest.mark.parametrize("backend", [_backend_param(b) for b in BACKENDS])
def test_constant_depth_frame_gives_nonempty_mesh(backend):
    # open3d 0.20.0's legacy ScalableTSDFVolume returns 0 triangles here (0.19.0: ~85k; the reason the package
    # excludes 0.20.0): this must fail then.
    K = np.array([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])
    frame = DepthFrame(depth=np.full((96, 128), 1.5, np.float32), K=K, viewmat=np.eye(4))
    mesh = fuse_tsdf([frame], voxel_size=0.01, backend=backend, device="cpu", progress=False)
    assert mesh.num_faces > 20_000, f"{backend}: {mesh.num_faces} faces from a 1.5 m constant-depth frame"
    z = mesh.vertices[:, 2]
    assert abs(np.median(z) - 1.5) < 2e-3 and z.min() > 1.5 - 0.011 and z.max() < 1.5 + 0.011
    # The plane covers the frustum at 1.5 m: x in [-0.8, 0.8], y in [-0.6, 0.6].
    assert np.allclose(mesh.vertices[:, 0].min(), -0.8, atol=0.03) and np.allclose(mesh.vertices[:, 1].max(), 0.6, atol=0.03)


@pytest.mark.parametrize("backend", [_backend_param(b) for b in BACKENDS])
def test_invalid_depth_gives_empty_mesh(backend):
    K = np.array([[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]])
    depth = np.zeros((32, 32), np.float32)
    depth[:8] = np.nan
    depth[8:16] = -1.0
    depth[16:] = 20.0  # beyond depth_trunc
    mesh = fuse_tsdf([DepthFrame(depth, K, np.eye(4))], voxel_size=0.05, depth_trunc=10.0, backend=backend, progress=False)
    assert mesh.is_empty()


@pytest.mark.parametrize("backend", [_backend_param(b) for b in BACKENDS])
def test_fused_colours_follow_images(room, backend):
    _, _, frames = room
    mesh = fuse_tsdf(frames[:2], voxel_size=0.04, backend=backend, device="cpu", progress=False)
    assert mesh.vertex_colors is not None and mesh.vertex_colors.shape == (mesh.num_vertices, 3)
    assert np.allclose(np.median(mesh.vertex_colors, axis=0), [0.2, 0.4, 0.6], atol=0.01)


@needs_open3d
def test_backends_agree_on_room_depth(room):
    gt, cams, frames = room
    meshes = {b: fuse_tsdf(frames, voxel_size=0.03, backend=b, device="cpu", progress=False) for b in BACKENDS}
    res = {
        "open3d": evaluate_mesh(meshes["open3d"], gt, cams, n_samples=12_000, backend="open3d"),
        "torch": evaluate_mesh(meshes["torch"], gt, cams, n_samples=12_000, backend="torch", device="cpu"),
    }
    assert res["open3d"]["render_backend"] == "open3d" and res["torch"]["nn_backend"] == "torch"
    for key in ("Acc", "Comp", "CD"):
        assert abs(res["open3d"][key] - res["torch"][key]) < 0.1, (key, res)
    assert abs(res["open3d"]["F1"] - res["torch"]["F1"]) < 0.1, res
    # Same rules (sdf along the ray, all 8 corners observed): face counts within 1 % of each other.
    n_o3d, n_torch = meshes["open3d"].num_faces, meshes["torch"].num_faces
    assert abs(n_o3d - n_torch) < 0.01 * n_o3d, (n_o3d, n_torch)


def test_torch_backend_block_limit_message(room):
    from atlasgs_ns.fusion.tsdf_torch import fuse_tsdf_torch

    _, _, frames = room
    with pytest.raises(ValueError, match=r"TSDF needs \d+ voxel blocks of 8\^3 .* exceeds max_blocks=10 \(given\)"):
        fuse_tsdf_torch(frames, voxel_size=0.01, sdf_trunc=0.05, depth_trunc=10.0, device="cpu", progress=False,
                        max_blocks=10)


def test_default_block_limit_follows_free_memory(room, monkeypatch):
    import atlasgs_ns.fusion.tsdf_torch as tsdf_torch
    from atlasgs_ns.fusion.tsdf_torch import default_max_blocks, fuse_tsdf_torch

    cpu = torch.device("cpu")
    # a block with colour: 512 voxels x 5 float32 = 10240 bytes, plus 8192 bytes of mesh on the host
    assert default_max_blocks(cpu, feature_dim=3, host_bytes=48 * 10**9) == 24 * 10**9 // (10240 + 8192)
    assert default_max_blocks(cpu, feature_dim=0, host_bytes=48 * 10**9) == 24 * 10**9 // (4096 + 8192)
    # storage on the device: the device budget binds when it is the smaller one
    assert default_max_blocks(cpu, 3, host_bytes=48 * 10**9, device_bytes=2 * 10**9) == 10**9 // 10240
    assert default_max_blocks(cpu, 3) > 0  # measured on this machine
    _, _, frames = room
    # with no max_blocks the limit comes from the memory: a tiny host budget refuses the band, a normal one fuses it
    monkeypatch.setattr(tsdf_torch, "available_host_bytes", lambda: 2 * 18432 * 100)
    with pytest.raises(ValueError, match=r"exceeds max_blocks=100 \(half the free memory\).*--max-blocks"):
        fuse_tsdf_torch(frames, voxel_size=0.01, sdf_trunc=0.05, depth_trunc=10.0, device="cpu", progress=False)
    monkeypatch.undo()
    mesh = fuse_tsdf_torch(frames, voxel_size=0.05, sdf_trunc=0.2, depth_trunc=10.0, device="cpu", progress=False)
    assert not mesh.is_empty()


@pytest.mark.parametrize("backend", [_backend_param(b) for b in BACKENDS])
def test_crop_box_and_small_components(room, backend):
    _, _, frames = room
    box = ((0.0, 0.0, -0.1), (2.0, 1.5, 0.45))  # floor and the object only
    mesh = fuse_tsdf(frames, voxel_size=0.04, backend=backend, device="cpu", crop_box=box, progress=False)
    assert not mesh.is_empty()
    assert np.all(mesh.vertices >= np.array(box[0]) - 1e-9) and np.all(mesh.vertices <= np.array(box[1]) + 1e-9)
    full = fuse_tsdf(frames, voxel_size=0.04, backend=backend, device="cpu", progress=False)
    assert mesh.num_faces < full.num_faces


def test_remove_small_components_and_crop():
    big = rectangle_mesh([0, 0, 0], [1, 0, 0], [0, 1, 0], cell=0.1)  # 200 faces
    small = rectangle_mesh([3, 0, 0], [0.2, 0, 0], [0, 0.2, 0], cell=0.1)  # 8 faces
    both = concatenate_meshes([big, small])
    kept = remove_small_components(both, min_triangles=50)
    assert kept.num_faces == big.num_faces and kept.vertices[:, 0].max() <= 1.0
    assert remove_small_components(both, 0).num_faces == both.num_faces
    cropped = crop_mesh(both, ((2.5, -1, -1), (4, 1, 1)))
    assert cropped.num_faces == small.num_faces and cropped.num_vertices == small.num_vertices
    with pytest.raises(ValueError, match="crop_box"):
        crop_mesh(both, ((1, 1, 1), (0, 2, 2)))


def test_ply_roundtrip_binary_and_open3d(tmp_path):
    mesh = box_mesh([0, 0, 0], [1, 2, 3], cell=0.5)
    mesh = TriangleMesh(mesh.vertices, mesh.faces, np.random.default_rng(0).random((mesh.num_vertices, 3)))
    path = write_mesh(tmp_path / "m.ply", mesh)
    back = read_mesh(path)
    assert np.allclose(back.vertices, mesh.vertices, atol=1e-6) and np.array_equal(back.faces, mesh.faces)
    assert np.allclose(back.vertex_colors, mesh.vertex_colors, atol=1 / 255)
    with pytest.raises(FileExistsError, match="m.ply"):
        write_mesh(path, mesh)
    write_mesh(path, back, overwrite=True)
    assert not list(tmp_path.glob(".*.tmp"))
    if open3d_available():
        import open3d as o3d

        o3d_mesh = o3d.io.read_triangle_mesh(str(path))
        assert np.array_equal(np.asarray(o3d_mesh.triangles), mesh.faces)


def test_ply_ascii_polygons_and_errors(tmp_path):
    ascii_ply = tmp_path / "quad.ply"
    ascii_ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    )
    quad = read_mesh(ascii_ply)
    assert quad.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and abs(quad.surface_area() - 1.0) < 1e-12
    with pytest.raises(MeshFileError, match="nothere.ply: mesh file not found"):
        read_mesh(tmp_path / "nothere.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(MeshFileError, match="bad.ply: not a PLY"):
        read_mesh(bad)
    good = write_mesh(tmp_path / "cut.ply", box_mesh([0, 0, 0], [1, 1, 1]))
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(good.read_bytes()[:-20])
    with pytest.raises(MeshFileError, match="truncated.ply: file ends inside element 'face'"):
        read_mesh(truncated)


def test_depth_frame_validation():
    K = np.eye(3)
    with pytest.raises(ValueError, match="depth must be"):
        DepthFrame(np.zeros((2, 2, 1)), K, np.eye(4))
    with pytest.raises(ValueError, match="rgb must be"):
        DepthFrame(np.zeros((4, 5)), K, np.eye(4), rgb=np.zeros((5, 4, 3)))
    with pytest.raises(ValueError, match="viewmat"):
        DepthFrame(np.zeros((4, 5)), K, np.eye(3))
    with pytest.raises(ValueError, match="at least one"):
        fuse_tsdf([], progress=False)


def test_everything_runs_without_open3d(room, monkeypatch):
    # The GPU machine cannot install open3d: fusion and evaluation must fall back to torch/scipy.
    import sys

    from atlasgs_ns.fusion import choose_fusion_backend

    gt, cams, frames = room
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    assert choose_fusion_backend("auto") == "torch"
    with pytest.raises(ImportError, match="open3d"):
        fuse_tsdf(frames, backend="open3d", progress=False)
    mesh = fuse_tsdf(frames, voxel_size=0.04, backend="auto", device="cpu", progress=False)
    m = evaluate_mesh(mesh, gt, cams, n_samples=10_000, backend="auto", device="cpu")
    assert (m["render_backend"], m["nn_backend"]) == ("torch", "scipy")
    assert m["Acc"] < 2.5 and m["F1"] > 97.0, m


@pytest.mark.parametrize("version, expected", [("0.19.0", "open3d"), ("0.20.0", "torch"), ("0.20.0+cpu", "torch")])
def test_auto_backend_passes_over_the_open3d_release_with_a_broken_tsdf(monkeypatch, version, expected):
    import atlasgs_ns.fusion.fuse as fuse

    monkeypatch.setattr(fuse.torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(fuse, "open3d_available", lambda: True)
    monkeypatch.setattr(fuse, "open3d_version", lambda: version)
    assert fuse.choose_fusion_backend("auto") == expected
    assert fuse.choose_fusion_backend("open3d") == "open3d"  # asked for explicitly: the user's choice


def test_package_requirements_exclude_the_broken_open3d_release():
    """nerfstudio requires open3d unpinned: a plain `pip install .` must not resolve the broken release."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    from packaging.requirements import Requirement

    from atlasgs_ns.fusion.tsdf_open3d import TSDF_BROKEN_OPEN3D, open3d_version

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    open3d_reqs = [Requirement(r) for r in project["dependencies"] if Requirement(r).name == "open3d"]
    assert len(open3d_reqs) == 1, project["dependencies"]
    spec = open3d_reqs[0].specifier
    assert all(not spec.contains(v) for v in TSDF_BROKEN_OPEN3D)
    assert spec.contains("0.19.0")
    installed = open3d_version()
    if installed:
        assert spec.contains(installed), installed
