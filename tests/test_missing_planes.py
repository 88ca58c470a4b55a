"""A ceiling without SfM points: taken from the aligned depth priors at the start, and a run that still ends without
a plane its scene kind has says so (warning, status in the run's outputs)."""

from __future__ import annotations

import dataclasses
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from atlasgs_ns.atlanta.init import PlaneInitConfig, PlaneInitWarning, estimate_planes, fill_missing_planes
from atlasgs_ns.atlanta.planes import PlaneIndicators
from atlasgs_ns.model.structure import (MissingPlaneWarning, StructureConfig, build_plane_indicators, planes_status,
                                        warn_missing_planes)

CFG = PlaneInitConfig(ransac_backend="numpy")


def _room_points(rng, n_floor=300, n_ceiling=300, ceiling_height=2.5, noise=0.005):
    floor = np.column_stack([rng.uniform(-2, 2, (n_floor, 2)), rng.normal(0.0, noise, n_floor)])
    ceiling = np.column_stack([rng.uniform(-2, 2, (n_ceiling, 2)), ceiling_height + rng.normal(0.0, noise, n_ceiling)])
    return floor, ceiling


def _quiet_sfm_planes(xyz, labels, cameras):
    """The SfM estimate, its warnings (missing planes) silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate_planes(xyz, labels, cameras, config=CFG)


def test_a_ceiling_without_sfm_points_comes_from_the_prior_points():
    rng = np.random.default_rng(0)
    floor, _ = _room_points(rng)
    cameras = np.array([[0.0, 0.0, 1.4], [1.0, 0.0, 1.3]])
    with pytest.warns(PlaneInitWarning, match="only 0 ceiling points"):
        sfm = estimate_planes(floor, np.full(len(floor), 2), cameras, config=CFG)
    assert sfm.valid_floor and not sfm.valid_ceiling
    prior_floor, prior_ceiling = _room_points(rng, noise=0.01)
    xyz = np.concatenate([prior_floor + [0, 0, 0.03], prior_ceiling])  # the prior's floor is 3 cm off: unused
    labels = np.r_[np.full(len(prior_floor), 2), np.full(len(prior_ceiling), 3)]
    filled = fill_missing_planes(sfm, xyz, labels, cameras, config=CFG)
    assert abs(filled.ceiling_offset - 2.5) < 0.005
    assert filled.floor_offset == sfm.floor_offset and np.array_equal(filled.gravity, sfm.gravity)
    assert any("ceiling height from the depth priors" in w for w in filled.warnings)
    assert fill_missing_planes(filled, xyz, labels, cameras, config=CFG) is filled  # nothing missing: unchanged


def test_prior_points_that_disagree_on_a_height_give_no_ceiling():
    rng = np.random.default_rng(1)
    floor, _ = _room_points(rng)
    cameras = np.array([[0.0, 0.0, 1.4]])
    sfm = _quiet_sfm_planes(floor, np.full(len(floor), 2), cameras)
    scattered = np.column_stack([rng.uniform(-2, 2, (300, 2)), rng.uniform(2.0, 3.0, 300)])
    with pytest.warns(PlaneInitWarning, match="ceiling points agree on one height"):
        filled = fill_missing_planes(sfm, scattered, np.full(300, 3), cameras, config=CFG)
    assert filled.ceiling_offset is None


def test_without_sfm_gravity_all_planes_come_from_the_prior_points():
    rng = np.random.default_rng(2)
    floor, ceiling = _room_points(rng)
    cameras = np.array([[0.0, 0.0, 1.4]])
    sfm = _quiet_sfm_planes(np.zeros((0, 3)), np.zeros(0), cameras)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        filled = fill_missing_planes(sfm, np.concatenate([floor, ceiling]),
                                     np.r_[np.full(len(floor), 2), np.full(len(ceiling), 3)], cameras, config=CFG)
    assert sfm.gravity is None
    assert filled.gravity @ np.array([0.0, 0.0, 1.0]) > 0.999
    assert abs(filled.floor_offset) < 0.005 and abs(filled.ceiling_offset - 2.5) < 0.005


def test_the_dataparsers_prior_points_give_the_ceiling_sfm_lacks(make_tiny_scene):
    """The tiny room (ceiling at z = 2.5 m): its SfM points' ceiling votes removed, the indicators still start with
    the ceiling, from the aligned priors' ceiling pixels."""
    from atlasgs_ns.atlanta.frames import planes_to_original
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig

    scene = make_tiny_scene(n_images=4, hw=(96, 128))
    outputs = AtlasGSDataParserConfig(data=scene, eval_mode="all").setup().get_dataparser_outputs("train")
    meta = outputs.metadata["atlasgs_scene"]
    assert meta.prior_plane_points is not None and set(meta.prior_plane_points.labels.tolist()) == {2, 3}
    labels = meta.points.labels.clone()
    labels[labels == 3] = -1
    no_ceiling = dataclasses.replace(meta, points=dataclasses.replace(meta.points, labels=labels))
    config = StructureConfig(init=CFG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        without = build_plane_indicators(dataclasses.replace(no_ceiling, prior_plane_points=None), "indoor", config)
        planes = build_plane_indicators(no_ceiling, "indoor", config)
    assert not without.ceiling_ok  # what SfM alone gives
    assert planes.ceiling_ok and planes.floor_ok
    original = planes_to_original(planes.to_estimate(), meta.dataparser_transform, meta.dataparser_scale)
    assert abs(original.ceiling_offset - 2.5) < 0.02


def _indicators(ceiling: bool, has_ceiling: bool = True) -> PlaneIndicators:
    planes = PlaneIndicators(has_ceiling=has_ceiling)
    planes.valid_gravity.fill_(True)
    planes.valid_floor.fill_(True)
    if has_ceiling:
        planes.valid_ceiling.fill_(ceiling)
    planes.refresh_valid_flags()
    return planes


def test_a_missing_ceiling_is_named_and_warned_about_loudly():
    status = planes_status(_indicators(ceiling=False))
    assert status == {"gravity": True, "floor": True, "ceiling": False, "missing": ["ceiling"]}
    said = []
    with pytest.warns(MissingPlaneWarning, match="no ceiling plane"):
        warn_missing_planes(status, say=said.append)
    assert said and "WARNING" in said[0]
    urban = planes_status(_indicators(ceiling=False, has_ceiling=False))
    assert urban["ceiling"] is None and urban["missing"] == []  # a scene kind without a ceiling lacks nothing
    assert planes_status(_indicators(ceiling=True))["missing"] == []
    assert planes_status(_indicators(ceiling=False), enabled=False) == {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_missing_planes(planes_status(_indicators(ceiling=True)), say=said.append)  # silent when complete


def test_training_ends_with_the_warning_and_export_and_measure_record_the_status(monkeypatch):
    from nerfstudio.engine.trainer import Trainer

    from atlasgs_ns.bench.train_and_measure import _plane_status
    from atlasgs_ns.engine.trainer import AtlasGSTrainer
    from atlasgs_ns.export.mesh_export import learned_plane_status

    planes = _indicators(ceiling=False)
    structure = SimpleNamespace(status=lambda: planes_status(planes))
    model = SimpleNamespace(structure=structure)
    monkeypatch.setattr(Trainer, "train", lambda self: None)
    trainer = AtlasGSTrainer.__new__(AtlasGSTrainer)
    trainer.config = SimpleNamespace(max_num_iterations=10)
    trainer._start_step = 0
    trainer.pipeline = SimpleNamespace(model=model)
    with pytest.warns(MissingPlaneWarning):
        trainer.train()
    assert _plane_status(model)["planes"]["missing"] == ["ceiling"]
    with pytest.warns(MissingPlaneWarning):
        assert learned_plane_status(SimpleNamespace(model=model))["ceiling"] is False
    assert learned_plane_status(SimpleNamespace(model=SimpleNamespace())) == {}  # splatfacto: no indicators
