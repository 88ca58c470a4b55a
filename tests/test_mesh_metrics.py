"""Mesh metrics: culling, depth rendering, nearest neighbours and the atlasgs-eval-mesh CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from atlasgs_ns.eval.culling import visible_mask
from atlasgs_ns.eval.depth_render import PinholeCamera, render_depth
from atlasgs_ns.eval.eval_mesh import entrypoint
from atlasgs_ns.eval.mesh_metrics import evaluate_mesh, format_metrics_table
from atlasgs_ns.eval.nearest import nearest_distances
from atlasgs_ns.fusion import TriangleMesh, concatenate_meshes, write_mesh
from atlasgs_ns.fusion.primitives import box_mesh, look_at_viewmat, rectangle_mesh
from atlasgs_ns.fusion.tsdf_open3d import open3d_available

needs_open3d = pytest.mark.skipif(not open3d_available(), reason="open3d does not import")
K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def room():
    """3 x 2.5 x 2 m room (5 cm grid, inward normals) with 6 cameras looking around."""
    gt = box_mesh([0, 0, 0], [3.0, 2.5, 2.0], cell=0.05, inward=True)
    cams = []
    for a in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        eye = np.array([1.5, 1.25, 1.2])
        target = eye + np.array([np.cos(a), np.sin(a), -0.3])
        cams.append(PinholeCamera(K, look_at_viewmat(eye, target), 160, 120))
    return gt, cams


@pytest.fixture(scope="module")
def floor():
    """4 x 4 m floor at z = 0 (normal up) seen by 3 cameras 1.5 m above, looking down."""
    plane = rectangle_mesh([-2, -2, 0], [4, 0, 0], [0, 4, 0], cell=0.25)
    cams = [PinholeCamera(K, look_at_viewmat([x, 0, 1.5], [x, 0.01, 0], up=(0, 1, 0)), 160, 120) for x in (-0.5, 0, 0.5)]
    return plane, cams


def metrics(pred, gt, cams, **kw):
    kw.setdefault("n_samples", 40_000)
    kw.setdefault("device", "cpu")
    return evaluate_mesh(pred, gt, cams, **kw)


@pytest.mark.parametrize("backend", [pytest.param("open3d", marks=needs_open3d), "torch"])
def test_identical_meshes_score_perfectly(room, backend):
    gt, cams = room
    m = metrics(gt, gt, cams, backend=backend, n_samples=10_000)
    assert m["Acc"] < 1e-6 and m["Comp"] < 1e-6 and m["CD"] < 1e-6, m
    assert m["Prec"] == 100.0 and m["Recall"] == 100.0 and m["F1"] == 100.0
    assert m["n_pred_points"] == m["n_gt_points"] > 5_000


def test_accuracy_grows_with_vertex_noise(room):
    gt, cams = room
    rng = np.random.default_rng(1)
    accs = []
    for sigma in (0.0, 0.005, 0.01, 0.02):
        noisy = TriangleMesh(gt.vertices + rng.normal(0, sigma, gt.vertices.shape), gt.faces)
        accs.append(metrics(noisy, gt, cams, n_samples=200_000)["Acc"])
    # Measured: 0, 0.74, 0.95, 1.44 cm (the noisy mesh is sampled elsewhere: ~0.6 cm sampling floor).
    assert accs[0] < 1e-6 and all(a < b for a, b in zip(accs, accs[1:])), accs
    assert accs[3] > accs[1] + 0.4, accs


def test_holes_hurt_completeness_not_accuracy(room):
    gt, cams = room
    # Same surface, finer triangulation: samples differ from GT's, so Acc/Comp show the sampling floor.
    pred = box_mesh([0, 0, 0], [3.0, 2.5, 2.0], cell=0.025, inward=True)
    centroid = pred.vertices[pred.faces].mean(axis=1)
    hole = (np.abs(centroid[:, 0] - 3.0) < 1e-6) & (np.linalg.norm(centroid[:, 1:] - [1.25, 1.0], axis=1) < 0.6)
    hole |= (np.abs(centroid[:, 1]) < 1e-6) & (np.linalg.norm(centroid[:, [0, 2]] - [1.5, 1.0], axis=1) < 0.6)
    full, holed = metrics(pred, gt, cams), metrics(pred.select_faces(~hole), gt, cams)
    # Measured: Acc 1.51 -> 1.51, Comp 1.52 -> 3.59, Recall 99.99 -> 90.5.
    assert abs(holed["Acc"] - full["Acc"]) < 0.1, (full, holed)
    assert holed["Comp"] > full["Comp"] + 1.0, (full, holed)
    assert holed["Recall"] < full["Recall"] - 3.0 and holed["Prec"] > 99.9, (full, holed)
    # the per-point histograms show the hole: completeness mass moves past 5 cm, accuracy's does not
    def beyond(hist, cm):
        return sum(f for e, f in zip(hist["edges_cm"], hist["fraction"]) if e >= cm)

    for m in (full, holed):
        assert sum(m["accuracy_histogram"]["fraction"]) == pytest.approx(1.0, abs=1e-5)
        assert sum(m["completeness_histogram"]["fraction"]) == pytest.approx(1.0, abs=1e-5)
    assert beyond(holed["completeness_histogram"], 5.0) > beyond(full["completeness_histogram"], 5.0) + 0.03
    assert beyond(holed["accuracy_histogram"], 5.0) < 1e-3


def test_shift_along_the_normal(floor):
    plane, cams = floor
    out = {s: metrics(plane.translated([0, 0, s]), plane, cams) for s in (0.03, -0.03, 0.045, 0.06)}
    for s in (0.03, -0.03):  # toward the cameras, and behind the GT surface (within the depth tolerance)
        assert abs(out[s]["Acc"] - 3.0) < 0.15 and abs(out[s]["Comp"] - 3.0) < 0.15, (s, out[s])
        assert out[s]["F1"] > 99.5  # measured 99.94 / 99.97 (lateral sampling offsets add a little)
    assert out[0.045]["F1"] > 90.0 and out[0.06]["F1"] == 0.0, out
    with pytest.raises(ValueError, match="no predicted surface is visible"):
        metrics(plane.translated([0, 0, -0.08]), plane, cams)  # hidden 8 cm behind the GT surface


def test_culling_drops_unseen_geometry(room):
    gt, cams = room
    outside = box_mesh([4.0, 0.5, 0.5], [4.5, 1.0, 1.0], cell=0.05)  # behind a wall: invisible
    floater = box_mesh([2.0, 0.9, 0.6], [2.5, 1.4, 1.1], cell=0.05)  # inside the room, seen
    retriangulated = box_mesh([0, 0, 0], [3.0, 2.5, 2.0], cell=0.025, inward=True)  # same surface as gt
    base = metrics(retriangulated, gt, cams)
    hidden = metrics(concatenate_meshes([retriangulated, outside]), gt, cams)
    seen = metrics(concatenate_meshes([retriangulated, floater]), gt, cams)
    # Measured: Acc 1.51 / 1.51 / 6.04 cm, Prec 99.96 / 99.96 / 93.6 %.
    assert abs(hidden["Acc"] - base["Acc"]) < 0.1 and abs(hidden["Prec"] - base["Prec"]) < 0.1, (base, hidden)
    assert seen["Prec"] < 97.0 and seen["Acc"] > base["Acc"] + 2.0, seen
    # GT that no camera sees does not count against completeness: cameras look at one wall only.
    wall_cams = [PinholeCamera(K, look_at_viewmat([1.5, 1.25, 1.0], [1.5, 2.5, 1.0]), 160, 120)]
    wall = rectangle_mesh([0, 2.5, 0], [0, 0, 2.0], [3.0, 0, 0], cell=0.05)
    m = metrics(wall, gt, wall_cams)
    assert m["Recall"] > 99.5 and m["Prec"] > 99.5, m  # measured 100.0 / 99.92


@needs_open3d
def test_torch_zbuffer_matches_open3d_raycast(room):
    gt, cams = room
    scene = concatenate_meshes([gt, box_mesh([1.0, 1.0, 0.0], [1.4, 1.3, 0.5], cell=0.1)])
    cams = cams + [PinholeCamera(K, look_at_viewmat([0.05, 0.05, 0.05], [3, 2.5, 2]), 160, 120)]  # near a corner
    for d_torch, d_o3d in zip(render_depth(scene, cams, "torch", "cpu"), render_depth(scene, cams, "open3d")):
        hit = np.isfinite(d_o3d)
        assert np.array_equal(np.isfinite(d_torch), hit) and hit.mean() > 0.99
        assert np.abs(d_torch[hit] - d_o3d[hit]).max() < 1e-4


def test_visible_mask_rules():
    cam = PinholeCamera(K, np.eye(4), 160, 120)  # at the origin looking down +z
    depth = np.full((120, 160), 2.0, np.float32)
    depth[:, 80:] = np.inf  # right half: no GT surface
    pts = np.array([[-0.1, 0, 1.0], [-0.1, 0, 2.04], [-0.1, 0, 2.1], [0.1, 0, 5.0], [0, 0, -1.0], [3.0, 0, 1.0]])
    assert visible_mask(pts, [cam], [depth], depth_tolerance=0.05).tolist() == [True, True, False, True, False, False]


@pytest.mark.parametrize("backend", [pytest.param("open3d", marks=needs_open3d), "torch"])
def test_nearest_backends_match_scipy(backend):
    rng = np.random.default_rng(0)
    q, r = rng.random((3000, 3)) * 4 + 10.0, rng.random((2500, 3)) * 4 + 10.0
    ref = nearest_distances(q, r, "scipy")
    assert np.abs(nearest_distances(q, r, backend, device="cpu") - ref).max() < 1e-6
    assert nearest_distances(q, q, backend, device="cpu").max() < 1e-6


def _write_colmap_text(sparse, cams):
    from scipy.spatial.transform import Rotation

    sparse.mkdir(parents=True)
    c = cams[0]
    (sparse / "cameras.txt").write_text(f"1 PINHOLE {c.width} {c.height} {c.K[0, 0]} {c.K[1, 1]} {c.K[0, 2]} {c.K[1, 2]}\n")
    lines = []
    for i, cam in enumerate(cams, start=1):
        x, y, z, w = Rotation.from_matrix(cam.viewmat[:3, :3]).as_quat()
        t = cam.viewmat[:3, 3]
        lines += [f"{i} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 img{i:03d}.png", ""]
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    (sparse / "points3D.txt").write_text("")


def test_cli_scores_a_scene_and_writes_json(tmp_path, room, capsys):
    gt, cams = room
    scene = tmp_path / "scene"
    write_mesh(scene / "gt" / "mesh.ply", gt)
    _write_colmap_text(scene / "sparse" / "0", cams)
    pred = write_mesh(tmp_path / "pred.ply", gt.translated([0.0, 0.0, 0.02]))
    out = tmp_path / "metrics.json"
    entrypoint(["--pred", str(pred), "--scene", str(scene), "--output", str(out), "--n-samples", "20000"])
    data = json.loads(out.read_text())
    assert data["n_cameras"] == 6 and 0.3 < data["Acc"] < 3.0 and data["F1"] > 99.0, data
    printed = capsys.readouterr().out
    assert "Acc[cm]" in printed and f"{data['Acc']:.3f}" in printed
    with pytest.raises(SystemExit):  # never replaces the file without --overwrite
        entrypoint(["--pred", str(pred), "--scene", str(scene), "--output", str(out)])
    assert "metrics.json: output exists" in capsys.readouterr().err
    assert "F1[%]" in format_metrics_table(data)


def test_cli_errors_name_the_file(tmp_path, room, capsys):
    gt, cams = room
    scene = tmp_path / "scene"
    _write_colmap_text(scene / "colmap" / "sparse" / "0", cams)
    pred = write_mesh(tmp_path / "pred.ply", gt)

    def err(argv):
        with pytest.raises(SystemExit) as exc:
            entrypoint(argv)
        assert exc.value.code == 2
        return capsys.readouterr().err

    assert f"{scene / 'gt' / 'mesh.ply'}: ground-truth mesh not found" in err(["--pred", str(pred), "--scene", str(scene)])
    write_mesh(scene / "gt" / "mesh.ply", gt)
    missing = tmp_path / "missing.ply"
    assert f"{missing}: mesh file not found" in err(["--pred", str(missing), "--scene", str(scene)])
    points_only = write_mesh(tmp_path / "points.ply", TriangleMesh(gt.vertices, np.zeros((0, 3), int)))
    assert f"{points_only}: predicted mesh has no faces" in err(["--pred", str(points_only), "--scene", str(scene)])
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n")
    assert f"{garbage}: file ends inside element 'vertex'" in err(["--pred", str(garbage), "--scene", str(scene)])
    no_model = tmp_path / "no_model"
    write_mesh(no_model / "gt" / "mesh.ply", gt)
    assert f"{no_model}: no COLMAP sparse model: expected {no_model / 'sparse/0'}" in err(
        ["--pred", str(pred), "--scene", str(no_model)])
    (no_model / "sparse/0").mkdir(parents=True)  # the contract's rule: a model folder must hold a whole model
    (no_model / "sparse/0/cameras.bin").write_bytes(b"")
    assert f"{no_model / 'sparse/0'}: incomplete COLMAP model" in err(["--pred", str(pred), "--scene", str(no_model)])


def test_visible_mask_max_depth():
    cam = PinholeCamera(K, np.eye(4), 160, 120)
    depth = np.full((120, 160), 2.0, np.float32)
    pts = np.array([[-0.1, 0, 1.0], [-0.1, 0, 1.9], [-0.1, 0, 2.04]])
    assert visible_mask(pts, [cam], [depth], 0.05).tolist() == [True, True, True]
    assert visible_mask(pts, [cam], [depth], 0.05, max_depth=1.5).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="max_depth must be positive"):
        visible_mask(pts, [cam], [depth], 0.05, max_depth=0.0)


def _scene_of_kind(tmp_path, room, kind):
    gt, cams = room
    scene = tmp_path / kind
    write_mesh(scene / "gt" / "mesh.ply", gt)
    _write_colmap_text(scene / "sparse" / "0", cams)
    (scene / "scene.json").write_text(json.dumps({"kind": kind}))
    return scene


def test_urban_scenes_are_scored_at_the_urban_threshold(tmp_path, room):
    from atlasgs_ns.eval.eval_mesh import EvalMeshArgs, resolve_eval_scale
    from atlasgs_ns.eval.scale import depth_percentile

    gt, cams = room
    pred = write_mesh(tmp_path / "pred.ply", gt.translated([0.08, 0.08, 0.08]))  # every face 8 cm off: in at 25 cm, out at 5
    scores = {}
    for kind in ("indoor", "urban"):
        scene = _scene_of_kind(tmp_path, room, kind)
        out = tmp_path / f"{kind}.json"
        entrypoint(["--pred", str(pred), "--scene", str(scene), "--output", str(out), "--n-samples", "20000"])
        scores[kind] = json.loads(out.read_text())
    indoor, urban = scores["indoor"], scores["urban"]
    assert indoor["scene_kind"] == "indoor" and indoor["threshold_m"] == 0.05 and indoor["max_depth_m"] is None
    assert urban["scene_kind"] == "urban" and urban["threshold_m"] == 0.25
    assert urban["Recall"] > 90.0 > 40.0 > indoor["Recall"], (urban["Recall"], indoor["Recall"])
    expected = depth_percentile(render_depth(gt, cams, backend="torch", device="cpu"), 95.0)
    assert urban["max_depth_m"] == pytest.approx(expected, rel=0.02) and urban["max_depth_m"] < 3.5
    kind, scale = resolve_eval_scale(EvalMeshArgs(pred=pred, scene=tmp_path / "urban"), tmp_path / "urban")
    assert (kind, scale.threshold, scale.n_samples, scale.max_depth_percentile) == ("urban", 0.25, 2_000_000, 95.0)
    kind, scale = resolve_eval_scale(EvalMeshArgs(pred=pred, scene=tmp_path / "urban", threshold=0.1, n_samples=5),
                                     tmp_path / "urban")
    assert (scale.threshold, scale.n_samples) == (0.1, 5)  # explicit options win
    # an explicit max depth replaces the percentile: 1 m keeps less of the room than the default
    out = tmp_path / "near.json"
    entrypoint(["--pred", str(pred), "--scene", str(tmp_path / "urban"), "--output", str(out), "--n-samples", "20000",
                "--max-depth", "1.0"])
    near = json.loads(out.read_text())
    assert near["max_depth_m"] == 1.0 and near["n_gt_points"] < urban["n_gt_points"]
    out = tmp_path / "all.json"
    entrypoint(["--pred", str(pred), "--scene", str(tmp_path / "urban"), "--output", str(out), "--n-samples", "20000",
                "--max-depth", "inf"])
    assert json.loads(out.read_text())["max_depth_m"] is None


def test_eval_scale_errors_name_the_problem(tmp_path, room, capsys):
    gt, _ = room
    pred = write_mesh(tmp_path / "pred.ply", gt)
    scene = _scene_of_kind(tmp_path, room, "urban")

    def err(argv):
        with pytest.raises(SystemExit) as exc:
            entrypoint(argv)
        assert exc.value.code == 2
        return capsys.readouterr().err

    base = ["--pred", str(pred), "--scene", str(scene)]
    assert "--threshold must be positive, got 0.0" in err(base + ["--threshold", "0"])
    assert "--n-samples must be positive, got -3" in err(base + ["--n-samples", "-3"])
    assert "--max-depth must be positive, got 0.0" in err(base + ["--max-depth", "0"])
    (scene / "scene.json").write_text(json.dumps({"kind": "city"}))
    message = err(base)
    assert str(scene / "scene.json") in message and "unknown \"kind\" value 'city'" in message
