"""Structured outputs: semantic TSDF fusion, plane fits, structure.json, floor plan, snapping and
atlasgs-eval-structure (constructed meshes and scenes with known labels and planes)."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from atlasgs_ns.atlanta.frames import PlaneEstimate
from atlasgs_ns.data import contract
from atlasgs_ns.synth.layout import make_room, make_urban_block
from atlasgs_ns.synth.world import WorldTransform
from atlasgs_ns.eval.depth_render import PinholeCamera, render_depth
from atlasgs_ns.fusion import DepthFrame, TriangleMesh, concatenate_meshes, fuse_tsdf, read_mesh, write_mesh
from atlasgs_ns.fusion.primitives import box_mesh, look_at_viewmat
from atlasgs_ns.fusion.tsdf_open3d import open3d_available
from atlasgs_ns.structure_export.planes import FitConfig, fit_wall_segments
from atlasgs_ns.structure_export.snapping import planes_from_structure, snap_to_planes
from atlasgs_ns.structure_export.structure import StructureFileError, build_structure, read_structure

CLASSES = ("other", "wall", "floor", "ceiling")
OTHER, WALL, FLOOR, CEILING = range(4)
needs_open3d = pytest.mark.skipif(not open3d_available(), reason="open3d does not import")
pytestmark = pytest.mark.usefixtures("one_torch_thread")

ROOM = np.array([2.0, 1.5, 1.2])
BOX_LO, BOX_HI = np.array([0.8, 0.5, 0.0]), np.array([1.2, 0.9, 0.4])


def box_room_truth(points: np.ndarray) -> np.ndarray:
    """Class of points on the 2 x 1.5 x 1.2 m room with a box on the floor (nearest surface)."""
    in_box = np.all((points > BOX_LO - 0.02) & (points < BOX_HI + 0.02), axis=1)
    d_floor, d_ceiling = np.abs(points[:, 2]), np.abs(points[:, 2] - ROOM[2])
    d_wall = np.minimum(np.minimum(np.abs(points[:, 0]), np.abs(points[:, 0] - ROOM[0])),
                        np.minimum(np.abs(points[:, 1]), np.abs(points[:, 1] - ROOM[1])))
    labels = np.stack([np.full(len(points), np.inf), d_wall, d_floor, d_ceiling], 1).argmin(1)
    labels[in_box] = OTHER
    return labels


@pytest.fixture(scope="module")
def labelled_frames():
    return {wrong: make_labelled_frames(wrong=wrong) for wrong in (0.0, 0.2)}


def make_labelled_frames(n_views: int = 12, wrong: float = 0.2):
    """Exact depth views of the room, with one-hot labels of which a share `wrong` of the pixels (random, per
    view) carry a wrong class."""
    gt = concatenate_meshes([box_mesh([0, 0, 0], ROOM, cell=0.1, inward=True), box_mesh(BOX_LO, BOX_HI, cell=0.05)])
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    rng = np.random.default_rng(0)
    frames = []
    for a in np.linspace(0, 2 * np.pi, n_views, endpoint=False):
        eye = np.array([1.0, 0.75, 0.8]) + 0.45 * np.array([np.cos(a), 0.7 * np.sin(a), 0])
        target = np.array([1.0, 0.75, 0.3]) + np.array([np.cos(a + 2), np.sin(a + 2), 0])
        cam = PinholeCamera(K, look_at_viewmat(eye, target), 160, 120)
        depth = render_depth(gt, [cam], backend="torch", device="cpu")[0]
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        frame = DepthFrame(depth, K, cam.viewmat)
        pts = np.zeros((120 * 160, 3))
        valid = (depth > 0).reshape(-1)
        pts[valid] = frame.backproject(10.0)
        labels = box_room_truth(pts)
        flip = rng.random(len(labels)) < wrong
        labels[flip] = (labels[flip] + rng.integers(1, 4, flip.sum())) % 4
        frame.semantics = np.eye(4, dtype=np.float32)[labels].reshape(120, 160, 4)
        frames.append(frame)
    return frames


@pytest.mark.parametrize("wrong, expected", [(0.0, 0.99), (0.2, 0.87)])
@pytest.mark.parametrize("backend", [pytest.param("open3d", marks=needs_open3d), "torch"])
def test_fused_labels_recover_the_known_classes(labelled_frames, backend, wrong, expected):
    """Exact labels stay exact; with a fifth of every view's pixels wrong (at random) the fused labels are
    right more often than any single view (80 %): each vertex averages the views that see it."""
    mesh = fuse_tsdf(labelled_frames[wrong], voxel_size=0.02, backend=backend, device="cpu", progress=False)
    assert mesh.vertex_probs is not None and mesh.vertex_probs.shape == (mesh.num_vertices, 4)
    assert np.allclose(mesh.vertex_probs.sum(1), 1.0)
    truth = box_room_truth(mesh.vertices)
    v = mesh.vertices
    # away from class borders (edges of the room and the box), where the truth itself is ambiguous
    margin = 0.06
    far = (np.minimum(v, ROOM - v) > margin).sum(1) >= 2
    far &= ~np.all((v > BOX_LO - margin) & (v < BOX_HI + margin), axis=1) | np.all(
        (v > BOX_LO + margin) & (v < BOX_HI - margin), axis=1)
    assert far.sum() > 1000
    accuracy = (mesh.vertex_labels[far] == truth[far]).mean()
    assert accuracy > expected, f"{backend}: {accuracy:.3f} of the vertices carry their class"


def test_fusion_without_semantics_gives_no_probabilities(labelled_frames):
    frames = [DepthFrame(f.depth, f.K, f.viewmat) for f in labelled_frames[0.0][:2]]
    assert fuse_tsdf(frames, voxel_size=0.05, backend="torch", device="cpu", progress=False).vertex_probs is None
    with pytest.raises(ValueError, match="semantics must be"):
        DepthFrame(frames[0].depth, frames[0].K, frames[0].viewmat, semantics=np.zeros((3, 3, 4)))


def test_semantic_ply_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    probs = rng.dirichlet(np.ones(4), 5)
    mesh = TriangleMesh(rng.random((5, 3)), [[0, 1, 2], [2, 3, 4]], rng.random((5, 3)), probs)
    path = write_mesh(tmp_path / "m.ply", mesh, class_names=CLASSES)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "property uchar label" in header and all(f"property float prob_{c}" in header for c in CLASSES)
    back = read_mesh(path)
    assert np.allclose(back.vertex_probs, probs, atol=1e-6)
    assert np.array_equal(back.vertex_labels, probs.argmax(1))
    assert np.allclose(back.vertex_colors, mesh.vertex_colors, atol=1 / 255)
    selected = back.select_faces(np.array([False, True]))  # probabilities follow the kept vertices
    assert np.allclose(selected.vertex_probs, probs[2:], atol=1e-6)
    with pytest.raises(ValueError, match="class names"):
        write_mesh(tmp_path / "n.ply", mesh, class_names=CLASSES[:3])


def labelled_room(seed: int = 3, world: WorldTransform = WorldTransform.identity(), noise: float = 0.0):
    """A generator room (oblique outline, furniture) as a mesh with one-hot vertex labels, in `world`."""
    geo = make_room(np.random.default_rng(seed), max_edge=0.1)
    labels = np.zeros(len(geo.vertices), int)
    labels[geo.triangles.ravel()] = np.repeat(geo.face_labels, 3)
    vertices = world.apply(geo.vertices)
    if noise:
        vertices = vertices + np.random.default_rng(seed).normal(0, noise, vertices.shape)
    mesh = TriangleMesh(vertices, geo.triangles, None, np.eye(4)[labels])
    planes = PlaneEstimate(world.up, -float(world.up @ world.translation),
                           geo.ceiling_height + float(world.up @ world.translation), source="test")
    return geo, mesh, planes


def true_walls(geo, world):
    polygon = geo.floor_polygon
    out = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        edge = (b - a) / np.linalg.norm(b - a)
        n = world.rotation @ np.array([-edge[1], edge[0], 0.0])
        p = world.apply(np.array([[a[0], a[1], 0.0]]))[0]
        out.append((n, -float(n @ p), float(np.linalg.norm(b - a))))
    return out


@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_wall_segments_of_a_rotated_room(noise):
    world = WorldTransform.random(np.random.default_rng(7))
    geo, mesh, planes = labelled_room(world=world, noise=noise)
    centre = world.apply(np.array([[0.0, 0.0, 1.5]]))
    segments = fit_wall_segments(mesh, world.up, centre[0], FitConfig())
    truth = true_walls(geo, world)
    assert len(segments) == len(truth)
    for n, d, length in truth:
        seg = max(segments, key=lambda s: s.normal @ n)
        assert math.degrees(math.acos(min(1.0, seg.normal @ n))) < (0.05 if noise == 0 else 0.5)
        middle = seg.endpoints(0.0, world.up).mean(0)  # the fitted plane where the wall is (not at the origin, metres
        assert abs(middle @ n + d) < 0.002  # away, where a 0.05 deg turn alone moves it by 2.6 mm)
        assert abs(seg.length - length) < 0.15  # the ends are the 0.5 / 99.5 % of the inlier faces
        assert seg.rms == pytest.approx(noise / math.sqrt(3), abs=0.001)  # of face centroids: 3-vertex means
        assert seg.inlier_area == pytest.approx(length * geo.ceiling_height, rel=0.12)


def _wall_grid(relief: float, depth_noise: float = 0.0, step: float = 0.01, width: float = 3.0,
               height: float = 2.5, seed: int = 0) -> TriangleMesh:
    """A wall-labelled wall in the plane x = 0 (y in [0, width], z in [0, height]) tessellated at `step`,
    every other vertex pushed out by `relief` (a checkerboard: every triangle tilted 55 deg off the wall at
    relief = step) and every vertex moved along x by uniform noise of +-depth_noise."""
    ny, nz = int(round(width / step)) + 1, int(round(height / step)) + 1
    j, k = np.meshgrid(np.arange(ny), np.arange(nz), indexing="ij")
    x = relief * ((j + k) % 2) + np.random.default_rng(seed).uniform(-depth_noise, depth_noise, j.shape)
    vertices = np.stack([x, j * step, k * step], -1).reshape(-1, 3)
    idx = (j * nz + k)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([idx, idx + nz, idx + 1], 1), np.stack([idx + 1, idx + nz, idx + nz + 1], 1)])
    return TriangleMesh(vertices, faces, None, np.tile([0.0, 1.0, 0.0, 0.0], (len(vertices), 1)))


def test_a_wall_of_tilted_triangles_is_found_from_its_pooled_surface():
    """A flat wall whose every TSDF-like triangle is tilted 55 deg (1 cm checkerboard relief): the triangles
    alone fail the fit's vertical / same-orientation tests, the cells' surface normals pass them."""
    from atlasgs_ns.structure_export.planes import Faces, faces_of, pool_faces

    mesh = _wall_grid(relief=0.01)
    raw = faces_of(mesh)
    assert np.all(np.abs(raw.normals[:, 0]) < 0.6)  # no triangle within 50 deg of the wall's normal
    inside, up = np.array([1.0, 1.5, 1.2]), np.array([0.0, 0.0, 1.0])
    unpooled = Faces(raw.labels, raw.normals, raw.areas, raw.centroids, cell=FitConfig().cell)  # marked as pooled
    assert fit_wall_segments(unpooled, up, inside, FitConfig()) == []
    cells = pool_faces(mesh, FitConfig())
    assert len(cells.areas) < len(raw.areas) and cells.areas.sum() == pytest.approx(raw.areas.sum())
    segments = fit_wall_segments(mesh, up, inside, FitConfig())
    assert len(segments) == 1
    wall = segments[0]
    assert wall.normal[0] > math.cos(math.radians(0.5)) and abs(wall.offset + 0.005) < 0.002  # mid-relief, into the room
    assert wall.length == pytest.approx(3.0, abs=0.1) and wall.inlier_area == pytest.approx(raw.areas.sum(), rel=0.1)


def test_a_thick_wall_is_fitted_through_its_middle():
    """Wall faces spread uniformly over +-5 cm (thicker than the 3 cm inlier band): its layers join into one
    segment whose plane runs through the middle of the slab."""
    mesh = _wall_grid(relief=0.0, depth_noise=0.05, step=0.02, seed=1)
    segments = fit_wall_segments(mesh, np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.5, 1.2]), FitConfig())
    assert len(segments) == 1
    assert abs(segments[0].offset) < 0.01 and segments[0].normal[0] > math.cos(math.radians(1.0))


def _wall_with_slanted_strip(slant_deg: float, strip: float, seed: int = 0) -> TriangleMesh:
    """The 4 m wall x = 0 of _wall_grid plus a strip `strip` wide (from y = 0.5) of its surface reconstructed
    `slant_deg` off it: from 8.5 cm in front of the wall back towards it (a rough facade's slanted slab)."""
    wall = _wall_grid(relief=0.0, depth_noise=0.01, step=0.02, width=4.0, seed=seed)
    layer = _wall_grid(relief=0.0, depth_noise=0.01, step=0.02, width=strip, seed=seed + 1)
    v = layer.vertices.copy()
    v[:, 0] += 0.085 - math.tan(math.radians(slant_deg)) * v[:, 1]
    v[:, 1] += 0.5
    return concatenate_meshes([wall, TriangleMesh(v, layer.faces, None, layer.vertex_probs)])


@pytest.mark.parametrize("slant_deg, strip", [(6.0, 0.8), (10.0, 0.5)])
def test_a_slanted_strip_of_a_wall_is_no_wall_of_its_own(slant_deg, strip):
    """The strip's part beyond the inlier band is too slanted to join the wall as a layer; left in the pool it
    became a second, slanted segment on the same wall (urban-small: one beside a 2.3 m facade, matched instead
    of it). Taken out with the wall's slab, the wall is one segment and keeps its direction."""
    up, inside = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.5, 1.2])
    mesh = _wall_with_slanted_strip(slant_deg, strip)
    segments = fit_wall_segments(mesh, up, inside, FitConfig())
    assert len(segments) == 1
    assert segments[0].normal[0] > math.cos(math.radians(0.5)) and abs(segments[0].offset) < 0.01
    assert segments[0].length == pytest.approx(4.0, abs=0.1)
    alone = fit_wall_segments(mesh, up, inside, replace(FitConfig(), consume_band=1.0))  # the band only
    assert len(alone) == 2 and min(abs(s.normal[0]) for s in alone) < math.cos(math.radians(slant_deg - 1.0))


@pytest.mark.parametrize("backend", ["numpy", "open3d"])
def test_the_wall_fit_runs_on_either_ransac_backend(backend, monkeypatch):
    """FitConfig.ransac_backend reaches every RANSAC of the fit (the GPU machine has no open3d: numpy there), and
    either backend finds the clean wall."""
    import atlasgs_ns.structure_export.planes as planes

    if backend == "open3d" and not open3d_available():
        pytest.skip("open3d is not installed")
    used = []
    original = planes.fit_plane_ransac

    def recording(*args, **kwargs):
        fit = original(*args, **kwargs)
        used.append(fit.backend)
        return fit

    monkeypatch.setattr(planes, "fit_plane_ransac", recording)
    up, inside = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.5, 1.2])
    segments = fit_wall_segments(_wall_with_slanted_strip(6.0, 0.8), up, inside, replace(FitConfig(), ransac_backend=backend))
    assert used and set(used) == {backend}
    assert len(segments) == 1 and segments[0].normal[0] > math.cos(math.radians(0.5))


def test_a_segment_on_a_diagonal_slice_of_a_thick_wall_gets_the_wall_direction():
    """A wall 12 cm thick (cells spread over four inlier bands, all facing it) whose segment came from a slice
    crossing it 1.5 deg off (what RANSAC's band can take from a thick facade): the refit to the slab, its ends
    left out, turns the segment onto the wall; its offset stays the members'."""
    from atlasgs_ns.structure_export.planes import WallSegment, _refined_direction, _segment

    rng = np.random.default_rng(0)
    y, z = rng.uniform(0, 4, 20000), rng.uniform(0, 2.5, 20000)
    points = np.stack([rng.uniform(-0.06, 0.06, 20000), y, z], 1)
    weights, normals = np.full(20000, 1e-3), np.tile([1.0, 0.0, 0.0], (20000, 1))
    up, inside = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.5, 1.2])
    slant = math.radians(1.5)
    members = np.nonzero(np.abs(points[:, 0] - math.tan(slant) * (points[:, 1] - 2.0)) <= 0.03)[0]
    seg = _segment(points[members], weights[members], up, inside)
    assert math.degrees(math.acos(seg.normal[0])) > 1.0
    config = FitConfig()
    cos_face = math.cos(math.radians(config.max_face_angle_deg))
    refit = _refined_direction(seg, members, points, weights, normals, up, cos_face, config)
    assert isinstance(refit, WallSegment)
    assert math.degrees(math.acos(min(1.0, refit.normal[0]))) < 0.3
    assert refit.offset == pytest.approx(-float(refit.normal @ points[members].mean(0)), abs=1e-6)
    assert refit.length == pytest.approx(seg.length, abs=0.05)
    short = replace(seg, t_range=(seg.t_range[0], seg.t_range[0] + 2 * config.gap))  # nothing left between the gaps
    assert _refined_direction(short, members, points, weights, normals, up, cos_face, config) is short


@pytest.mark.parametrize("gap, segments", [(0.12, 1), (0.3, 2)])
def test_a_small_parallel_sheet_near_a_wall_is_a_layer_of_it(gap, segments):
    """A 0.8 x 1 m sheet of wall faces `gap` in front of a 4 m wall (a TSDF's second sheet beside a thick wall:
    every 600-step small-scene export had such ghosts 9 to 15 cm from its walls, drawn as doubled walls in the
    floor plan) joins the wall; 30 cm away it stays a wall of its own."""
    up, inside = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.5, 1.2])
    wall = _wall_grid(relief=0.0, depth_noise=0.005, step=0.02, width=4.0)
    sheet = _wall_grid(relief=0.0, depth_noise=0.005, step=0.02, width=0.8, height=1.0, seed=1)
    v = sheet.vertices + np.array([gap, 1.5, 0.5])
    mesh = concatenate_meshes([wall, TriangleMesh(v, sheet.faces, None, sheet.vertex_probs)])
    found = fit_wall_segments(mesh, up, inside, FitConfig())
    assert len(found) == segments
    assert found[0].normal[0] > math.cos(math.radians(1.0))
    assert abs(found[0].offset) < 0.02  # a joined sheet pulls the wall by its share of the area (about 10 %)
    assert found[0].length == pytest.approx(4.0, abs=0.1)


def test_wall_directions_keep_close_buildings_apart_and_parallel_walls_together():
    """Parallel walls within the merge angle share a direction (area-weighted azimuth); walls 5 deg apart
    (two buildings at their own yaws) keep their own; support sums to 1."""
    from atlasgs_ns.structure_export.planes import WallSegment
    from atlasgs_ns.structure_export.structure import wall_directions_record

    up = np.array([0.0, 0.0, 1.0])

    def wall(azimuth_deg: float, area: float) -> WallSegment:
        a = math.radians(azimuth_deg)
        return WallSegment(normal=np.array([math.cos(a), math.sin(a), 0.0]), offset=0.0, inlier_area=area, rms=0.0,
                           num_cells=1)

    records = wall_directions_record([wall(10.0, 3.0), wall(190.8, 1.0), wall(15.0, 2.0), wall(100.0, 1.0)], up,
                                     square_deg=0.0)
    azimuths = [r["azimuth_deg"] for r in records]
    assert len(records) == 3 and [r["segments"] for r in records] == [2, 1, 1]
    assert azimuths[0] == pytest.approx(10.2, abs=0.05)  # (3 x 10 + 1 x 10.8) / 4
    assert sorted(azimuths[1:]) == pytest.approx([15.0, 100.0], abs=1e-6)
    assert sum(r["support"] for r in records) == pytest.approx(1.0)
    assert len(wall_directions_record([wall(10.0, 1.0), wall(15.0, 1.0)], up, merge_deg=6.0)) == 1


def test_weak_wall_direction_is_squared_to_a_stronger_one_of_its_group():
    """A 2 m^2 side fitted 4 deg off square to a 40 m^2 facade of its building is set square to it; a chamfer 39 deg
    off square, a side with a quarter-or-more of the facade's area, and a weak side of another building keep their
    own azimuths; square_deg = 0 keeps every azimuth."""
    from atlasgs_ns.structure_export.planes import WallSegment
    from atlasgs_ns.structure_export.structure import wall_directions_record

    up = np.array([0.0, 0.0, 1.0])

    def wall(azimuth_deg: float, area: float) -> WallSegment:
        a = math.radians(azimuth_deg)
        return WallSegment(normal=np.array([math.cos(a), math.sin(a), 0.0]), offset=0.0, inlier_area=area, rms=0.0,
                           num_cells=1)

    def by_fit(records):
        return {round(r["fitted_azimuth_deg"], 6): r for r in records}

    segments = [wall(30.0, 40.0), wall(124.0, 2.0), wall(81.0, 3.0), wall(50.0, 1.5), wall(144.0, 1.0)]
    groups = np.array([0, 0, 0, 1, 1])
    found = by_fit(wall_directions_record(segments, up, 3.0, groups, 1.0, square_deg=10.0, square_support=4.0))
    assert found[124.0]["azimuth_deg"] == pytest.approx(120.0) and found[124.0]["squared"]
    assert found[81.0]["azimuth_deg"] == pytest.approx(81.0) and not found[81.0]["squared"]  # the chamfer
    assert found[144.0]["azimuth_deg"] == pytest.approx(144.0)  # its group's other wall is not 4x stronger
    assert found[30.0]["azimuth_deg"] == pytest.approx(30.0) and not found[30.0]["squared"]
    close = by_fit(wall_directions_record([wall(30.0, 40.0), wall(124.0, 12.0)], up, square_deg=10.0,
                                          square_support=4.0))
    assert close[124.0]["azimuth_deg"] == pytest.approx(124.0)  # 12 m^2: not 4x weaker, keeps its own
    off = wall_directions_record(segments, up, 3.0, groups, 1.0, square_deg=0.0)
    assert sorted(r["azimuth_deg"] for r in off) == pytest.approx([30.0, 50.0, 81.0, 124.0, 144.0])


def _floor_wall(a: tuple, b: tuple, area: float = 1.0):
    """A wall segment standing on the floor line a -> b (plan points), normal to the left of a -> b."""
    from atlasgs_ns.structure_export.planes import WallSegment

    up = np.array([0.0, 0.0, 1.0])
    a3, b3 = np.array([a[0], a[1], 0.0]), np.array([b[0], b[1], 0.0])
    normal = np.cross(up, (b3 - a3) / np.linalg.norm(b3 - a3))
    along = np.cross(up, normal)  # as fit_wall_segments: gravity x normal
    return WallSegment(normal=normal, offset=-float(normal @ a3), inlier_area=area, rms=0.0, num_cells=1,
                       along=along, t_range=tuple(sorted((float(a3 @ along), float(b3 @ along)))))


def _rotated(points, deg: float, shift=(0.0, 0.0)):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [(c * x - s * y + shift[0], s * x + c * y + shift[1]) for x, y in points]


def test_wall_groups_join_a_rooms_walls_and_keep_buildings_apart():
    """A room's four walls whose ends stop 10 cm short of its corners are one group; a building 3 m away is
    another; two collinear walls 1 m apart along one line are two."""
    from atlasgs_ns.structure_export.structure import wall_groups

    up = np.array([0.0, 0.0, 1.0])
    room = [_floor_wall((0.1, 0.0), (3.9, 0.0)), _floor_wall((4.0, 0.1), (4.0, 2.9)),
            _floor_wall((3.9, 3.0), (0.1, 3.0)), _floor_wall((0.0, 2.9), (0.0, 0.1))]
    building = [_floor_wall((7.0, 0.0), (9.0, 0.0)), _floor_wall((9.0, 0.0), (9.0, 2.0))]
    groups = wall_groups(room + building, up, link=0.3)
    assert len(set(groups[:4].tolist())) == 1 and len(set(groups[4:].tolist())) == 1 and groups[0] != groups[4]
    assert len(set(wall_groups([_floor_wall((0, 0), (2, 0)), _floor_wall((3, 0), (5, 0))], up, 0.3).tolist())) == 2
    assert len(set(wall_groups([_floor_wall((0, 0), (2, 0)), _floor_wall((1, -1), (1, 1))], up, 0.0).tolist())) == 1


def test_wall_directions_are_merged_per_building():
    """Two box buildings at yaws 1.8 deg apart keep four directions (merging across buildings needs 1 deg); one
    building whose opposite facades are fitted 1.8 deg apart keeps one per pair; buildings 0.5 deg apart share."""
    from atlasgs_ns.structure_export.structure import wall_directions_record, wall_groups

    up = np.array([0.0, 0.0, 1.0])
    square = [(0, 0), (4, 0), (4, 4), (0, 4)]

    def box(deg: float, shift: tuple, skew: float = 0.0) -> list:
        c = _rotated(square, deg, shift)
        far = _rotated([(4, 4), (0, 4)], deg + skew, shift)  # the far facade fitted `skew` deg off
        return [_floor_wall(c[0], c[1]), _floor_wall(c[1], c[2]), _floor_wall(far[0], far[1]), _floor_wall(c[3], c[0])]

    def azimuths(segments) -> list:
        groups = wall_groups(segments, up, 0.3)
        records = wall_directions_record(segments, up, 3.0, groups, 1.0)
        return sorted(r["azimuth_deg"] for r in records), len(set(groups.tolist()))

    found, num_groups = azimuths(box(10.0, (0, 0)) + box(11.8, (10, 0)))
    assert num_groups == 2 and found == pytest.approx([10.0, 11.8, 100.0, 101.8], abs=1e-6)
    found, num_groups = azimuths(box(10.0, (0, 0), skew=1.8))
    assert num_groups == 1 and found == pytest.approx([10.0, 100.9], abs=1e-6)  # the pair's mean
    found, _ = azimuths(box(10.0, (0, 0)) + box(10.5, (10, 0)))
    assert found == pytest.approx([10.25, 100.25], abs=1e-3)


def test_fit_thresholds_follow_the_voxel():
    fit = FitConfig().for_voxel(0.03)
    assert (fit.distance, fit.cell, fit.gap, fit.merge_distance) == pytest.approx((0.09, 0.09, 0.9, 0.6))
    assert fit.min_area == pytest.approx(1.8) and fit.max_wall_tilt_deg == FitConfig().max_wall_tilt_deg
    assert FitConfig().for_voxel(0.01) == FitConfig()


def test_structure_json_content_and_schema(tmp_path):
    world = WorldTransform.random(np.random.default_rng(11))
    geo, mesh, planes = labelled_room(world=world)
    cams = world.apply(np.array([[0.0, 0.0, 1.4], [0.5, 0.3, 1.5]]))
    s = build_structure(mesh, planes, cams, CLASSES)
    assert s["gravity"] == pytest.approx(world.up.tolist())
    assert s["floor"]["height"] == pytest.approx(float(world.up @ world.translation))
    assert s["room_height_m"] == pytest.approx(geo.ceiling_height)
    assert s["mesh_planes"]["floor"]["rms_m"] < 1e-6
    found = sorted(d["azimuth_deg"] for d in s["wall_directions"])
    assert len(found) == len(geo.wall_directions_deg)
    assert abs(sum(d["support"] for d in s["wall_directions"]) - 1.0) < 0.02
    # the fit record names the wall fit's settings, the direction refit's bands included
    default = FitConfig()
    assert (s["fit"]["direction_band"], s["fit"]["direction_trim"]) == (default.direction_band, default.direction_trim)
    assert (s["fit"]["distance_m"], s["fit"]["consume_band"]) == (default.distance, default.consume_band)
    assert (s["fit"]["square_deg"], s["fit"]["square_support"]) == (default.square_deg, default.square_support)
    assert all(isinstance(d["squared"], bool) and 0.0 <= d["fitted_azimuth_deg"] < 180.0 for d in s["wall_directions"])
    # floor outline: the room's outline (area of the polygon, up to the raster's half cell)
    poly = geo.floor_polygon
    area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    assert s["floor_outline_area_m2"] == pytest.approx(area, rel=0.03)
    # camera path in plan coordinates: back to the world through the plan frame
    f = {k: np.array(v) for k, v in s["plan_frame"].items()}
    xy = np.array(s["camera_path_plan"])
    back = f["origin"] + xy[:, :1] * f["x_axis"] + xy[:, 1:] * f["y_axis"]
    assert np.allclose(back - (back @ f["up"])[:, None] * f["up"], cams - (cams @ f["up"])[:, None] * f["up"])
    path = tmp_path / "structure.json"
    path.write_text(json.dumps(s))
    assert read_structure(path)["wall_segments"] == s["wall_segments"]
    for broken, message in ((dict(s, format="x"), "format"), ({k: v for k, v in s.items() if k != "gravity"}, "gravity"),
                            (dict(s, wall_segments=[{"normal": [1, 0, 0]}]), r"wall_segments\[0\] lacks"),
                            (dict(s, gravity=[0, 1]), "3 numbers"), (dict(s, version=99), "newer")):
        path.write_text(json.dumps(broken))
        with pytest.raises(StructureFileError, match=message) as err:
            read_structure(path)
        assert str(path) in str(err.value)
    path.write_text("{not json")
    with pytest.raises(StructureFileError, match="not readable as JSON"):
        read_structure(path)
    with pytest.raises(StructureFileError, match="not found"):
        read_structure(tmp_path / "absent.json")


def test_structure_needs_gravity_and_labels():
    from atlasgs_ns.structure_export.structure import StructureError

    _, mesh, planes = labelled_room()
    with pytest.raises(StructureError, match="no valid gravity"):
        build_structure(mesh, PlaneEstimate(None, None, None), np.zeros((1, 3)), CLASSES)
    with pytest.raises(StructureError, match="no class probabilities"):
        build_structure(TriangleMesh(mesh.vertices, mesh.faces), planes, np.zeros((1, 3)), CLASSES)


def test_snapping_moves_only_near_vertices_of_the_planes_class():
    _, clean, planes = labelled_room()
    _, mesh, _ = labelled_room(noise=0.01)
    s = build_structure(mesh, planes, np.array([[0.0, 0.0, 1.5]]), CLASSES)
    snap_planes = planes_from_structure(s)
    assert len(snap_planes) == len(s["wall_segments"]) + 2
    snapped, report = snap_to_planes(mesh, snap_planes, tolerance=0.02)
    shift = np.linalg.norm(snapped.vertices - mesh.vertices, axis=1)
    moved = shift > 0
    assert report["moved"] == moved.sum() and report["max_shift_m"] <= 0.02 + 1e-9
    assert report["mean_shift_m"] == pytest.approx(shift[moved].mean())
    assert 0.5 < report["moved_share"] < 0.95  # noise of 1 cm: most vertices lie within 2 cm of their plane
    labels = mesh.vertex_labels
    assert not moved[labels == OTHER].any()  # furniture is never flattened onto a wall or the floor
    # every moved vertex now lies on one of the planes
    on_plane = np.min(np.stack([np.abs(snapped.vertices[moved] @ p.normal + p.offset) for p in snap_planes]), 0)
    assert on_plane.max() < 1e-9
    # and the snapped floor is flatter than the noisy one
    floor = labels == FLOOR
    assert np.std(snapped.vertices[floor, 2]) < 0.6 * np.std(mesh.vertices[floor, 2])
    assert report["moved_per_class"]["floor"] > 0 and report["moved_per_class"]["wall"] > 0
    with pytest.raises(ValueError, match="tolerance"):
        snap_to_planes(mesh, snap_planes, 0.0)


def test_floorplan_files_are_written_atomically(tmp_path):
    from atlasgs_ns.structure_export.floorplan import write_floorplan

    _, mesh, planes = labelled_room()
    s = build_structure(mesh, planes, np.array([[0.0, 0.0, 1.5], [1.0, 0.5, 1.5]]), CLASSES)
    svg, png = write_floorplan(s, tmp_path)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = svg.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    from atlasgs_ns.structure_export.floorplan import _scale_bar_length

    assert [_scale_bar_length(s) for s in (0.4, 5.6, 12.0, 30.0)] == [0.1, 1.0, 2.0, 5.0]  # a fifth, rounded
    assert not list(tmp_path.glob(".*tmp"))
    before = png.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        write_floorplan(s, tmp_path)
    assert png.read_bytes() == before


def test_generator_wall_segments_match_the_walls_of_its_mesh(tmp_path):
    from atlasgs_ns.synth.writer import planes_record, write_gt_mesh
    from atlasgs_ns.eval.structure_truth import read_structure_truth, walls_from_mesh

    world = WorldTransform.random(np.random.default_rng(5))
    geo = make_room(np.random.default_rng(2))
    (tmp_path / "gt").mkdir()
    write_gt_mesh(tmp_path / "gt", geo, world)
    record = planes_record(geo, world)
    (tmp_path / "gt" / "planes.json").write_text(json.dumps(record))
    truth = read_structure_truth(tmp_path)
    assert truth.walls_source == "gt/planes.json" and len(truth.walls) == len(geo.floor_polygon)
    recovered = walls_from_mesh(tmp_path, truth.gravity, truth.floor_offset)
    assert len(recovered) == len(truth.walls)
    for wall in truth.walls:
        twin = max(recovered, key=lambda w: w.normal @ wall.normal)
        assert twin.normal @ wall.normal > 1 - 1e-6 and abs(twin.offset - wall.offset) < 1e-4
        assert abs(twin.length - wall.length) < 1e-4 and np.linalg.norm(twin.midpoint - wall.midpoint) < 1e-4


def test_generator_facades_are_the_wall_faces_of_its_city_block(tmp_path):
    """Urban gt: one wall segment per facade of every building, tagged with its building, its normal out into the
    street, and together they hold exactly the block's wall faces."""
    from atlasgs_ns.synth.writer import planes_record, write_gt_mesh
    from atlasgs_ns.eval.structure_truth import read_structure_truth
    from atlasgs_ns.structure_export.structure import point_segment_distance

    world = WorldTransform.random(np.random.default_rng(3))
    geo = make_urban_block(np.random.default_rng(4), max_edge=0.5)
    (tmp_path / "gt").mkdir()
    write_gt_mesh(tmp_path / "gt", geo, world)
    record = planes_record(geo, world)
    (tmp_path / "gt" / "planes.json").write_text(json.dumps(record))
    truth = read_structure_truth(tmp_path)
    assert geo.building_count == 6 and {w.group for w in truth.walls} == set(range(6))
    assert len(truth.walls) == sum(len(f) for f in geo.obstacles[:6])
    up = truth.gravity
    for b in range(6):  # out of the building: its own footprint lies behind every facade
        walls = [w for w in truth.walls if w.group == b]
        centre = np.mean([w.midpoint for w in walls], axis=0)
        assert all(w.normal @ centre + w.offset < -0.5 for w in walls)
    mesh, labels = read_mesh(tmp_path / "gt" / "mesh.ply"), np.load(tmp_path / "gt" / "face_labels.npy")
    centroids = mesh.vertices[mesh.faces[labels == 1]].mean(1)
    flat = lambda p: p - (p @ up) * up  # noqa: E731
    on_a_facade = [min(abs(w.normal @ c + w.offset) + point_segment_distance(flat(c), *map(flat, w.endpoints))
                       for w in truth.walls) for c in centroids]
    assert max(on_a_facade) < 1e-6
    facade_area = sum(w.length * r["height"] for w, r in zip(truth.walls, record["wall_segments"]))
    assert facade_area == pytest.approx(mesh.face_areas()[labels == 1].sum(), rel=1e-6)
    true_dirs = {round(math.degrees(math.atan2(*w.normal[:2][::-1])) % 180, 2) for w in truth.walls}
    assert len(true_dirs) == len(record["wall_normals"])  # one true direction per facade direction


# ---------------------------------------------------------------------------------------- evaluation

def _box_scene(make_tiny_scene) -> Path:
    """The tiny scene's box room (walls x, y = +-2, floor 0, ceiling 2.5, cabinet) with structure truth."""
    from scene_factory import CABINET_MAX, CABINET_MIN, ROOM_MAX, ROOM_MIN

    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    gt = scene / "gt"
    (gt / "semantics").mkdir(parents=True)
    for f in (scene / "semantics").iterdir():  # the tiny scene's labels are exact: they are the truth too
        (gt / "semantics" / f.name).write_bytes(f.read_bytes())
    room = box_mesh(ROOM_MIN, ROOM_MAX, cell=0.25, inward=True)
    normals = room.face_normals()
    labels = np.where(normals[:, 2] > 0.5, FLOOR, np.where(normals[:, 2] < -0.5, CEILING, WALL))
    cabinet = box_mesh(CABINET_MIN, CABINET_MAX, cell=0.1)
    centre = cabinet.vertices[cabinet.faces].mean(1)  # drop its back and bottom: they lie on the wall and floor
    cabinet = cabinet.select_faces((centre[:, 1] < ROOM_MAX[1] - 1e-6) & (centre[:, 2] > 1e-6))
    mesh = concatenate_meshes([room, cabinet])
    write_mesh(gt / "mesh.ply", mesh)
    np.save(gt / "face_labels.npy", np.concatenate([labels, np.zeros(cabinet.num_faces, int)]).astype(np.uint8))
    (gt / "planes.json").write_text(json.dumps({
        "gravity": [0, 0, 1], "floor_offset": 0.0, "ceiling_offset": 2.5,
        "wall_normals": [[1.0, 0, 0], [0, 1.0, 0]]}))
    return scene


def _export_of(mesh: TriangleMesh, labels: np.ndarray, planes: PlaneEstimate, out: Path) -> Path:
    vertex_labels = np.zeros(mesh.num_vertices, int)
    vertex_labels[mesh.faces.ravel()] = np.repeat(labels, 3)
    semantic = TriangleMesh(mesh.vertices, mesh.faces, None, np.eye(4)[vertex_labels])
    out.mkdir(parents=True, exist_ok=True)
    s = build_structure(semantic, planes, np.array([[0.0, 0.0, 1.2]]), CLASSES)
    (out / "structure.json").write_text(json.dumps(s))
    write_mesh(out / "mesh.ply", semantic, overwrite=True, class_names=CLASSES)
    return out


def test_eval_structure_scores_known_errors(make_tiny_scene, tmp_path):
    from atlasgs_ns.eval.eval_structure import evaluate_structure

    scene = _box_scene(make_tiny_scene)
    gt = read_mesh(scene / "gt" / "mesh.ply")
    labels = np.load(scene / "gt" / "face_labels.npy")
    exact = evaluate_structure(_export_of(gt, labels, PlaneEstimate(np.array([0, 0, 1.0]), 0.0, 2.5), tmp_path / "a"),
                               scene)
    assert exact["gravity_error_deg"] < 1e-6 and abs(exact["floor_height_error_m"]) < 1e-9
    assert exact["wall_segment_error"]["matched"] == 4 and exact["wall_segment_error"]["max_abs_offset_m"] < 1e-6
    assert all(d["error_deg"] < 1e-6 for d in exact["wall_directions"])
    assert all(v == pytest.approx(100.0) for v in exact["labels_3d"]["accuracy_pct"].values())
    assert exact["labels_in_views"]["pseudo_labels_pct"]["floor"] == pytest.approx(100.0)
    assert exact["labels_in_views"]["mesh_labels_pct"]["wall"] > 95.0
    # tilt gravity by 0.5 deg, raise the floor by 1.5 cm, lower the ceiling by 1 cm, move the x = 2 wall in
    # by 3 cm, and call the floor "other": each shows up in its own metric
    tilt = math.radians(0.5)
    g = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    moved = gt.vertices.copy()
    moved[np.isclose(moved[:, 0], 2.0) & ~np.isin(np.arange(len(moved)), gt.faces[labels != WALL].ravel())] -= [0.03, 0, 0]
    wrong = np.where(labels == FLOOR, OTHER, labels)
    run = _export_of(TriangleMesh(moved, gt.faces), wrong, PlaneEstimate(g, -0.015, 2.49), tmp_path / "b")
    m = evaluate_structure(run, scene)
    assert m["gravity_error_deg"] == pytest.approx(0.5, abs=1e-6)
    assert m["floor_height_error_m"] == pytest.approx(0.015, abs=2e-3)  # at the mean camera (0.5 deg tilt)
    assert m["ceiling_height_error_m"] == pytest.approx(-0.01, abs=2e-3)
    x_wall = [w for w in m["walls"] if w["pred_index"] is not None and
              abs(json.loads((run / "structure.json").read_text())["wall_segments"][w["pred_index"]]["normal"][0]) > 0.9]
    assert sorted(round(w["offset_error_m"], 3) for w in x_wall) == [0.0, 0.03]
    assert m["labels_3d"]["accuracy_pct"]["floor"] == pytest.approx(0.0)


def _write_true_depth(scene: Path) -> None:
    """gt/depth/<stem>.npy: z-depth of the true mesh at the label maps' size, as the generator writes it."""
    import open3d as o3d

    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.eval.eval_structure import _sparse_rays

    gt = read_mesh(scene / "gt" / "mesh.ply")
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.faces.astype(np.uint32)))
    (scene / "gt" / "depth").mkdir()
    for view in read_colmap_model(scene / "sparse" / "0").views:
        stem = Path(view.name).stem
        hw = contract.peek_map_hw(contract.list_map_files(scene / "gt" / "semantics")[stem])
        t = raycast.cast_rays(o3d.core.Tensor(_sparse_rays(view, hw)))["t_hit"].numpy().reshape(hw)
        np.save(scene / "gt" / "depth" / f"{stem}.npy", np.where(np.isfinite(t), t, 0.0).astype(np.float32))


def test_labels_on_the_surface_leave_out_what_the_geometry_misses(make_tiny_scene, tmp_path):
    """A mesh without the cabinet, everything else labelled right: the rays through the cabinet meet the
    wall and floor behind it, so 'other' fails in the views, but not where the mesh has the true surface;
    a wrong label on the right surface counts in both."""
    from atlasgs_ns.eval.eval_structure import evaluate_structure

    scene = _box_scene(make_tiny_scene)
    _write_true_depth(scene)
    gt = read_mesh(scene / "gt" / "mesh.ply")
    labels = np.load(scene / "gt" / "face_labels.npy")
    planes = PlaneEstimate(np.array([0, 0, 1.0]), 0.0, 2.5)
    exact = evaluate_structure(_export_of(gt, labels, planes, tmp_path / "exact"), scene)["labels_in_views"]
    assert exact["on_surface_pct_of_covered"] > 99.0
    assert exact["mesh_labels_on_surface_pct"]["other"] == pytest.approx(exact["mesh_labels_pct"]["other"], abs=1.0)
    room = labels != OTHER
    no_cabinet = gt.select_faces(room)
    m = evaluate_structure(_export_of(no_cabinet, labels[room], planes, tmp_path / "room"), scene)["labels_in_views"]
    assert m["mesh_labels_pct"]["other"] < 5.0  # every cabinet pixel now shows wall or floor
    assert m["on_surface_pct_of_covered"] < exact["on_surface_pct_of_covered"] - 1.0
    assert m["mesh_labels_on_surface_pct"]["wall"] == pytest.approx(exact["mesh_labels_on_surface_pct"]["wall"], abs=0.5)
    wrong = np.where(labels == FLOOR, OTHER, labels)
    w = evaluate_structure(_export_of(gt, wrong, planes, tmp_path / "wrong"), scene)["labels_in_views"]
    assert w["mesh_labels_on_surface_pct"]["floor"] < 1.0 and w["mesh_labels_pct"]["floor"] < 1.0


def test_eval_structure_counts_the_directions_the_cameras_see(make_tiny_scene, tmp_path):
    """A true direction that no wall of the true mesh has (45 deg) is seen by no camera: it stays in the
    one-to-one match but not among the seen directions; the box's two directions are seen, at most their
    whole wall area (two 4 x 2.5 m walls each)."""
    from atlasgs_ns.eval.eval_structure import SEEN_AREA_M2, evaluate_structure

    scene = _box_scene(make_tiny_scene)
    planes = json.loads((scene / "gt" / "planes.json").read_text())
    planes["wall_normals"].append([math.sqrt(0.5), math.sqrt(0.5), 0.0])
    (scene / "gt" / "planes.json").write_text(json.dumps(planes))
    gt = read_mesh(scene / "gt" / "mesh.ply")
    labels = np.load(scene / "gt" / "face_labels.npy")
    m = evaluate_structure(_export_of(gt, labels, PlaneEstimate(np.array([0, 0, 1.0]), 0.0, 2.5), tmp_path / "a"), scene)
    seen = [d["seen_area_m2"] for d in m["wall_directions"]]
    assert SEEN_AREA_M2 <= seen[0] <= 20.0 + 1e-6 and SEEN_AREA_M2 <= seen[1] <= 20.0 + 1e-6 and seen[2] == 0.0
    summary = m["wall_direction_error_deg"]
    assert (summary["true"], summary["exported"], summary["seen"], summary["seen_matched"]) == (3, 2, 2, 2)
    assert summary["seen_max"] < 1e-6


def _box_facades(centre, size, yaw_deg, building):
    """The four facades (outward normals) of a box building, as WallTruth."""
    from atlasgs_ns.eval.structure_truth import WallTruth

    c, s_ = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    axes = [np.array([c, s_, 0.0]), np.array([-s_, c, 0.0])]
    walls = []
    for k, half in ((0, size[0] / 2), (1, size[1] / 2)):
        for sign in (1.0, -1.0):
            n = sign * axes[k]
            mid = np.asarray(centre, dtype=np.float64) + half * n
            along = axes[1 - k] * (size[1 - k] / 2)
            walls.append(WallTruth(n, -float(n @ mid), np.stack([mid - along, mid + along]), building))
    return walls


def test_facade_directions_are_scored_per_building():
    """Two buildings 1.5 deg apart; the second's side facades are not reconstructed, and the first has a spurious
    92 deg wall. Over the whole block that spurious direction pairs with the second building's 91.5 deg sides
    (all four recovered); per building the sides count as missed."""
    from atlasgs_ns.eval.eval_structure import (direction_errors_deg, facade_directions, facade_summary, match_walls,
                                                recovered_directions)
    from atlasgs_ns.eval.structure_truth import StructureTruth

    a, b = _box_facades((0, 0, 0), (6, 4), 0.0, 0), _box_facades((12, 0, 0), (6, 4), 1.5, 1)
    up = np.array([0, 0, 1.0])
    truth = StructureTruth(up, 0.0, None, np.stack([a[0].normal, a[2].normal, b[0].normal, b[2].normal]), a + b, "test")
    azimuths = [0.0, 90.0, 1.5, 92.0]  # exported directions: the normals' azimuths
    directions = [{"normal": [math.cos(math.radians(z)), math.sin(math.radians(z)), 0.0]} for z in azimuths]

    def segment(wall, direction_index):
        return {"normal": wall.normal.tolist(), "offset": wall.offset, "endpoints": wall.endpoints.tolist(),
                "length_m": wall.length, "direction_index": direction_index}

    segments = [segment(w, 0 if i < 2 else 1) for i, w in enumerate(a)] + [segment(w, 2) for w in b[:2]]
    structure = {"wall_segments": segments, "wall_directions": directions}
    pred = np.array([d["normal"] for d in directions])
    assert all(e is not None for e in recovered_directions(direction_errors_deg(pred, truth.wall_normals, up)))
    walls = match_walls(structure, truth)
    assert [w["pred_index"] is not None for w in walls] == [True] * 6 + [False] * 2
    units = facade_directions(truth, walls, np.array([5.0] * 6 + [0.5, 0.0]))
    assert [(u["building"], u["walls"]) for u in units] == [(0, [0, 1]), (0, [2, 3]), (1, [4, 5]), (1, [6, 7])]
    assert units[2]["error_deg"] == pytest.approx(0.0, abs=1e-6) and units[3]["error_deg"] is None
    assert units[0]["seen_area_m2"] == 10.0 and units[3]["seen_area_m2"] == 0.5
    summary = facade_summary(units)
    assert (summary["true"], summary["recovered"], summary["seen"], summary["seen_recovered"]) == (4, 3, 3, 3)
    # the second building's segments put into the first building's 0 deg direction: 1.5 deg off, still within 2
    segments[4]["direction_index"] = segments[5]["direction_index"] = 0
    units = facade_directions(truth, match_walls(structure, truth), None)
    assert units[2]["error_deg"] == pytest.approx(1.5, abs=1e-6) and "seen_area_m2" not in units[2]


def test_eval_structure_bad_inputs_are_one_clear_line(make_tiny_scene, tmp_path, capsys):
    from atlasgs_ns.eval.eval_structure import main

    scene = _box_scene(make_tiny_scene)
    gt = read_mesh(scene / "gt" / "mesh.ply")
    run = _export_of(gt, np.load(scene / "gt" / "face_labels.npy"), PlaneEstimate(np.array([0, 0, 1.0]), 0.0, 2.5),
                     tmp_path / "run")
    assert main(["--run-dir", str(run), "--scene", str(scene)]) == 0
    assert "gravity error" in capsys.readouterr().out and (run / "eval_structure.json").is_file()
    assert main(["--run-dir", str(run), "--scene", str(scene)]) == 2  # no silent overwrite
    assert "exists" in capsys.readouterr().err
    bare = make_tiny_scene()
    assert main(["--run-dir", str(run), "--scene", str(bare), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "gt/planes.json: missing; this scene has no structure ground truth" in err and len(err.splitlines()) == 1
    write_mesh(run / "mesh.ply", TriangleMesh(gt.vertices, gt.faces), overwrite=True)  # a plain mesh
    assert main(["--run-dir", str(run), "--scene", str(scene), "--overwrite"]) == 2
    assert "no class probabilities" in capsys.readouterr().err
    (run / "structure.json").unlink()
    assert main(["--run-dir", str(run), "--scene", str(scene), "--overwrite"]) == 2
    assert "structure.json: not found" in capsys.readouterr().err


def test_export_refuses_snapping_without_the_semantic_mesh(tmp_path, capsys):
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    export = ExportAtlasGSMesh(load_config=tmp_path / "config.yml", output_dir=tmp_path / "out",
                               semantic_mesh=False, snap_to_planes=True)
    with pytest.raises(SystemExit) as exit_info:
        export.main()
    assert exit_info.value.code == 2
    assert "--snap-to-planes needs the semantic mesh" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_models_without_plane_indicators_export_plain_meshes():
    from types import SimpleNamespace

    from atlasgs_ns.structure_export.export_step import learned_planes

    splatfacto_like = SimpleNamespace(model=SimpleNamespace(), datamanager=None)
    assert learned_planes(splatfacto_like) is None


def _eval_result(ceiling_m: float, direction_errors: list, mesh_floor_pct: float) -> dict:
    """An atlasgs-eval-structure result with the fields benchmarks/structure_table.py reads."""
    labels = {"other": 99.0, "wall": 99.5, "floor": mesh_floor_pct, "ceiling": 99.2}
    pseudo = {"other": 98.0, "wall": 99.0, "floor": 98.5, "ceiling": 99.0}
    return {
        "gravity_error_deg": 0.2, "floor_height_error_m": -0.003, "floor_mesh_fit_height_error_m": 0.001,
        "ceiling_height_error_m": ceiling_m, "ceiling_mesh_fit_height_error_m": None,
        "wall_directions": [{"error_deg": e} for e in direction_errors],
        "wall_direction_error_deg": {"recovered": sum(e <= 2.0 for e in direction_errors),
                                     "seen": len(direction_errors)},
        "wall_segment_error": {"matched": 5, "true": 5, "exported": 6, "mean_abs_offset_m": 0.021,
                               "max_abs_offset_m": 0.035},
        "labels_in_views": {"mesh_labels_on_surface_pct": labels, "pseudo_labels_on_surface_pct": pseudo,
                            "mesh_labels_pct": {"other": 95.0}, "pseudo_labels_pct": {"other": 96.0}},
    }


def test_structure_table_bolds_the_misses(tmp_path):
    """benchmarks/structure_table.py: one column per result, the cells past the done criteria's targets in bold."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import structure_table

    met = _eval_result(ceiling_m=-0.0179, direction_errors=[1.54, 0.12], mesh_floor_pct=98.6)
    missed = _eval_result(ceiling_m=-0.0233, direction_errors=[0.57, 2.5], mesh_floor_pct=98.2)
    table = structure_table.markdown(["a", "b"], [met, missed]).splitlines()
    assert table[0] == "| metric (target) | a | b |" and len(table) == 2 + 10
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in table[2:]]
    rows = {row[0]: row[1:] for row in cells}
    ceiling = rows["ceiling height error, learned indicators (< 2 cm); mesh's plane"]
    assert ceiling == ["-1.79 cm; -", "**-2.33 cm**; -"]
    assert rows["wall directions recovered (< 2 deg); errors"] == ["2 / 2; 1.54, 0.12", "**1 / 2**; 0.57, **2.50**"]
    assert rows["floor labels on the surface: mesh / pseudo (%)"] == ["98.60 / 98.50", "**98.20 / 98.50**"]
    assert rows["wall segments matched (exported); offset errors (cm)"][0] == "5 / 5 (6); mean 2.1, max 3.5"
    assert rows["other labels, all covered pixels: mesh / pseudo (%)"][0] == "**95.00 / 96.00**"


def test_structure_table_names_a_missing_file(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import structure_table

    assert structure_table.main([f"x={tmp_path / 'none.json'}"]) == 2
    assert "none.json: no such file" in capsys.readouterr().err


def test_the_fit_sample_is_all_faces_of_a_small_mesh_and_a_weighted_sample_of_a_large_one():
    """Up to FitConfig.sample_faces the fits see every face; beyond, that many distinct faces (seeded), whose
    scaled areas add up to the mesh's area."""
    from atlasgs_ns.structure_export.planes import faces_of, fit_sample
    from atlasgs_ns.synth.dense_room import dense_room

    mesh = dense_room(60_000).mesh
    whole = fit_sample(mesh, replace(FitConfig(), sample_faces=mesh.num_faces))
    assert whole.index is None and np.array_equal(whole.areas, faces_of(mesh).areas)
    config = replace(FitConfig(), sample_faces=10_000)
    sample = fit_sample(mesh, config)
    assert len(sample.areas) == 10_000 and len(np.unique(sample.index)) == 10_000
    assert np.all(np.diff(sample.index) > 0) and sample.index.max() < mesh.num_faces
    assert sample.areas.sum() == pytest.approx(mesh.surface_area(), rel=0.02)
    np.testing.assert_allclose(sample.centroids, mesh.vertices[mesh.faces[sample.index]].mean(1))
    assert np.array_equal(fit_sample(mesh, config).index, sample.index)  # seeded
    assert not np.array_equal(fit_sample(mesh, replace(config, seed=1)).index, sample.index)


def _room_structure(faces: int, sample_faces: int = FitConfig.sample_faces) -> dict:
    from atlasgs_ns.synth.dense_room import HEIGHT, dense_room

    room = dense_room(faces)
    planes = PlaneEstimate(room.up, 0.0, HEIGHT, source="test")
    return build_structure(room.mesh, planes, room.centre[None], CLASSES, replace(FitConfig(), sample_faces=sample_faces))


def test_the_structure_of_a_ten_million_face_room_is_that_of_its_million_face_mesh_fitted_whole():
    """The same rotated L-shaped room tessellated into 10 M faces (fitted on the sample) and into 1 M faces fitted
    on every face gives the same structure: the sample stands for the surface."""
    coarse, fine = _room_structure(1_000_000, sample_faces=2_000_000), _room_structure(10_000_000)
    assert fine["fit"]["faces"] > 9_500_000 and fine["fit"]["sampled_faces"] == FitConfig().sample_faces
    assert coarse["fit"]["sampled_faces"] == coarse["fit"]["faces"]
    assert [round(d["azimuth_deg"]) for d in fine["wall_directions"]] == \
        [round(d["azimuth_deg"]) for d in coarse["wall_directions"]]
    for a, b in zip(fine["wall_directions"], coarse["wall_directions"]):
        assert abs(a["azimuth_deg"] - b["azimuth_deg"]) < 0.2
    assert len(fine["wall_segments"]) == len(coarse["wall_segments"]) == 6
    for seg in coarse["wall_segments"]:
        parallel = [s for s in fine["wall_segments"] if np.dot(s["normal"], seg["normal"]) > 0.999]
        match = min(parallel, key=lambda s: abs(s["offset"] - seg["offset"]))
        assert abs(match["offset"] - seg["offset"]) < 0.005 and abs(match["length_m"] - seg["length_m"]) < 0.1
    for plane in ("floor", "ceiling"):
        assert fine["mesh_planes"][plane]["offset"] == pytest.approx(coarse["mesh_planes"][plane]["offset"], abs=0.003)
        assert fine["mesh_planes"][plane]["inlier_area_m2"] == pytest.approx(
            coarse["mesh_planes"][plane]["inlier_area_m2"], rel=0.05)
    for name, area in coarse["class_area_m2"].items():
        assert fine["class_area_m2"][name] == pytest.approx(area, rel=0.03)
    assert fine["floor_outline_area_m2"] == pytest.approx(coarse["floor_outline_area_m2"], rel=0.03)
