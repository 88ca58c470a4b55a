"""The dataparser's typed scene metadata (labels voted, priors listed) and the scene kind a method trains with."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract import SceneDataError, resolve_scene_kind
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
from atlasgs_ns.data.resize import resize_labels
from atlasgs_ns.data.scene_metadata import SCENE_METADATA_KEY, SceneMetadata, scene_metadata
from atlasgs_ns.data.tracks import vote_point_labels_from_views


def _scene(outputs) -> SceneMetadata:
    return scene_metadata(outputs.metadata)


@pytest.mark.parametrize("factor", [1, 2])
def test_training_split_carries_the_track_vote_of_every_sfm_point(make_tiny_scene, factor):
    scene = make_tiny_scene(n_images=6, hw=(48, 64))
    parser = AtlasGSDataParserConfig(data=scene, eval_mode="interval", eval_interval=3, downscale_factor=factor).setup()
    train = _scene(parser.get_dataparser_outputs("train"))
    assert set(parser.get_dataparser_outputs("train").metadata) == {SCENE_METADATA_KEY, "points3D_xyz", "points3D_rgb"}
    # the same vote from pycolmap's reading of the tracks, over the training views only, keypoints and maps
    # downscaled alike
    rec = pycolmap.Reconstruction(str(scene / "sparse/0"))
    files = contract.list_map_files(scene / "semantics")
    train_views = []
    for image in (rec.images[i] for i in sorted(rec.images)):
        observed = image.get_observation_points2D()
        if Path(image.name).stem in train.image_stems:
            train_views.append((Path(image.name).stem, np.array([p.xy for p in observed]).reshape(-1, 2) / factor,
                                np.array([p.point3D_id for p in observed], dtype=np.int64)))

    def labels(stem):
        full, _ = contract.read_semantics(files[stem], (48, 64))
        return resize_labels(full, (48 // factor, 64 // factor)) if factor > 1 else full

    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    expected = vote_point_labels_from_views(point_ids, np.zeros((len(point_ids), 3)), train_views, labels)
    np.testing.assert_array_equal(train.points.ids.numpy(), expected.point_ids)
    np.testing.assert_array_equal(train.points.labels.numpy(), expected.labels)
    assert (train.points.labels >= 0).sum() > 0.5 * len(train.points.labels)
    assert train.priors.has_semantics and train.priors.has_depth and train.priors.has_normals
    assert [Path(p).stem for p in train.priors.depth] == train.image_stems
    assert train.scene_kind == "indoor" and train.depth_prior_kind == "depth" and train.downscale_factor == factor
    assert train.camera_centres.shape == (len(train.image_stems), 3)
    held_out = _scene(parser.get_dataparser_outputs("test"))
    assert held_out.points.labels is None and held_out.image_stems == ["img_000", "img_003"]


def test_scene_without_a_kind_has_none(make_tiny_scene, tmp_path):
    no_json = make_tiny_scene(n_images=4, scene_json=False)
    parse = lambda scene: _scene(AtlasGSDataParserConfig(data=scene, eval_mode="all").setup().get_dataparser_outputs())
    assert parse(no_json).scene_kind is None
    kindless = make_tiny_scene(n_images=4)
    (kindless / "scene.json").write_text(json.dumps({"units": "meters", "depth_prior": "depth"}))
    meta = contract.read_scene_json(kindless)
    assert meta.kind == "indoor" and meta.declared_kind is None
    assert parse(kindless).scene_kind is None


def test_other_dataparsers_are_refused_by_name():
    with pytest.raises(ValueError, match="atlasgs-data dataparser"):
        scene_metadata({"points3D_xyz": None})


def test_scene_kind_agrees_or_names_the_method_to_use(tmp_path):
    path = tmp_path / "scene.json"
    assert resolve_scene_kind("indoor", None, path) == "indoor"
    assert resolve_scene_kind("urban", None, path) == "urban"
    assert resolve_scene_kind("urban", "urban", path) == "urban"
    with pytest.raises(SceneDataError) as err:
        resolve_scene_kind("indoor", "urban", path, "atlasgs")
    message = str(err.value)
    assert message.startswith(f"{path}: ") and '"kind" is "urban" but atlasgs trains indoor scenes' in message
    assert "`ns-train atlasgs-urban`" in message and "--pipeline.model.scene-kind urban" in message
    with pytest.raises(SceneDataError, match=r"atlasgs-urban trains urban scenes .*`ns-train atlasgs`"):
        resolve_scene_kind("urban", "indoor", path, "atlasgs-urban")


def _pipeline(config):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return config.pipeline.setup(device="cpu", test_mode="val")


def test_urban_scene_with_an_indoor_method_fails_before_anything_is_written(make_tiny_scene, tmp_path):
    from atlasgs_ns.configs.method_configs import build_trainer_config

    scene = make_tiny_scene(n_images=4, hw=(48, 64), scene_kind="urban")
    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = scene
    config.output_dir = tmp_path / "outputs"
    config.set_timestamp()
    with pytest.raises(SceneDataError, match=r"scene\.json: \"kind\" is \"urban\" but atlasgs-small trains indoor"):
        config.save_config()
    assert not (tmp_path / "outputs").exists()
    with pytest.raises(SceneDataError, match="scene.json"):  # also where no ns-train check ran before
        _pipeline(config)
    config.pipeline.model.scene_kind = "urban"  # the escape the message names: this preset, urban planes
    config.check_scene()
    model = _pipeline(config).model
    assert model.scene_kind == "urban" and not model.planes.has_ceiling


@pytest.mark.parametrize("method, kind", [("atlasgs-small", "indoor"), ("atlasgs-urban", "urban")])
def test_scene_without_scene_json_takes_the_method_kind(make_tiny_scene, tmp_path, method, kind):
    from atlasgs_ns.configs.method_configs import build_trainer_config

    scene = make_tiny_scene(n_images=4, hw=(48, 64), scene_json=False)
    config = build_trainer_config(method, kind)
    config.pipeline.datamanager.data = scene
    config.check_scene()
    if method != "atlasgs-small":  # the GPU presets: build the model on the CPU with the torch rasterizer
        config.machine.device_type = "cpu"
        config.pipeline.model.rasterizer.backend = "torch"
        config.pipeline.model.rasterizer.compile = False
        config.pipeline.datamanager.dataparser.downscale_factor = 1
    model = _pipeline(config).model
    assert model.scene_kind == kind and model.planes.has_ceiling == (kind == "indoor")
