"""The atlasgs-data dataparser, dataset and datamanager on tiny contract scenes."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.data.datamanager import AtlasGSDatamanagerConfig
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, normalised_to_original, split_indices
from atlasgs_ns.data.dataset import AtlasGSDataset


def _parse(scene: Path, split: str = "train", **options):
    config = AtlasGSDataParserConfig(data=scene, eval_mode="all", **options)
    return config.setup().get_dataparser_outputs(split=split)


def _opengl_c2w_to_opencv_w2c(c2w: torch.Tensor) -> np.ndarray:
    m = np.eye(4)
    m[:3, :4] = c2w.double().numpy()
    m[:3, 1:3] *= -1
    return np.linalg.inv(m)


@pytest.mark.parametrize(
    "layout, orientation",
    [({}, "up"), ({"text_model": True}, "up"), ({"colmap_layout": True}, "up"), ({}, "pca"), ({}, "vertical")],
)
def test_poses_and_points_map_back_to_original_frame(make_tiny_scene, layout, orientation):
    scene = make_tiny_scene(n_images=6, **layout)
    outputs = _parse(scene, orientation_method=orientation)
    if orientation == "pca":  # the camera centres' principal axes are not the world axes: a real rotation
        assert not torch.allclose(outputs.dataparser_transform[:3, :3], torch.eye(3), atol=1e-3)
    sparse = scene / ("colmap/sparse/0" if layout.get("colmap_layout") else "sparse/0")
    rec = pycolmap.Reconstruction(str(sparse))
    by_stem = {Path(img.name).stem: img for img in rec.images.values()}
    transform, scale = outputs.dataparser_transform, outputs.dataparser_scale
    assert scale != 1.0 and transform[:3, 3].abs().max() > 1e-3  # a real normalisation happened

    # poses: undo nerfstudio's transform and compare with COLMAP's world->camera
    c2w = outputs.cameras.camera_to_worlds.clone().double()
    c2w[:, :3, 3] /= scale
    rotation, translation = transform[:3, :3].double(), transform[:3, 3].double()
    for i, path in enumerate(outputs.image_filenames):
        original = torch.eye(4, dtype=torch.float64)
        original[:3, :3] = rotation.T @ c2w[i, :3, :3]
        original[:3, 3] = rotation.T @ (c2w[i, :3, 3] - translation)
        w2c = _opengl_c2w_to_opencv_w2c(original[:3, :4])
        expected = by_stem[path.stem].cam_from_world().matrix()
        np.testing.assert_allclose(w2c[:3, :4], expected, atol=1e-5)

    # points
    back = normalised_to_original(outputs.metadata["points3D_xyz"].double(), transform.double(), scale)
    ids = outputs.metadata["atlasgs_scene"].points.ids.numpy()
    expected_xyz = np.stack([rec.points3D[int(i)].xyz for i in ids])
    np.testing.assert_allclose(back.numpy(), expected_xyz, atol=1e-5)


def test_observations_index_train_images_and_points(make_tiny_scene):
    scene = make_tiny_scene(n_images=8)
    config = AtlasGSDataParserConfig(data=scene, eval_mode="interval", eval_interval=4)
    outputs = config.setup().get_dataparser_outputs(split="train")
    assert len(outputs.image_filenames) == 6  # images 0 and 4 held out
    obs = outputs.metadata["atlasgs_scene"].points.observations
    assert obs.image_index.max() < 6 and obs.point_index.max() < len(outputs.metadata["points3D_xyz"])
    assert obs.xy.shape == (obs.point_index.shape[0], 2) and obs.xy.shape[0] > 0


def test_split_indices_interval_and_errors():
    split = split_indices(10, "interval", 5)
    assert split["val"].tolist() == [0, 5] and 0 not in split["train"].tolist() and len(split["train"]) == 8
    with pytest.raises(ValueError, match="eval_interval"):
        split_indices(10, "interval", 1)


def test_missing_optional_folders_warn_and_drop_keys(make_tiny_scene):
    scene = make_tiny_scene(semantics=None, depth=False)
    with pytest.warns(UserWarning) as record:
        outputs = _parse(scene)
    messages = " ".join(str(w.message) for w in record)
    assert "semantics" in messages and "depth_priors" in messages
    priors = outputs.metadata["atlasgs_scene"].priors
    assert priors.semantics is None and priors.depth is None and priors.has_normals
    assert outputs.metadata["atlasgs_scene"].points.labels is None  # nothing to vote with
    dataset = AtlasGSDataset(outputs)
    data = dataset[0]
    assert "semantics" not in data and "mono_depth" not in data and data["mono_normal"].shape[-1] == 3


def test_incomplete_map_folder_is_an_error(make_tiny_scene):
    scene = make_tiny_scene(n_images=4)
    victim = sorted((scene / "depth_priors").iterdir())[1]
    victim.unlink()
    with pytest.raises(SceneDataError, match=r"depth_priors.*incomplete"):
        _parse(scene)


def test_missing_scene_folder_names_it(tmp_path):
    with pytest.raises(SceneDataError, match="does not exist"):
        _parse(tmp_path / "nope")


@pytest.mark.parametrize("factor", [1, 2])
def test_dataset_maps_stay_aligned_with_images(make_tiny_scene, factor):
    """The tiny scene's colours are a function of the class, so labels can be checked against the image."""
    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    outputs = _parse(scene, downscale_factor=factor)
    dataset = AtlasGSDataset(outputs)
    data = dataset[1]
    h, w = 48 // factor, 64 // factor
    assert data["image"].shape == (h, w, 3)
    assert data["semantics"].shape == (h, w) and data["semantics"].dtype == torch.uint8
    assert data["mono_depth"].shape == (h, w, 1) and data["mono_depth_valid"].dtype == torch.bool
    assert data["mono_normal"].shape == (h, w, 3) and data["mono_normal_valid"].shape == (h, w, 1)
    assert int(dataset.cameras.width[1]) == w and int(dataset.cameras.height[1]) == h

    # Alignment: per class, image colours are far more alike within the class than across classes.
    image = data["image"].reshape(-1, 3)
    labels = data["semantics"].reshape(-1).long()
    means = {c: image[labels == c].mean(0) for c in labels.unique().tolist() if (labels == c).sum() > 10}
    assert len(means) >= 3
    for c, mean in means.items():
        inside = (image[labels == c] - mean).norm(dim=-1).median()
        others = [(image[labels == c] - m).norm(dim=-1).median() for o, m in means.items() if o != c]
        assert inside < min(others), f"class {c} colours do not line up with its labels"

    # Normals of valid pixels stay unit length and face the camera (n . viewing ray < 0, OpenCV frame).
    valid = data["mono_normal_valid"][..., 0]
    normals = data["mono_normal"][valid]
    assert torch.allclose(normals.norm(dim=-1), torch.ones(len(normals)), atol=1e-4)
    cam = dataset.cameras[1]
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    rays = torch.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, torch.ones_like(u)], -1)[valid]
    assert ((normals * rays).sum(-1) < 0).float().mean() > 0.98


def test_downscaled_depth_is_area_average_of_valid_pixels(make_tiny_scene):
    scene = make_tiny_scene(n_images=2, hw=(48, 64))
    full = AtlasGSDataset(_parse(scene))[0]["mono_depth"][..., 0]
    half = AtlasGSDataset(_parse(scene, downscale_factor=2))[0]["mono_depth"][..., 0]
    pooled = torch.nn.functional.avg_pool2d(full[None, None], 2)[0, 0]
    torch.testing.assert_close(half, pooled, atol=1e-4, rtol=1e-4)


def test_datamanager_moves_every_map_to_device(make_tiny_scene):
    scene = make_tiny_scene(n_images=4)
    config = AtlasGSDatamanagerConfig(dataparser=AtlasGSDataParserConfig(data=scene, eval_mode="all"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        manager = config.setup(device="cpu")
    camera, batch = manager.next_train(0)
    assert camera.shape == (1,)
    for key in ("image", "semantics", "mono_depth", "mono_depth_valid", "mono_normal", "mono_normal_valid"):
        assert key in batch and batch[key].device.type == "cpu"
    _, eval_batch = manager.next_eval_image(0)
    assert eval_batch["semantics"].shape == eval_batch["image"].shape[:2]


def _parse_interval(scene: Path, split: str = "train"):
    config = AtlasGSDataParserConfig(data=scene, eval_mode="interval", eval_interval=2)
    return config.setup().get_dataparser_outputs(split=split)


@pytest.mark.parametrize("folder", ["depth_priors", "normal_priors", "semantics", "images"])
def test_broken_file_of_a_held_out_view_is_reported_before_training(make_tiny_scene, folder):
    """img_000 is held out (every 2nd view): training never reads its maps, the up-front check does."""
    scene = make_tiny_scene(n_images=4)
    victim = next(p for p in (scene / folder).iterdir() if p.stem == "img_000")
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    assert 0 not in split_indices(4, "interval", 2)["train"]
    with pytest.raises(SceneDataError, match="truncated") as info:
        _parse_interval(scene)
    assert str(victim) in str(info.value)


def test_map_of_the_wrong_layout_is_reported_from_its_header(make_tiny_scene):
    scene = make_tiny_scene(n_images=4)
    np.save(scene / "normal_priors/img_002.npy", np.zeros((24, 32), np.float32))  # [H, W], not [H, W, 3]
    np.save(scene / "depth_priors/img_000.npy", np.ones((24, 32), np.int32))  # integers
    with pytest.raises(SceneDataError, match=r"img_000\.npy: wrong dtype int32.*and 1 more problem"):
        _parse_interval(scene)
    from atlasgs_ns.data import contract

    report = contract.validate_scene(scene, decode=False)
    assert sorted(Path(p.path).name for p in report.problems) == ["img_000.npy", "img_002.npy"]
    assert any("wrong shape (24, 32): expected [H, W, 3] normals" in str(p) for p in report.problems)
    # a folder the run does not load is not checked either
    config = AtlasGSDataParserConfig(data=scene, eval_mode="all", load_normal_priors=False, load_depth_priors=False)
    assert config.setup().get_dataparser_outputs(split="train").metadata["atlasgs_scene"].priors.normals is None


def test_trainer_config_checks_the_scene_before_writing(tmp_path):
    from atlasgs_ns.configs.method_configs import build_trainer_config

    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = tmp_path / "nonexistent"
    config.output_dir = tmp_path / "outputs"
    config.set_timestamp()
    with pytest.raises(SceneDataError, match="nonexistent: scene folder does not exist"):
        config.save_config()
    assert not (tmp_path / "outputs").exists()
