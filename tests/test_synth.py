"""Tests of the synthetic Atlanta-world scene generator (atlasgs_ns.synth)."""

from __future__ import annotations

import json
import sys
import typing
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

import atlasgs_ns.synth.make_scene as make_scene_module
from atlasgs_ns.synth.make_scene import make_scene
from atlasgs_ns.synth.presets import PRESETS

pytestmark = pytest.mark.slow  # trains, exports, runs SfM or generates scenes

H, W, N_VIEWS = 240, 320, 32


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summary = make_scene(root / "scene", preset="small", seed=3, rotate_world=True, compact_copy=root / "compact")
    return summary


def _stems(scene: Path) -> list[str]:
    return sorted(p.stem for p in (scene / "images").glob("*.png"))


def _planes(scene: Path) -> dict:
    return json.loads((scene / "gt/planes.json").read_text())


def test_contract_files_shapes_and_dtypes(small_scene):
    scene = small_scene.out_dir
    stems = _stems(scene)
    assert len(stems) == N_VIEWS
    for stem in stems[:: 8]:
        rgb = cv2.imread(str(scene / "images" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
        for sub in ("semantics", "gt/semantics"):
            sem = cv2.imread(str(scene / sub / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            assert sem.shape == (H, W) and sem.dtype == np.uint8
            assert set(np.unique(sem)) <= {0, 1, 2, 3, 255}
        for sub in ("depth_priors", "gt/depth"):
            depth = np.load(scene / sub / f"{stem}.npy")
            assert depth.shape == (H, W) and depth.dtype == np.float32 and np.all(depth > 0)  # indoors: every ray hits
        normals = np.load(scene / "normal_priors" / f"{stem}.npy")
        assert normals.shape == (H, W, 3) and normals.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
    meta = json.loads((scene / "scene.json").read_text())
    assert meta["kind"] == "indoor" and meta["units"] == "meters" and meta["depth_prior"] == "depth"
    assert meta["synthetic"]["preset"] == "small" and meta["synthetic"]["seed"] == 3
    assert "simulated" in meta["synthetic"]["note"] and "depth_warp" in meta["synthetic"]["error_model"]
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    assert rec.num_reg_images() == N_VIEWS and rec.num_cameras() == 1
    cam = next(iter(rec.cameras.values()))
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
    np.testing.assert_allclose(cam.params, meta["synthetic"]["intrinsics"])
    assert sorted(Path(im.name).stem for im in rec.images.values()) == stems


def test_gt_mesh_labels_and_tessellation(small_scene):
    scene = small_scene.out_dir
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt/mesh.ply"))
    labels = np.load(scene / "gt/face_labels.npy")
    tris, verts = np.asarray(mesh.triangles), np.asarray(mesh.vertices)
    assert labels.dtype == np.uint8 and labels.shape == (len(tris),) == (small_scene.num_faces,)
    assert set(np.unique(labels)) == {0, 1, 2, 3}
    assert mesh.has_vertex_colors()
    edges = np.linalg.norm(verts[tris] - verts[np.roll(tris, 1, 1)], axis=-1)
    assert edges.max() < 0.4 and np.median(edges) <= 0.25  # 0.25 m grid cells (Delaunay near polygon edges)


def test_sfm_points_tracks_and_class_density(small_scene):
    scene = small_scene.out_dir
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    assert rec.num_points3D() == small_scene.num_points3D > 150
    per_m2 = small_scene.points_per_m2
    assert small_scene.points_per_class["wall"] > 0
    assert per_m2["wall"] < per_m2["floor"] / 3 and per_m2["wall"] < per_m2["other"] / 3
    # tracks: every observation's keypoint points back at its 3D point and reprojects within a pixel or two
    errors = []
    for pid, point in list(rec.points3D.items())[:200]:
        assert point.track.length() >= 2
        for el in point.track.elements:
            image = rec.images[el.image_id]
            p2d = image.points2D[el.point2D_idx]
            assert p2d.point3D_id == pid
            errors.append(np.linalg.norm(image.project_point(point.xyz) - p2d.xy))
    assert np.mean(errors) < 1.5


def test_rotated_world_gravity_and_planes(small_scene):
    scene = small_scene.out_dir
    meta = json.loads((scene / "scene.json").read_text())["synthetic"]
    planes = _planes(scene)
    up = np.asarray(planes["gravity"])
    rot = Rotation.from_euler("xyz", meta["rotation_euler_xyz_deg"], degrees=True).as_matrix()
    np.testing.assert_allclose(up, rot @ [0, 0, 1], atol=1e-9)
    assert np.abs(up).max() < 0.95  # gravity along no axis
    d_f, d_c = planes["floor_offset"], planes["ceiling_offset"]
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt/mesh.ply"))
    labels = np.load(scene / "gt/face_labels.npy")
    verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    floor_pts = verts[tris[labels == 2].ravel()]
    ceiling_pts = verts[tris[labels == 3].ravel()]
    np.testing.assert_allclose(d_f + floor_pts @ up, 0.0, atol=1e-6)
    np.testing.assert_allclose(d_c - ceiling_pts @ up, 0.0, atol=1e-6)
    assert abs(d_f) > 1e-3  # the world is shifted too, so the offset is not trivially zero
    # wall normals are horizontal in the rotated frame
    np.testing.assert_allclose(np.asarray(planes["wall_normals"]) @ up, 0.0, atol=1e-9)
    # SfM points on the floor lie on the floor plane; cameras stand 1.2-1.8 m above it
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    pts = np.array([p.xyz for p in rec.points3D.values()])
    raycaster = o3d.t.geometry.RaycastingScene()
    raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    nearest = raycaster.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))["primitive_ids"].numpy()
    on_floor = labels[nearest] == 2
    heights = d_f + pts[on_floor] @ up
    assert on_floor.sum() > 50 and np.median(np.abs(heights)) < 0.03
    centres = np.array([im.projection_center() for im in rec.images.values()])
    cam_heights = d_f + centres @ up
    assert cam_heights.min() >= 1.2 - 1e-6 and cam_heights.max() <= 1.8 + 1e-6
    assert np.all(cam_heights < d_c + d_f)


def test_priors_differ_from_truth_but_are_affine_related(small_scene):
    scene = small_scene.out_dir
    K = np.array(json.loads((scene / "scene.json").read_text())["synthetic"]["intrinsics"])
    for stem in _stems(scene)[:4]:
        gt = np.load(scene / "gt/depth" / f"{stem}.npy").astype(np.float64).ravel()
        prior = np.load(scene / "depth_priors" / f"{stem}.npy").astype(np.float64).ravel()
        A = np.stack([gt, np.ones_like(gt)], 1)
        (scale, shift), *_ = np.linalg.lstsq(A, prior, rcond=None)
        rel_residual = np.sqrt(np.mean((A @ [scale, shift] - prior) ** 2)) / prior.std()
        assert 1e-3 < rel_residual < 0.25  # the smooth warp: nonzero but small
        assert abs(scale - 1) > 0.02 or abs(shift) > 0.05
        # normals: unit, facing the camera, a few degrees off the truth
        normals = np.load(scene / "normal_priors" / f"{stem}.npy").reshape(-1, 3)
        jj, ii = np.meshgrid((np.arange(W) + 0.5 - K[2]) / K[0], (np.arange(H) + 0.5 - K[3]) / K[1])
        rays = np.stack([jj.ravel(), ii.ravel(), np.ones(H * W)], 1)
        assert np.all(np.sum(normals * rays, 1) < 0)
        depth = gt.reshape(H, W)
        # exact normals from the GT depth (planar pieces): compare on pixels away from edges
        pts = rays.reshape(H, W, 3) * depth[..., None]
        n_gt = np.cross(pts[1:-1, 2:] - pts[1:-1, :-2], pts[2:, 1:-1] - pts[:-2, 1:-1])
        n_gt /= np.linalg.norm(n_gt, axis=-1, keepdims=True)
        cos = np.abs(np.sum(n_gt * normals.reshape(H, W, 3)[1:-1, 1:-1], -1))
        angle = np.degrees(np.arccos(np.clip(np.median(cos), -1, 1)))
        assert 0.5 < angle < 15.0
    # pseudo-labels: mostly right, wrong near boundaries and in a few blobs
    wrong = []
    for stem in _stems(scene):
        pseudo = cv2.imread(str(scene / "semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        exact = cv2.imread(str(scene / "gt/semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        wrong.append(np.mean(pseudo != exact))
    assert 0.002 < np.mean(wrong) < 0.15 and max(wrong) < 0.4


def test_compact_copy(small_scene):
    compact, scene = small_scene.compact_dir, small_scene.out_dir
    assert small_scene.compact_bytes < small_scene.size_bytes / 5
    stem = _stems(scene)[5]
    jpg = cv2.imread(str(compact / "images" / f"{stem}.jpg"))
    png = cv2.imread(str(scene / "images" / f"{stem}.png"))
    assert jpg.shape == png.shape and np.abs(jpg.astype(int) - png).mean() < 3
    depth16 = np.load(compact / "depth_priors" / f"{stem}.npz")["arr_0"]
    assert depth16.dtype == np.float16
    np.testing.assert_allclose(depth16, np.load(scene / "depth_priors" / f"{stem}.npy"), rtol=1e-3)
    rgb = cv2.imread(str(compact / "normal_priors" / f"{stem}.png"))[..., ::-1]
    decoded = 2.0 * rgb / 255.0 - 1.0
    np.testing.assert_allclose(decoded, np.load(scene / "normal_priors" / f"{stem}.npy"), atol=1.01 / 255)
    rec = pycolmap.Reconstruction(str(compact / "sparse/0"))
    assert all((compact / "images" / im.name).is_file() for im in rec.images.values())
    assert rec.num_points3D() == small_scene.num_points3D


def _tiny(path: Path, **kwargs):
    return make_scene(path, preset=kwargs.pop("preset", "small"), num_views=8, width=200, height=150, **kwargs)


def test_same_seed_gives_identical_files(tmp_path):
    a = _tiny(tmp_path / "a", seed=7)
    b = _tiny(tmp_path / "b", seed=7)
    c = _tiny(tmp_path / "c", seed=8)
    for sub in ("images", "semantics", "depth_priors", "normal_priors", "gt/depth"):
        files = sorted(p.name for p in (a.out_dir / sub).iterdir())
        assert files == sorted(p.name for p in (b.out_dir / sub).iterdir()) and len(files) == 8
        for name in files:
            assert (a.out_dir / sub / name).read_bytes() == (b.out_dir / sub / name).read_bytes(), f"{sub}/{name}"
    assert (a.out_dir / "gt/mesh.ply").read_bytes() == (b.out_dir / "gt/mesh.ply").read_bytes()
    assert (a.out_dir / "sparse/0/points3D.bin").read_bytes() == (b.out_dir / "sparse/0/points3D.bin").read_bytes()
    assert (a.out_dir / "images/frame_0000.png").read_bytes() != (c.out_dir / "images/frame_0000.png").read_bytes()


def test_refuses_to_overwrite_and_leaves_nothing_on_failure(tmp_path, monkeypatch, capsys):
    target = tmp_path / "existing"
    target.mkdir()
    (target / "keep.txt").write_text("user data")
    with pytest.raises(FileExistsError, match="existing"):
        make_scene(target)
    monkeypatch.setattr(sys, "argv", ["atlasgs-make-scene", str(target)])
    with pytest.raises(SystemExit, match=r"existing.*--overwrite"):
        make_scene_module.entrypoint()
    assert (target / "keep.txt").read_text() == "user data"
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        make_scene(tmp_path / "new", preset="huge")

    def crash(*args, **kwargs):
        raise RuntimeError("simulated COLMAP crash")

    monkeypatch.setattr(make_scene_module, "triangulate_known_poses", crash)
    with pytest.raises(RuntimeError, match="simulated"):
        _tiny(tmp_path / "crashed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing"]  # no half-written scene, no temp folder


def test_urban_scene_with_disparity(tmp_path):
    summary = make_scene(tmp_path / "urban", preset="urban-small", seed=1, num_views=10, width=240, height=180,
                         disparity=True, rotation_deg=(20.0, -35.0, 10.0))
    scene = summary.out_dir
    meta = json.loads((scene / "scene.json").read_text())
    assert meta["kind"] == "urban" and meta["depth_prior"] == "disparity"
    planes = _planes(scene)
    assert planes["ceiling_offset"] is None
    np.testing.assert_allclose(planes["gravity"], Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix()[:, 2])
    labels = np.load(scene / "gt/face_labels.npy")
    assert set(np.unique(labels)) == {0, 1, 2}
    assert summary.points_per_class["wall"] > 0 and summary.points_per_class["floor"] > 0
    stem = _stems(scene)[0]
    exact = cv2.imread(str(scene / "gt/semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
    depth = np.load(scene / "gt/depth" / f"{stem}.npy")
    sky = exact == 255
    assert 0.05 < sky.mean() < 0.9 and np.all(depth[sky] == 0) and np.all(depth[~sky] > 0)
    prior = np.load(scene / "depth_priors" / f"{stem}.npy")
    normals = np.load(scene / "normal_priors" / f"{stem}.npy")
    assert np.all(prior[sky] == 0) and np.all(normals[sky] == 0)
    A = np.stack([1.0 / depth[~sky], np.ones((~sky).sum())], 1)
    coef, *_ = np.linalg.lstsq(A, prior[~sky], rcond=None)
    assert np.sqrt(np.mean((A @ coef - prior[~sky]) ** 2)) / prior[~sky].std() < 0.25


def test_presets_match_the_cli_choices():
    cli_choices = typing.get_args(typing.get_type_hints(make_scene_module.MakeSceneConfig)["preset"])
    assert set(PRESETS) == set(cli_choices) == {"small", "full", "urban-small", "urban-full"}
    assert (PRESETS["small"].num_views, PRESETS["small"].width, PRESETS["small"].height) == (32, 320, 240)
    assert (PRESETS["full"].num_views, PRESETS["full"].width) == (120, 640)
