"""Scene contract readers/validators (atlasgs_ns.data.contract) and SfM track voting (atlasgs_ns.data.tracks)."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract import SceneDataError, SceneDataWarning
from atlasgs_ns.data.tracks import labels_at_keypoints, vote_point_labels, vote_point_labels_from_views
from scene_factory import CABINET_MAX, CABINET_MIN, ROOM_MAX

HW = (24, 32)


def raises_naming(path: Path, *fragments: str):
    """Context manager: a SceneDataError whose message names `path` and contains every fragment."""

    class _Check:
        def __enter__(self):
            self._ctx = pytest.raises(SceneDataError)
            self.info = self._ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self._ctx.__exit__(*exc)
            message = str(self.info.value)
            assert str(path) in message, f"{path} not named in: {message}"
            for fragment in fragments:
                assert fragment in message, f"{fragment!r} not in: {message}"
            return handled

    return _Check()


def save_png(path: Path, array: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), array)
    return path


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


# ----------------------------------------------------------------------------------------------
# Happy paths
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("layout", [{}, {"text_model": True}, {"colmap_layout": True},
                                    {"colmap_layout": True, "text_model": True}])
def test_valid_scene_layouts(make_tiny_scene, layout):
    scene = make_tiny_scene(**layout)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete scene warns about nothing
        inventory = contract.scan_scene(scene)
    expected_dir = scene / ("colmap/sparse/0" if layout.get("colmap_layout") else "sparse/0")
    assert inventory.sparse_dir == expected_dir == contract.find_sparse_dir(scene)
    assert inventory.sparse_format == ("txt" if layout.get("text_model") else "bin")
    assert sorted(inventory.images) == [f"img_{i:03d}" for i in range(4)]
    assert set(inventory.image_sizes.values()) == {HW}
    assert set(inventory.maps) == {"semantics", "depth_priors", "normal_priors"}
    assert inventory.missing_folders == [] and inventory.losses_off == {}

    report = contract.validate_scene(scene)
    assert report.ok, report.problems
    model = report.model
    assert len(model.views) == 4 and len(model.point_ids) > 50
    assert [c.model_name for c in model.cameras.values()] == ["PINHOLE"]


def test_factory_is_fast_and_refuses_non_empty_folder(tmp_path):
    import time

    from scene_factory import write_tiny_scene

    start = time.perf_counter()
    write_tiny_scene(tmp_path / "a")
    assert time.perf_counter() - start < 0.5
    with pytest.raises(FileExistsError):
        write_tiny_scene(tmp_path / "a")


def test_readers_return_shapes_dtypes_and_masks(tiny_scene):
    labels, probs = contract.read_semantics(tiny_scene / "semantics/img_000.png", HW)
    assert labels.shape == HW and labels.dtype == np.uint8 and probs is None
    assert set(np.unique(labels)) <= {0, 1, 2, 3, 255} and (labels[:2, :2] == 255).all()
    depth, valid = contract.read_depth_prior(tiny_scene / "depth_priors/img_000.npy", HW)
    assert depth.shape == HW and depth.dtype == np.float32 and valid.dtype == bool and valid.all()
    normals, nvalid = contract.read_normal_prior(tiny_scene / "normal_priors/img_000.npy", HW)
    assert normals.shape == HW + (3,) and normals.dtype == np.float32 and nvalid.all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
    image = contract.read_image(tiny_scene / "images/img_000.png")
    assert image.shape == HW + (3,) and image.dtype == np.uint8
    assert contract.image_size(tiny_scene / "images/img_000.png") == HW


@pytest.mark.parametrize("fmt", ["npy", "npz"])
def test_soft_semantics_match_png_labels(make_tiny_scene, fmt):
    png_scene, soft_scene = make_tiny_scene(), make_tiny_scene(semantics=fmt, depth="npz", normals="npz")
    hard, _ = contract.read_semantics(png_scene / "semantics/img_001.png", HW)
    labels, probs = contract.read_semantics(soft_scene / f"semantics/img_001.{fmt}", HW)
    assert probs.shape == HW + (4,) and probs.dtype == np.float32
    keep = hard != 255
    np.testing.assert_array_equal(labels[keep], hard[keep])
    assert contract.validate_scene(soft_scene).ok


def test_all_zero_probabilities_are_ignore(tmp_path):
    probs = np.zeros(HW + (4,), np.float32)
    probs[..., 2] = 1.0
    probs[3, 4] = 0.0
    labels, _ = contract.read_semantics(_save(tmp_path / "p.npy", probs), HW)
    assert labels[3, 4] == 255 and (labels[labels != 255] == 2).all()


def _save(path: Path, array) -> Path:
    if path.suffix == ".npz":
        np.savez(path, **array) if isinstance(array, dict) else np.savez(path, array)
    else:
        np.save(path, array)
    return path


# ----------------------------------------------------------------------------------------------
# Semantics errors
# ----------------------------------------------------------------------------------------------


def test_semantic_png_errors(tmp_path):
    good = np.ones(HW, np.uint8)
    path = save_png(tmp_path / "wrong_size.png", np.ones((HW[0], HW[1] + 1), np.uint8))
    with raises_naming(path, "wrong size", "(24, 32)"):
        contract.read_semantics(path, HW)
    path = save_png(tmp_path / "rgb.png", np.ones(HW + (3,), np.uint8))
    with raises_naming(path, "single-channel", "3 channels"):
        contract.read_semantics(path, HW)
    path = save_png(tmp_path / "sixteen.png", np.ones(HW, np.uint16))
    with raises_naming(path, "dtype uint16"):
        contract.read_semantics(path, HW)
    bad = good.copy()
    bad[5, 6] = 7
    bad[0, 0] = 4
    path = save_png(tmp_path / "range.png", bad)
    with raises_naming(path, "out of range", "2 pixels", "[4, 7]", "row 0, col 0"):
        contract.read_semantics(path, HW)
    path = truncate(save_png(tmp_path / "cut.png", good))
    with raises_naming(path, "truncated PNG"):
        contract.read_semantics(path, HW)
    path = tmp_path / "garbage.png"
    path.write_bytes(b"not a png at all")
    with raises_naming(path, "not a PNG"):
        contract.read_semantics(path, HW)


def test_semantic_probability_errors(tmp_path):
    probs = np.full(HW + (4,), 0.25, np.float32)
    cases = {
        "nan.npy": (lambda p: p.__setitem__((1, 2, 0), np.nan), "NaN"),
        "sum.npy": (lambda p: p.__setitem__((1, 2), [0.5, 0.5, 0.5, 0.5]), "do not sum to 1"),
        "neg.npy": (lambda p: p.__setitem__((1, 2), [-0.5, 0.5, 0.5, 0.5]), "negative"),
    }
    for name, (mutate, fragment) in cases.items():
        p = probs.copy()
        mutate(p)
        path = _save(tmp_path / name, p)
        with raises_naming(path, fragment):
            contract.read_semantics(path, HW)
    path = _save(tmp_path / "three.npy", probs[..., :3])
    with raises_naming(path, "wrong shape (24, 32, 3)", "[H, W, 4]"):
        contract.read_semantics(path, HW)
    path = _save(tmp_path / "int.npy", np.ones(HW + (4,), np.int64))
    with raises_naming(path, "wrong dtype int64"):
        contract.read_semantics(path, HW)
    path = _save(tmp_path / "size.npy", np.full((10, 32, 4), 0.25, np.float32))
    with raises_naming(path, "wrong size"):
        contract.read_semantics(path, HW)
    path = truncate(_save(tmp_path / "cut.npy", probs))
    with raises_naming(path, "truncated or corrupt"):
        contract.read_semantics(path, HW)


# ----------------------------------------------------------------------------------------------
# Depth prior
# ----------------------------------------------------------------------------------------------


def test_depth_prior_invalid_pixels_and_errors(tmp_path):
    depth = np.full(HW, 2.0, np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = 0.0, np.nan, np.inf
    values, valid = contract.read_depth_prior(_save(tmp_path / "ok.npy", depth), HW)
    assert not valid[0, :3].any() and valid.sum() == HW[0] * HW[1] - 3
    assert (values[0, :3] == 0).all() and np.isfinite(values).all()

    path = _save(tmp_path / "ndim.npy", depth[..., None])
    with raises_naming(path, "wrong number of dimensions", "(24, 32, 1)"):
        contract.read_depth_prior(path, HW)
    path = _save(tmp_path / "size.npy", np.ones((24, 31), np.float32))
    with raises_naming(path, "wrong size", "(24, 31)"):
        contract.read_depth_prior(path, HW)
    path = _save(tmp_path / "empty.npy", np.where(np.eye(24, 32) > 0, np.nan, 0.0).astype(np.float32))
    with raises_naming(path, "no valid pixel"):
        contract.read_depth_prior(path, HW)
    negative = np.ones(HW, np.float32)
    negative[4, 5] = -1.0
    path = _save(tmp_path / "neg.npy", negative)
    with raises_naming(path, "1 negative values", "row 4, col 5"):
        contract.read_depth_prior(path, HW)
    path = _save(tmp_path / "int.npy", np.ones(HW, np.uint16))
    with raises_naming(path, "wrong dtype uint16"):
        contract.read_depth_prior(path, HW)
    path = truncate(_save(tmp_path / "cut.npy", depth))
    with raises_naming(path, "truncated or corrupt"):
        contract.read_depth_prior(path, HW)
    path = _save(tmp_path / "two.npz", {"depth": depth, "conf": depth})
    with raises_naming(path, "exactly one array", "'depth'", "'conf'"):
        contract.read_depth_prior(path, HW)
    path = truncate(_save(tmp_path / "cut.npz", {"depth": depth}), 0.6)
    with raises_naming(path, "truncated or corrupt"):
        contract.read_depth_prior(path, HW)
    np.testing.assert_array_equal(contract.read_depth_prior(_save(tmp_path / "any_key.npz", {"x": depth}), HW)[1], valid)


# ----------------------------------------------------------------------------------------------
# Normal prior
# ----------------------------------------------------------------------------------------------


def _random_unit_normals(rng, hw=HW):
    n = rng.normal(size=hw + (3,))
    n[..., 2] = -np.abs(n[..., 2]) - 0.2  # facing the camera
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def test_normal_npy_invalid_pixels_and_errors(tmp_path):
    normals = _random_unit_normals(np.random.default_rng(1))
    normals[2, 3] = 0.0
    values, valid = contract.read_normal_prior(_save(tmp_path / "ok.npy", normals), HW)
    assert not valid[2, 3] and valid.sum() == HW[0] * HW[1] - 1 and (values[2, 3] == 0).all()

    bad = normals.copy()
    bad[5, 6] *= 1.5
    path = _save(tmp_path / "long.npy", bad)
    with raises_naming(path, "not unit normals", "1.500", "row 5, col 6"):
        contract.read_normal_prior(path, HW)
    bad = normals.copy()
    bad[1, 1, 0] = np.nan
    path = _save(tmp_path / "nan.npy", bad)
    with raises_naming(path, "NaN"):
        contract.read_normal_prior(path, HW)
    path = _save(tmp_path / "shape.npy", normals[..., :2].copy())
    with raises_naming(path, "wrong shape (24, 32, 2)"):
        contract.read_normal_prior(path, HW)
    path = _save(tmp_path / "size.npy", normals[:20])
    with raises_naming(path, "wrong size"):
        contract.read_normal_prior(path, HW)
    path = _save(tmp_path / "zero.npy", np.zeros(HW + (3,), np.float32))
    with raises_naming(path, "no valid pixel"):
        contract.read_normal_prior(path, HW)


def test_normal_png_round_trip(tmp_path):
    normals = _random_unit_normals(np.random.default_rng(2))
    valid = np.ones(HW, bool)
    valid[7, 8] = False
    rgb = contract.encode_normal_png(normals, valid)
    assert (rgb[7, 8] == 0).all()
    path = tmp_path / "n.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    decoded, decoded_valid = contract.read_normal_prior(path, HW)
    np.testing.assert_array_equal(decoded_valid, valid)
    cos = np.clip(np.sum(decoded * normals, -1)[valid], -1, 1)
    max_angle_deg = np.degrees(np.arccos(cos)).max()
    assert max_angle_deg < 0.6, max_angle_deg  # 8-bit quantisation: at most about half a degree
    np.testing.assert_allclose(np.linalg.norm(decoded[valid], axis=-1), 1.0, atol=1e-5)
    # the channel order matters: x is red, so a normal along +x is stored as a red pixel
    assert contract.encode_normal_png(np.array([[[1.0, 0.0, 0.0]]]))[0, 0].tolist() == [255, 128, 128]


def test_normal_png_errors(tmp_path):
    path = save_png(tmp_path / "grey.png", np.full(HW, 128, np.uint8))
    with raises_naming(path, "3-channel", "1 channel"):
        contract.read_normal_prior(path, HW)
    white = np.full(HW + (3,), 128, np.uint8)
    white[..., 0] = 0  # BGR: z = -1 everywhere, a valid map ...
    white[3, 3] = 255  # ... except (1, 1, 1), which is not a unit normal
    path = save_png(tmp_path / "white.png", white)
    with raises_naming(path, "not unit normals", "1.732", "row 3, col 3"):
        contract.read_normal_prior(path, HW)
    path = save_png(tmp_path / "size.png", white[:, :30])
    with raises_naming(path, "wrong size"):
        contract.read_normal_prior(path, HW)
    path = save_png(tmp_path / "black.png", np.zeros(HW + (3,), np.uint8))
    with raises_naming(path, "no valid pixel"):
        contract.read_normal_prior(path, HW)
    path = truncate(save_png(tmp_path / "cut.png", white))
    with raises_naming(path, "truncated PNG"):
        contract.read_normal_prior(path, HW)


# ----------------------------------------------------------------------------------------------
# scene.json
# ----------------------------------------------------------------------------------------------


def test_scene_json_defaults_and_values(tmp_path):
    meta = contract.read_scene_json(tmp_path)
    assert (meta.kind, meta.units, meta.depth_prior, meta.path) == ("indoor", "meters", "depth", None)
    (tmp_path / "scene.json").write_text(json.dumps(
        {"kind": "urban", "units": "cm", "depth_prior": "disparity", "generator": {"seed": 3}}))
    meta = contract.read_scene_json(tmp_path)
    assert (meta.kind, meta.units, meta.depth_prior) == ("urban", "centimeters", "disparity")
    assert meta.meters_per_unit == 0.01 and meta.extra == {"generator": {"seed": 3}}


@pytest.mark.parametrize("text, fragments", [
    ('{"kind": "indoor",', ["invalid JSON", "line 1"]),
    ('["indoor"]', ["JSON object", "list"]),
    ('{"kind": "outdoor"}', ['unknown "kind" value', "'outdoor'", "indoor", "urban"]),
    ('{"kind": 3}', ['"kind" must be a string']),
    ('{"depth_prior": "inverse_depth"}', ['unknown "depth_prior"', "disparity"]),
    ('{"units": "furlongs"}', ['unknown "units"', "furlongs"]),
])
def test_bad_scene_json(tmp_path, text, fragments):
    (tmp_path / "scene.json").write_text(text)
    with raises_naming(tmp_path / "scene.json", *fragments):
        contract.read_scene_json(tmp_path)


# ----------------------------------------------------------------------------------------------
# Sparse model
# ----------------------------------------------------------------------------------------------


def test_missing_and_incomplete_sparse_model(tiny_scene):
    sparse = tiny_scene / "sparse/0"
    (sparse / "points3D.bin").unlink()
    with raises_naming(sparse, "incomplete COLMAP model", "cameras.bin", "images.bin"):
        contract.find_sparse_dir(tiny_scene)
    shutil.rmtree(tiny_scene / "sparse")
    with raises_naming(tiny_scene, "no COLMAP sparse model", "sparse/0", "colmap/sparse/0"):
        contract.find_sparse_dir(tiny_scene)
    report = contract.validate_scene(tiny_scene)
    assert not report.ok and any("no COLMAP sparse model" in str(p) for p in report.problems)


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"])
def test_truncated_binary_model_is_an_error_not_a_crash(tiny_scene, name):
    path = tiny_scene / "sparse/0" / name
    original = path.read_bytes()
    for keep in (0, 5, len(original) // 3, len(original) - 1):
        path.write_bytes(original[:keep])
        with raises_naming(path, "truncated or corrupt COLMAP binary"):
            contract.read_colmap_model(tiny_scene / "sparse/0")
    path.write_bytes(original + b"\0\0\0")
    with raises_naming(path, "3 unexpected bytes"):
        contract.read_colmap_model(tiny_scene / "sparse/0")


def test_text_model_cut_at_a_line_boundary(make_tiny_scene):
    scene = make_tiny_scene(text_model=True)
    points = scene / "sparse/0/points3D.txt"
    lines = points.read_text().splitlines(keepends=True)
    points.write_text("".join(lines[:-10]))
    with raises_naming(points, "inconsistent with images.txt", "truncated file?"):
        contract.read_colmap_model(scene / "sparse/0")
    images = scene / "sparse/0/images.txt"
    images.write_text(images.read_text()[:300])
    with raises_naming(scene / "sparse/0", "cannot read the COLMAP txt model"):
        contract.read_colmap_model(scene / "sparse/0")


def test_distorted_camera_and_empty_model_are_errors(make_tiny_scene):
    scene = make_tiny_scene(text_model=True)
    cameras = scene / "sparse/0/cameras.txt"
    cameras.write_text(cameras.read_text().replace("PINHOLE 32 24 16 16 16 12", "OPENCV 32 24 16 16 16 12 0.1 0 0 0"))
    with raises_naming(cameras, "camera 1 has model OPENCV", "image_undistorter"):
        contract.read_colmap_model(scene / "sparse/0")

    scene = make_tiny_scene()
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    rec.delete_all_points2D_and_points3D()
    rec.write_binary(str(scene / "sparse/0"))
    with raises_naming(scene / "sparse/0/points3D.bin", "no 3D points"):
        contract.read_colmap_model(scene / "sparse/0")
    cameras_only = contract.read_colmap_model(scene / "sparse/0", need_points=False)  # what mesh evaluation reads
    assert len(cameras_only.views) == 4 and len(cameras_only.point_ids) == 0


def test_model_images_must_exist_and_match_camera_size(tiny_scene):
    for folder in ("images", "semantics", "depth_priors", "normal_priors"):
        next((tiny_scene / folder).glob("img_003.*")).unlink()
    save_png(tiny_scene / "images/img_002.png", np.zeros((24, 30, 3), np.uint8))
    report = contract.validate_scene(tiny_scene)
    messages = [str(p) for p in report.problems]
    assert any("images.bin" in m and "'img_003.png' has no file" in m for m in messages), messages
    assert any(str(tiny_scene / "images/img_002.png") in m and "camera 1" in m and "24x32" in m for m in messages)


@pytest.fixture
def without_pycolmap(monkeypatch):
    """The GPU machine has nerfstudio but no pycolmap: importing it fails there."""
    monkeypatch.setitem(__import__("sys").modules, "pycolmap", None)


def test_model_checks_without_pycolmap_match_pycolmaps(make_tiny_scene, monkeypatch):
    scene = make_tiny_scene()
    for text_model in (False, True):
        sparse_dir = make_tiny_scene(text_model=text_model) / "sparse/0"
        with_pycolmap = contract.read_colmap_model(sparse_dir)
        with monkeypatch.context() as m:
            m.setitem(__import__("sys").modules, "pycolmap", None)
            with_nerfstudio = contract.read_colmap_model(sparse_dir)
        # bit-identical arrays from both parsers: training must not depend on which one is installed
        assert with_pycolmap.cameras.keys() == with_nerfstudio.cameras.keys()
        for i, camera in with_pycolmap.cameras.items():
            other = with_nerfstudio.cameras[i]
            assert (camera.model_name, camera.width, camera.height) == (other.model_name, other.width, other.height)
            np.testing.assert_array_equal(camera.params, other.params)
        assert [v.name for v in with_pycolmap.views] == [v.name for v in with_nerfstudio.views]
        for a, b in zip(with_pycolmap.views, with_nerfstudio.views):
            assert (a.camera_id, a.width, a.height) == (b.camera_id, b.width, b.height)
            for field in ("world_to_camera", "K", "keypoints_xy", "keypoint_point_ids"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        for field in ("point_ids", "points_xyz", "points_rgb", "points_error"):
            np.testing.assert_array_equal(getattr(with_pycolmap, field), getattr(with_nerfstudio, field))
        assert with_pycolmap.num_observations == with_nerfstudio.num_observations > 0
    monkeypatch.setitem(__import__("sys").modules, "pycolmap", None)
    contract.check_scene_files(scene)  # the check training runs passes on a good scene

    save_png(scene / "images/img_002.png", np.zeros((24, 30, 3), np.uint8))
    messages = [str(p) for p in contract.validate_scene(scene, decode=False).problems]
    assert any(str(scene / "images/img_002.png") in m and "camera 1" in m and "24x32" in m for m in messages)


def test_bad_models_are_the_same_errors_without_pycolmap(make_tiny_scene, without_pycolmap):
    scene = make_tiny_scene()
    path = scene / "sparse/0/cameras.bin"
    original = path.read_bytes()
    path.write_bytes(original[: len(original) - 1])
    with raises_naming(path, "truncated or corrupt COLMAP binary"):
        contract.read_colmap_model(scene / "sparse/0")
    path.write_bytes(original + b"\0\0\0")
    with raises_naming(path, "3 unexpected bytes"):
        contract.read_colmap_model(scene / "sparse/0")

    scene = make_tiny_scene(text_model=True)
    points = scene / "sparse/0/points3D.txt"
    points.write_text("".join(points.read_text().splitlines(keepends=True)[:-10]))
    with raises_naming(points, "inconsistent with images.txt", "truncated file?"):
        contract.read_colmap_model(scene / "sparse/0")

    scene = make_tiny_scene(text_model=True)
    cameras = scene / "sparse/0/cameras.txt"
    cameras.write_text(cameras.read_text().replace("PINHOLE 32 24 16 16 16 12", "OPENCV 32 24 16 16 16 12 0.1 0 0 0"))
    with raises_naming(cameras, "camera 1 has model OPENCV", "image_undistorter"):
        contract.read_colmap_model(scene / "sparse/0")
    cameras.write_text(cameras.read_text().replace("OPENCV 32 24", "OPENCV 32 x24"))
    with raises_naming(scene / "sparse/0", "cannot read the COLMAP txt model"):
        contract.read_colmap_model(scene / "sparse/0")


# ----------------------------------------------------------------------------------------------
# Folder structure
# ----------------------------------------------------------------------------------------------


def test_images_folder_errors(tiny_scene):
    save_png(tiny_scene / "images/img_001.jpg", np.zeros(HW + (3,), np.uint8))
    with raises_naming(tiny_scene / "images/img_001", "duplicate stem 'img_001'", "img_001.png"):
        contract.list_images(tiny_scene)
    shutil.rmtree(tiny_scene / "images")
    with raises_naming(tiny_scene / "images", "missing"):
        contract.list_images(tiny_scene)


def test_stem_without_image_and_incomplete_folder(tiny_scene):
    shutil.copy(tiny_scene / "semantics/img_000.png", tiny_scene / "semantics/extra_view.png")
    (tiny_scene / "depth_priors/img_002.npy").unlink()
    report = contract.validate_scene(tiny_scene)
    messages = sorted(str(p) for p in report.problems)
    assert len(messages) == 2, messages
    assert messages[0].startswith(str(tiny_scene / "depth_priors")) and "incomplete" in messages[0]
    assert "'img_002'" in messages[0] and "1 of 4" in messages[0]
    assert messages[1].startswith(str(tiny_scene / "semantics")) and "no matching image" in messages[1]
    assert "'extra_view'" in messages[1]
    with raises_naming(tiny_scene / "semantics", "no matching image", "1 more problem"):  # folders scan in order
        contract.scan_scene(tiny_scene)


def test_missing_optional_folder_warns_once_per_folder(make_tiny_scene):
    scene = make_tiny_scene(semantics=None, normals=False)
    with pytest.warns(SceneDataWarning) as record:
        inventory = contract.scan_scene(scene)
    messages = sorted(str(w.message) for w in record)
    assert len(messages) == 2
    assert str(scene / "normal_priors") in messages[0] and "normal prior loss switched off" in messages[0]
    assert str(scene / "semantics") in messages[1] and "semantic loss" in messages[1]
    assert inventory.missing_folders == ["semantics", "normal_priors"]
    assert set(inventory.losses_off) == {"semantics", "normal_priors"}
    with pytest.warns(SceneDataWarning, match="depth prior loss"):
        contract.warn_missing_folder(scene / "depth_priors")


def test_mis_sized_map_is_found_by_the_header_scan(tiny_scene):
    path = tiny_scene / "normal_priors/img_001.npy"
    np.save(path, np.zeros((12, 16, 3), np.float32))
    with raises_naming(path, "wrong size: 12x16", "img_001.png is 24x32"):
        contract.scan_scene(tiny_scene)


def test_validate_collects_every_problem(tiny_scene):
    labels = cv2.imread(str(tiny_scene / "semantics/img_000.png"), cv2.IMREAD_UNCHANGED)
    labels[10, 10] = 9
    save_png(tiny_scene / "semantics/img_000.png", labels)
    truncate(tiny_scene / "depth_priors/img_001.npy")
    normals = np.load(tiny_scene / "normal_priors/img_002.npy")
    normals[0, 0] = np.nan
    np.save(tiny_scene / "normal_priors/img_002.npy", normals)
    truncate(tiny_scene / "images/img_003.png")
    (tiny_scene / "scene.json").write_text('{"kind": "cave"}')
    report = contract.validate_scene(tiny_scene)
    by_path = {p.path: p.problem for p in report.problems}
    assert len(report.problems) == 5, [str(p) for p in report.problems]
    assert "out of range" in by_path[tiny_scene / "semantics/img_000.png"]
    assert "truncated or corrupt" in by_path[tiny_scene / "depth_priors/img_001.npy"]
    assert "NaN" in by_path[tiny_scene / "normal_priors/img_002.npy"]
    assert "truncated PNG" in by_path[tiny_scene / "images/img_003.png"]
    assert "'cave'" in by_path[tiny_scene / "scene.json"]
    with pytest.raises(SceneDataError, match="4 more problem"):
        report.raise_if_problems()


def test_truncated_jpeg_is_detected(tmp_path):
    path = tmp_path / "a.jpg"
    rgb = (np.random.default_rng(0).random(HW + (3,)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(path), rgb)
    assert contract.read_image(path).shape == HW + (3,)
    truncate(path, 0.7)
    with raises_naming(path, "truncated JPEG"):
        contract.read_image(path)


# ----------------------------------------------------------------------------------------------
# Track voting
# ----------------------------------------------------------------------------------------------


def _hand_made_model(folder):
    """10x10 camera, 3 images; each point's observations have a known label pattern (see test). Written to
    `folder` and read back."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=10, height=10,
                                                    params=[10.0, 10.0, 5.0, 5.0]))
    # keypoint column c + 0.5 lands on label-map column c; row 0 throughout
    columns = {  # point -> keypoint x in images 1, 2, 3 (None: not observed)
        "majority_wall": (0.5, 0.5, 2.5),
        "ignored_twice": (9.5, 3.5, 9.5),
        "no_valid_vote": (9.5, 9.5, None),
        "tie_other_floor": (4.5, 2.5, None),
        "edge_floor_vs_round": (2.99, 2.99, 2.99),
        "outside_image": (10.2, -0.1, 0.5),
    }
    keypoints = {1: [], 2: [], 3: []}
    tracks = {}
    for name, xs in columns.items():
        tracks[name] = []
        for image_id, x in zip((1, 2, 3), xs):
            if x is not None:
                tracks[name].append((image_id, len(keypoints[image_id])))
                keypoints[image_id].append((x, 0.5))
    for image_id, xy in keypoints.items():
        image = pycolmap.Image(name=f"v{image_id}.png", keypoints=np.array(xy), camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    ids = {}
    for k, (name, track) in enumerate(tracks.items()):
        ids[name] = rec.add_point3D(np.array([k, 0.0, 1.0]), pycolmap.Track())
        for image_id, idx in track:
            rec.add_observation(ids[name], pycolmap.TrackElement(image_id, idx))
    # label map columns: 0 wall, 2 floor, 3 ceiling, 4 (and the rest) other, 9 ignore
    row = np.array([1, 0, 2, 3, 0, 0, 0, 0, 0, 255], np.uint8)
    maps = {f"v{i}": np.tile(row, (10, 1)) for i in (1, 2, 3)}
    rec.write_binary(str(folder))
    return contract.read_colmap_model(folder), maps, ids


def test_track_vote_known_majority(tmp_path):
    rec, maps, ids = _hand_made_model(tmp_path)
    result = vote_point_labels(rec, maps)
    index = {int(pid): i for i, pid in enumerate(result.point_ids)}
    expect = {  # name -> (label, votes per class)
        "majority_wall": (1, [0, 2, 1, 0]),
        "ignored_twice": (3, [0, 0, 0, 1]),
        "no_valid_vote": (-1, [0, 0, 0, 0]),
        "tie_other_floor": (0, [1, 0, 1, 0]),  # tie -> lowest class index
        "edge_floor_vs_round": (2, [0, 0, 3, 0]),  # x = 2.99 is in column 2 (floor); rounding would say ceiling
        "outside_image": (1, [0, 1, 0, 0]),  # two keypoints outside the map cast no vote
    }
    for name, (label, votes) in expect.items():
        i = index[ids[name]]
        assert result.labels[i] == label, name
        assert result.votes[i].tolist() == votes, name
    assert result.xyz.shape == (6, 3) and np.all(np.diff(result.point_ids) > 0)
    assert result.class_counts() == {"other": 1, "wall": 2, "floor": 1, "ceiling": 1, "unlabelled": 1}

    # a callable source returning None for an image skips it: without v3, majority_wall has no floor vote
    partial = vote_point_labels(rec, lambda stem: maps[stem] if stem != "v3" else None)
    assert partial.votes[index[ids["majority_wall"]]].tolist() == [0, 2, 0, 0]
    with raises_naming("v1", "label map has shape (10, 9)"):
        vote_point_labels(rec, {"v1": maps["v1"][:, :9]})


def test_track_vote_arrays_ignore_unknown_point_ids():
    label_map = np.full((4, 4), 2, np.uint8)
    views = [("a", np.array([[0.5, 0.5], [1.5, 1.5], [2.5, 2.5]]), np.array([7, -1, 99]))]
    result = vote_point_labels_from_views(np.array([7, 3]), np.zeros((2, 3)), views, {"a": label_map})
    assert result.point_ids.tolist() == [3, 7] and result.labels.tolist() == [-1, 2]
    assert labels_at_keypoints(label_map, np.array([[np.nan, 1.0], [3.99, 3.99], [4.0, 0.0]])).tolist() == [255, 2, 255]
    with raises_naming("a", "outside 0-3"):
        vote_point_labels_from_views(np.array([7]), np.zeros((1, 3)), views, {"a": np.full((4, 4), 5, np.uint8)})


def _true_class(xyz: np.ndarray) -> np.ndarray:
    on_cabinet = np.all((xyz >= CABINET_MIN - 1e-3) & (xyz <= CABINET_MAX + 1e-3), axis=1) & (xyz[:, 1] < 2.0 - 1e-3)
    return np.where(on_cabinet, 0, np.where(xyz[:, 2] < 1e-3, 2, np.where(xyz[:, 2] > ROOM_MAX[2] - 1e-3, 3, 1)))


def test_track_vote_on_tiny_scene_recovers_true_classes(tiny_scene):
    rec = contract.read_colmap_model(tiny_scene / "sparse/0")
    files = contract.list_map_files(tiny_scene / "semantics")
    result = vote_point_labels(rec, lambda stem: contract.read_semantics(files[stem], HW)[0])
    agreement = float(np.mean(result.labels == _true_class(result.xyz)))
    assert (result.labels >= 0).all() and agreement > 0.95, agreement
    counts = result.class_counts()
    assert min(counts[name] for name in contract.CLASS_NAMES) > 0, counts


def test_palette_label_png_gives_indices(tmp_path):
    from PIL import Image

    labels = np.random.default_rng(3).integers(0, 4, HW).astype(np.uint8)
    labels[0, 0] = 255
    image = Image.fromarray(labels, mode="P")
    image.putpalette([0, 0, 0, 255, 0, 0, 0, 255, 0, 0, 0, 255] + [9] * (252 * 3))
    image.save(tmp_path / "pal.png")
    read, _ = contract.read_semantics(tmp_path / "pal.png", HW)
    np.testing.assert_array_equal(read, labels)


def test_jpeg_with_trailing_bytes_is_accepted(tmp_path):
    path = tmp_path / "a.jpg"
    assert cv2.imwrite(str(path), np.full(HW + (3,), 90, np.uint8))
    path.write_bytes(path.read_bytes() + b"\0" * 200)  # some cameras append data after the end marker
    assert contract.read_image(path).shape == HW + (3,)


def test_legacy_model_without_rigs_and_frames(make_tiny_scene):
    for text_model in (False, True):
        scene = make_tiny_scene(text_model=text_model)
        ext = "txt" if text_model else "bin"
        for name in ("rigs", "frames"):
            (scene / f"sparse/0/{name}.{ext}").unlink()
        model = contract.read_colmap_model(scene / "sparse/0")
        assert len(model.views) == 4 and len(model.point_ids) > 50
        assert contract.validate_scene(scene).ok
