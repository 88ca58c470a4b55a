"""Tests of the scene suite: non-convex rooms, camera paths, SfM and prior error models, the suite definition."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
import pytest

from atlasgs_ns.data.check_data import run_check
from atlasgs_ns.synth.cameras import line_of_sight, roam_trajectory
from atlasgs_ns.synth.layout import (
    ROOM_SHAPES, inside_distance, is_convex, make_room, polygon_contains, signed_distance_inside, tessellate_polygon,
    triangulate_simple_polygon,
)
from atlasgs_ns.synth.make_scene import make_scene, make_suite
from atlasgs_ns.synth.priors import PriorErrorModel, blur_across_edges, depth_prior
from atlasgs_ns.synth.sfm_errors import SfmErrorModel, degrade_sfm
from atlasgs_ns.synth.suite import CPU_SCENES, extra_scenes, select, suite_scenes

L_SHAPE = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]], dtype=float)  # notch: [2, 4] x [2, 4]


def _area(polygon):
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def test_inside_test_and_distance_on_a_non_convex_outline():
    points = np.array([[1, 1], [3, 3], [3, 1], [1, 3], [2.5, 2.5], [1.9, 2.1], [5, 1], [-0.5, 1]], dtype=float)
    np.testing.assert_array_equal(polygon_contains(points, L_SHAPE), [True, False, True, True, False, True, False, False])
    d = inside_distance(points, L_SHAPE)
    np.testing.assert_allclose(d, [1.0, -1.0, 1.0, 1.0, -0.5, 0.1, -1.0, -0.5], atol=1e-12)
    # the half-plane form is wrong beside the reflex corner: it puts (1.9, 2.1), inside, 0.1 m outside
    assert signed_distance_inside(points[5:6], L_SHAPE)[0] == pytest.approx(-0.1)
    # on a convex outline inside_distance is the half-plane form exactly (old scenes keep their cameras)
    square = L_SHAPE[[0, 1, 2, 5]] * [1, 2]
    grid = np.random.default_rng(0).uniform(-1, 5, (200, 2))
    assert is_convex(square) and not is_convex(L_SHAPE)
    np.testing.assert_array_equal(inside_distance(grid, square), signed_distance_inside(grid, square))


@pytest.mark.parametrize("shape", sorted(ROOM_SHAPES))
def test_room_floor_tessellation_covers_the_outline_exactly(shape):
    geometry = make_room(np.random.default_rng(3), 3, 0.25, shape)
    polygon = geometry.floor_polygon
    assert _area(polygon) > 0  # CCW
    assert is_convex(polygon) == (shape == "convex")
    pts, tris = tessellate_polygon(polygon, 0.25)
    e1, e2 = pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]
    areas = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert np.all(areas > 0)
    np.testing.assert_allclose(areas.sum(), _area(polygon), rtol=1e-9)
    assert polygon_contains(pts[tris].mean(1), polygon).all()
    edges = np.linalg.norm(pts[tris] - pts[np.roll(tris, 1, 1)], axis=-1)
    assert edges.max() <= 0.25 + 1e-9 or shape == "convex"
    # furniture stands inside the room, clear of its walls and reflex corners
    for foot in geometry.obstacles:
        assert inside_distance(foot, polygon).min() >= 0.05
        assert (signed_distance_inside(polygon, foot) <= -0.05).all()


def test_ear_clipping_of_the_l_shape():
    tris = triangulate_simple_polygon(L_SHAPE)
    assert len(tris) == len(L_SHAPE) - 2
    tri_pts = L_SHAPE[tris]
    assert not polygon_contains(np.array([[3.0, 3.0]]), L_SHAPE)[0]
    assert polygon_contains(tri_pts.mean(1), L_SHAPE).all()


@pytest.mark.parametrize("shape", ["l", "two-rooms", "corridor"])
def test_roam_and_close_cameras_stand_inside_and_see_their_wall(shape):
    geometry = make_room(np.random.default_rng(5), 2, 0.25, shape)
    polygon = geometry.floor_polygon
    for close_fraction in (0.0, 0.5):
        poses = roam_trajectory(geometry, 24, np.random.default_rng(6), close_fraction)
        eyes = poses[:, :2, 3]
        clearance = inside_distance(eyes, polygon)
        assert (clearance > (0.4 if close_fraction else 0.7)).all()
        assert np.all(np.isfinite(poses)) and np.allclose(np.linalg.det(poses[:, :3, :3]), 1.0)
        assert np.all(np.abs(poses[:, 2, 0]) < 0.06)  # roll within 3 degrees: the x axis stays horizontal
        # the wall each camera looks at: the first wall along its optical axis seen from above (the eye sees its
        # target over open floor, so that is the target's wall)
        ahead_m = []
        for pose in poses:
            eye, ahead = pose[:2, 3], pose[:2, 2] / np.linalg.norm(pose[:2, 2])
            steps = np.arange(0.02, 30.0, 0.01)
            inside = polygon_contains(eye + steps[:, None] * ahead, polygon)
            assert not inside.all()
            ahead_m.append(steps[np.argmin(inside)])
        close = np.array(ahead_m) < 1.0
        if close_fraction:
            pitch_up = np.degrees(np.arcsin(poses[:, 2, 2]))  # the optical axis' angle above the horizon
            assert close.sum() >= 4 and (np.array(ahead_m)[close] > 0.4).all()  # close to a wall, not in it
            assert (pitch_up[close] > 40).sum() >= 2  # and some of those look up at the ceiling
        else:
            assert not close.any()  # the others stand 1 m or more in front of the wall they look at


def test_depth_prior_object_error_and_edge_blur():
    depth = np.full((60, 80), 4.0, np.float32)
    depth[:, 40:] = 2.0
    objects = np.zeros((60, 80), np.int64)
    objects[:, 40:] = 7
    rng = np.random.default_rng(0)
    plain = PriorErrorModel(depth_log_scale_range=0.0, depth_shift_range=0.0, depth_warp=0.0, depth_object_range=0.1)
    prior, params = depth_prior(depth, rng, plain, False, objects)
    ratio = prior / depth
    left, right = ratio[:, :40], ratio[:, 40:]
    assert np.ptp(left) < 1e-6 and np.ptp(right) < 1e-6 and abs(left[0, 0] - right[0, 0]) > 1e-4
    assert 0.9 <= left[0, 0] <= 1.1 and set(params["object_factors"]) == {"0", "7"}
    # the default model draws nothing for objects: same stream as before
    a, _ = depth_prior(depth, np.random.default_rng(1), PriorErrorModel(), False, objects)
    b, _ = depth_prior(depth, np.random.default_rng(1), PriorErrorModel(), False, None)
    np.testing.assert_array_equal(a, b)
    blurred = blur_across_edges(depth.astype(np.float64), depth > 0, 3.0)
    assert np.allclose(blurred[:, :25], 4.0) and np.allclose(blurred[:, 56:], 2.0)  # far from the edge: unchanged
    assert 2.2 < blurred[30, 39] < 3.8 and 2.2 < blurred[30, 40] < 3.8  # across it: smeared
    assert np.all(np.diff(blurred[30]) <= 1e-6)  # a monotone ramp (to float32 rounding), no overshoot


@pytest.fixture(scope="module")
def l_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("suite")
    return make_scene(root / "l", seed=11, room="l", num_views=16, width=200, height=150, rotate_world=True)


def _labels_and_distances(scene: Path):
    mesh = o3d.io.read_triangle_mesh(str(scene / "gt/mesh.ply"))
    labels = np.load(scene / "gt/face_labels.npy")
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    ids = sorted(rec.point3D_ids())
    pts = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3).astype(np.float32)
    ray = o3d.t.geometry.RaycastingScene()
    ray.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    closest = ray.compute_closest_points(o3d.core.Tensor(pts))
    dist = np.linalg.norm(closest["points"].numpy() - pts, axis=1)
    return rec, ids, labels[closest["primitive_ids"].numpy()], dist


@pytest.mark.slow  # generates a scene (COLMAP)
def test_non_convex_scene_passes_the_contract_check(l_scene, capsys):
    assert run_check(l_scene.out_dir) == 0, capsys.readouterr()
    meta = json.loads((l_scene.out_dir / "scene.json").read_text())["synthetic"]
    assert meta["room"] == "l" and meta["trajectory"] == "roam"
    planes = json.loads((l_scene.out_dir / "gt/planes.json").read_text())
    assert len(planes["wall_segments"]) == 6 and len(planes["wall_directions_deg"]) == 2  # an L: two directions
    assert l_scene.num_points3D > 0


@pytest.mark.slow  # generates a scene (COLMAP)
def test_sfm_thinning_per_class_and_heavy_tailed_offsets(l_scene):
    rec, ids, labels, dist = _labels_and_distances(l_scene.out_dir)
    assert np.median(dist) < 0.02  # the clean triangulation lies on the surface
    point_labels = dict(zip(ids, labels.tolist()))
    model = SfmErrorModel(keep_floor=0.0, keep_other=0.5, outlier_fraction=1.0, outlier_scale=0.05, outlier_dof=1.5,
                          outlier_max=1.0)
    before = {c: int((labels == c).sum()) for c in range(4)}
    copy = pycolmap.Reconstruction(rec)
    record = degrade_sfm(copy, point_labels, model, np.random.default_rng(0))
    assert record["dropped"].get(2, 0) == before[2] > 0  # every floor point gone
    kept_other = before[0] - record["dropped"].get(0, 0)
    assert 0.2 * before[0] <= kept_other <= 0.8 * before[0]
    assert all(record["dropped"].get(c, 0) == 0 for c in (1, 3))
    assert copy.num_points3D() == sum(before.values()) - sum(record["dropped"].values())
    assert len(record["outliers"]) == copy.num_points3D()
    for pid, offset in record["outliers"].items():  # moved along the ray from the first observing camera
        point = copy.points3D[pid]
        first = min(point.track.elements, key=lambda el: el.image_id)
        centre = copy.images[first.image_id].projection_center()
        old, new = rec.points3D[pid].xyz, point.xyz
        assert np.linalg.norm(new - old) == pytest.approx(abs(offset), abs=1e-9)
        direction = (old - centre) / np.linalg.norm(old - centre)
        assert abs(np.dot(new - old, direction)) == pytest.approx(abs(offset), abs=1e-9)
    offsets = np.abs(np.array(list(record["outliers"].values())))
    assert offsets.max() <= 1.0
    # many draws of the offset model: a Student-t tail, heavier than a normal of the same median
    big = SfmErrorModel(outlier_fraction=1.0, outlier_scale=0.05, outlier_dof=1.5, outlier_max=10.0)
    samples = []
    for seed in range(40):
        r = degrade_sfm(pycolmap.Reconstruction(rec), point_labels, big, np.random.default_rng(seed))
        samples += list(r["outliers"].values())
    samples = np.abs(np.array(samples))
    median = np.median(samples)
    assert 0.03 < median < 0.06  # |t_1.5| has a median of about 0.8
    assert np.mean(samples > 6 * median) > 0.02  # a normal: 1e-8 beyond 6 of its medians


@pytest.mark.slow  # generates a scene (COLMAP)
def test_suite_scene_is_deterministic_and_its_sfm_errors_recorded(tmp_path):
    entry = next(s for s in CPU_SCENES if s.name == "ho-l-close")
    kwargs = {**entry.make_scene_kwargs("cpu"), "num_views": 10, "width": 200, "height": 150}
    a = make_scene(tmp_path / "a", **kwargs)
    b = make_scene(tmp_path / "b", **kwargs)
    files = sorted(p.relative_to(a.out_dir) for p in a.out_dir.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b.out_dir) for p in b.out_dir.rglob("*") if p.is_file())
    for rel in files:
        assert (a.out_dir / rel).read_bytes() == (b.out_dir / rel).read_bytes(), rel
    meta = json.loads((a.out_dir / "scene.json").read_text())
    assert meta["depth_prior"] == "disparity" and meta["synthetic"]["suite"]["held_out"] is True
    assert meta["synthetic"]["trajectory"] == "close" and meta["synthetic"]["sfm_errors"]["keep_ceiling"] == 0.0
    errors = json.loads((a.out_dir / "gt/sfm_errors.json").read_text())
    assert errors["dropped_per_class"].get("ceiling", 0) >= 0 and "outlier_offsets_m" in errors
    assert a.points_per_class.get("ceiling", 0) == 0  # keep_ceiling 0: no ceiling point survives


def test_suite_definition_and_held_out_split():
    scenes = suite_scenes("cpu")
    assert suite_scenes("gpu") == scenes
    assert len(scenes) >= 10 and len({s.name for s in scenes}) == len(scenes)
    held_out = {s.name for s in scenes if s.held_out}
    assert held_out == {"ho-l-close", "ho-two-rooms", "ho-box-24", "ho-urban-b"}  # fixed: never re-drawn
    assert len(held_out) >= len(scenes) / 3
    assert {s.room for s in scenes} >= set(ROOM_SHAPES) and sum(s.kind == "urban" for s in scenes) == 2
    assert all(24 <= s.num_views <= 40 for s in scenes)
    gpu = scenes[0].make_scene_kwargs("gpu")
    assert gpu["preset"] == "full" and gpu["num_views"] == 120
    assert [s.name for s in select(scenes, "urban-a,box-rot")] == ["box-rot", "urban-a"]
    with pytest.raises(ValueError, match="unknown suite scene"):
        select(scenes, "nope")


def test_extra_scenes_are_listed_and_absent_ones_skipped(tmp_path):
    assert extra_scenes(tmp_path / "absent") == [] and extra_scenes(None) == []
    (tmp_path / "kitchen" / "sparse").mkdir(parents=True)
    (tmp_path / "office").mkdir()
    (tmp_path / "office" / "scene.json").write_text("{}")
    (tmp_path / "notes").mkdir()
    found = extra_scenes(tmp_path)
    assert [e.name for e in found] == ["real-kitchen", "real-office"]


def test_make_suite_keeps_existing_scenes(tmp_path, monkeypatch):
    made = []
    monkeypatch.setattr("atlasgs_ns.synth.make_scene.make_scene",
                        lambda target, **kw: made.append((Path(target).name, kw)) or _Summary())
    (tmp_path / "box-rot").mkdir()
    (tmp_path / "box-rot" / "scene.json").write_text("{}")
    make_suite(tmp_path, "cpu", "box-rot,l-room")
    assert [name for name, _ in made] == ["l-room"]
    assert made[0][1]["room"] == "l" and made[0][1]["suite"]["name"] == "l-room"


class _Summary:
    def format(self) -> str:
        return "made"


def test_line_of_sight_is_blocked_by_the_notch():
    assert line_of_sight(np.array([1.0, 3.0]), np.array([3.0, 1.0]), L_SHAPE) is False  # through the reflex corner (2, 2)
    assert line_of_sight(np.array([1.0, 3.0]), np.array([1.0, 0.5]), L_SHAPE) is True
    assert line_of_sight(np.array([0.5, 3.5]), np.array([3.5, 1.5]), L_SHAPE) is False
