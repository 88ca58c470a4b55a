"""benchmarks/real_capture.py (real RGB-D capture -> contract scene) on a synthetic RGB-D capture of a box room
written in the 7-Scenes frame layout, and on the fetched real capture where a copy is present."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from atlasgs_ns.data.check_data import run_check
from atlasgs_ns.fusion import TriangleMesh
from atlasgs_ns.fusion.mesh_io import read_mesh
from benchmarks.real_capture import ConvertSettings, MeshRenderer, convert, read_source
from benchmarks.real_labels import CEILING, FLOOR, OTHER, WALL, StructureSettings, face_geometry

ROOM = np.array([3.0, 2.6, 2.4])  # box room extent (x, y, z = height) in its own frame, floor at z = 0
REAL_COPY = Path(os.environ.get("ATLASGS_REAL_CAPTURE", "/work/runs/real_src/tsdf_fusion_python/data"))


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(deg)).as_matrix()


def _box_mesh() -> TriangleMesh:
    """The six inner faces of the room, two triangles each."""
    corners = np.array([[x, y, z] for x in (0, ROOM[0]) for y in (0, ROOM[1]) for z in (0, ROOM[2])], dtype=np.float64)
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    return TriangleMesh(corners, np.array(faces))


def _texture(points: np.ndarray) -> np.ndarray:
    """uint8 [N, 3]: a random grey per 12 cm cell of the room frame (corners and blobs for SIFT)."""
    cells = np.floor(points / 0.12).astype(np.int64) % 64
    table = np.random.default_rng(7).integers(20, 236, (64, 64, 64, 3), dtype=np.uint8)
    return table[cells[:, 0], cells[:, 1], cells[:, 2]]


def _write_capture(src: Path, world_from_room: np.ndarray, n: int = 24, width: int = 160, height: int = 120) -> None:
    """A capture of the box room in the 7-Scenes layout: camera-intrinsics.txt and per frame colour PNG, depth PNG
    (uint16 mm) and camera-to-world pose, all in a world frame rotated against the room (gravity on no axis)."""
    src.mkdir(parents=True)
    K = np.array([[110.0, 0, width / 2], [0, 110.0, height / 2], [0, 0, 1]])
    np.savetxt(src / "camera-intrinsics.txt", K)
    box = _box_mesh()
    renderer = MeshRenderer(box)
    for i in range(n):
        yaw = 2 * np.pi * i / n
        centre = np.array([1.5 + 0.4 * np.cos(yaw), 1.3 + 0.3 * np.sin(yaw), 1.4])
        pitch = 0.8 * np.sin(2 * np.pi * i / 12)  # up to the ceiling, down to the floor
        forward = np.array([np.cos(yaw + 0.6), np.sin(yaw + 0.6), pitch])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        room_from_cam = np.eye(4)
        room_from_cam[:3, :3] = np.stack([right, down, forward], axis=1)
        room_from_cam[:3, 3] = centre
        view = renderer.render(K, np.linalg.inv(room_from_cam), width, height)
        jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        rays = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], -1)
        points = (rays * view.depth[..., None]).reshape(-1, 3) @ room_from_cam[:3, :3].T + centre
        rgb = _texture(points).reshape(height, width, 3)
        stem = f"frame-{i:06d}"
        cv2.imwrite(str(src / f"{stem}.color.png"), rgb[..., ::-1])
        cv2.imwrite(str(src / f"{stem}.depth.png"), np.round(view.depth * 1000).astype(np.uint16))
        np.savetxt(src / f"{stem}.pose.txt", world_from_room @ room_from_cam)


@pytest.fixture(scope="module")
def box_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("real_capture")
    world_from_room = np.eye(4)
    world_from_room[:3, :3] = _rotation(np.array([0.3, -1.0, 0.2]), 35.0)
    world_from_room[:3, 3] = [0.4, -1.1, 2.0]
    _write_capture(root / "src", world_from_room)
    settings = ConvertSettings(stride=1, width=160, height=120, voxel_size=0.02, max_depth=6.0,
                               min_cluster_triangles=50)
    summary = convert(root / "src", root / "scene", settings, StructureSettings(min_wall_height=1.0))
    return root / "scene", world_from_room, summary


@pytest.mark.slow  # converts a capture: TSDF fusion and COLMAP triangulation
def test_converted_box_room_follows_the_contract(box_scene):
    scene, _, summary = box_scene
    assert run_check(scene) == 0
    meta = json.loads((scene / "scene.json").read_text())
    assert meta["kind"] == "indoor" and meta["units"] == "meters" and meta["depth_prior"] == "depth"
    assert summary["views"] == 24 and len(list((scene / "images").glob("*.png"))) == 24
    assert summary["sfm_points"] > 50
    assert summary["sfm_distance_to_reference_cm"]["median"] < 2.0  # the given poses triangulate onto the surface


@pytest.mark.slow  # converts a capture: TSDF fusion and COLMAP triangulation
def test_fused_reference_mesh_lies_on_the_box(box_scene):
    scene, world_from_room, _ = box_scene
    mesh = read_mesh(scene / "gt" / "mesh.ply")
    room = (mesh.vertices - world_from_room[:3, 3]) @ world_from_room[:3, :3]  # world -> room frame
    to_plane = np.minimum(np.abs(room), np.abs(room - ROOM)).min(axis=1)
    assert mesh.num_faces > 1000
    assert np.percentile(to_plane, 99) < 0.01


@pytest.mark.slow  # converts a capture: TSDF fusion and COLMAP triangulation
def test_gravity_and_labels_follow_the_box(box_scene):
    scene, world_from_room, summary = box_scene
    up_true = world_from_room[:3, 2]
    planes = json.loads((scene / "gt" / "planes.json").read_text())
    assert np.degrees(np.arccos(np.clip(np.dot(planes["gravity"], up_true), -1, 1))) < 1.0
    floor_true = -float(up_true @ world_from_room[:3, 3])
    assert abs(planes["floor_offset"] - floor_true) < 0.01
    assert abs(planes["ceiling_offset"] - (ROOM[2] - floor_true)) < 0.01
    assert len(planes["wall_normals"]) == 2 and len(planes["wall_segments"]) >= 3
    a, b = np.array(planes["wall_normals"])
    assert abs(a @ b) < np.sin(np.radians(1.0))  # the box's two wall directions, perpendicular
    for wall in planes["wall_segments"]:
        assert abs(np.dot(wall["normal"], up_true)) < np.sin(np.radians(1.0))
        assert abs(wall["height"] - ROOM[2]) < 0.02

    mesh = read_mesh(scene / "gt" / "mesh.ply")
    labels = np.load(scene / "gt" / "face_labels.npy")
    centroids, _, areas = face_geometry(mesh)
    room = (centroids - world_from_room[:3, 3]) @ world_from_room[:3, :3]
    inner = np.all((room[:, :2] > 0.1) & (room[:, :2] < ROOM[:2] - 0.1), axis=1)
    truth = np.full(len(room), OTHER)
    truth[inner & (room[:, 2] < 0.02)] = FLOOR
    truth[inner & (room[:, 2] > ROOM[2] - 0.02)] = CEILING
    middle = (room[:, 2] > 0.1) & (room[:, 2] < ROOM[2] - 0.1)
    truth[middle & (np.minimum(np.abs(room[:, :2]), np.abs(room[:, :2] - ROOM[:2])).min(axis=1) < 0.02)] = WALL
    for c in (WALL, FLOOR, CEILING):
        seen = truth == c
        assert areas[seen].sum() > 0.5
        assert areas[seen & (labels == c)].sum() / areas[seen].sum() > 0.95, c
    semantics = cv2.imread(str(next((scene / "gt" / "semantics").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(semantics)) <= {WALL, FLOOR, CEILING, OTHER, 255}
    assert summary["sfm_points_per_class"]["wall"] > 0


@pytest.mark.slow  # converts a capture: TSDF fusion and COLMAP triangulation
def test_rendered_depth_is_z_depth(box_scene):
    """gt/depth is the z-depth of the reference mesh: back-projected, it lands on the box."""
    scene, world_from_room, _ = box_scene
    import pycolmap

    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    image = next(iter(rec.images.values()))
    cam = rec.cameras[image.camera_id]
    fx, fy, cx, cy = cam.params
    depth = np.load(scene / "gt" / "depth" / (Path(image.name).stem + ".npy"))
    ii, jj = np.nonzero(depth > 0)
    z = depth[ii, jj]
    pts_cam = np.stack([(jj + 0.5 - cx) / fx * z, (ii + 0.5 - cy) / fy * z, z], axis=1)
    cam_from_world = image.cam_from_world().matrix()
    pts = (pts_cam - cam_from_world[:3, 3]) @ cam_from_world[:3, :3]
    room = (pts - world_from_room[:3, 3]) @ world_from_room[:3, :3]
    to_plane = np.minimum(np.abs(room), np.abs(room - ROOM)).min(axis=1)
    assert np.percentile(to_plane, 95) < 0.01


@pytest.mark.skipif(not (REAL_COPY / "camera-intrinsics.txt").is_file(),
                    reason=f"no fetched real capture at {REAL_COPY} (benchmarks/real_capture.py says how to fetch it)")
def test_real_capture_reads():
    """The fetched copy parses: intrinsics, and finite camera-to-world poses with rotation matrices."""
    K, frames = read_source(REAL_COPY)
    assert K.shape == (3, 3) and K[0, 0] > 0 and len(frames) >= 30
    R = np.stack([f.world_from_cam[:3, :3] for f in frames])
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-3)


@pytest.mark.slow  # converts a capture: TSDF fusion and COLMAP triangulation
def test_trivial_baseline_aligns_the_priors_to_the_sfm_points(box_scene):
    """benchmarks/prior_tsdf_baseline.py: each prior mapped to metric depth by its SfM points lands near the truth
    (the simulated priors carry a 4 % smooth warp), and --exact returns gt/depth itself."""
    from benchmarks.prior_tsdf_baseline import aligned_frames

    scene, _, _ = box_scene
    frames, views = aligned_frames(scene)
    exact, _ = aligned_frames(scene, exact=True)
    assert views == 24 and len(exact) == 24 and len(frames) >= 12
    by_pose = {tuple(np.round(f.viewmat.ravel(), 6)): f.depth for f in exact}
    errors = []
    for frame in frames:
        truth = by_pose[tuple(np.round(frame.viewmat.ravel(), 6))]
        both = (frame.depth > 0) & (truth > 0)
        errors.append(np.median(np.abs(frame.depth[both] - truth[both]) / truth[both]))
    assert np.median(errors) < 0.05


def test_sensor_depth_and_intrinsics_conventions(tmp_path):
    """Millimetre PNG depth -> metres with 0, 65535 and beyond max_depth invalid; intrinsics of a resized image
    scale continuous image coordinates (pixel centres at +0.5): u' = s u."""
    from benchmarks.real_capture import read_depth, scaled_intrinsics

    raw = np.array([[0, 1000, 65535], [2500, 4500, 1234]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    depth = read_depth(tmp_path / "d.png", 1000.0, 4.0)
    assert np.allclose(depth, [[0, 1.0, 0], [2.5, 0, 1.234]], atol=1e-6)
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    half = scaled_intrinsics(K, 0.5, 0.5)
    point = np.array([0.3, -0.2, 2.0])
    u = K @ point / point[2]
    u_half = half @ point / point[2]
    assert np.allclose(u_half[:2], u[:2] * 0.5)
    assert np.allclose(np.diag(half)[:2], [292.5, 292.5]) and np.allclose(half[:2, 2], [160, 120])
