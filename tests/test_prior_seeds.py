"""Depth-prior seed points: alignment to the SfM depths, back-projection onto the true surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import pytest

from atlasgs_ns.data.contract.sparse_model import read_colmap_model
from atlasgs_ns.data.prior_seeds import cloud_references, depth_prior_seed_points, sfm_references, thin_to_cells
from scene_factory import CABINET_MAX, CABINET_MIN, ROOM_MAX, ROOM_MIN


def _distance_to_scene(points: np.ndarray) -> np.ndarray:
    """Distance of points inside the room to the nearest room face or cabinet face."""
    to_room = np.minimum(np.abs(points - ROOM_MIN), np.abs(points - ROOM_MAX)).min(1)
    centre, half = (CABINET_MIN + CABINET_MAX) / 2, (CABINET_MAX - CABINET_MIN) / 2
    q = np.abs(points - centre) - half
    sdf = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)
    return np.minimum(to_room, np.abs(sdf))


def _seed(scene: Path, kind: str, stride: int = 4, **kwargs):
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    ext = next((scene / "depth_priors").iterdir()).suffix
    priors = [scene / "depth_priors" / f"{Path(v.name).stem}{ext}" for v in views]
    images = [scene / "images" / f"{Path(v.name).stem}.png" for v in views]
    return depth_prior_seed_points(model, views, priors, images, kind, stride, **kwargs)


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_seeds_lie_on_the_true_surface(make_tiny_scene, kind):
    scene = make_tiny_scene(n_images=4, hw=(48, 64), depth_kind=kind)
    xyz, rgb, alignments = _seed(scene, kind)
    assert all(a is not None and a.relative_error < 1e-3 for a in alignments)
    grid = 4 * 12 * 16  # 4 views, every 4th pixel of 48x64; the 2-98 % depth band drops about 4 %
    assert xyz.shape[1] == 3 and 0.9 * grid < len(xyz) <= grid
    assert rgb.shape == xyz.shape and rgb.dtype == np.uint8
    assert np.percentile(_distance_to_scene(xyz), 99) < 0.005  # metres


def test_a_prior_that_is_not_affine_in_depth_adds_nothing(make_tiny_scene):
    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    first = sorted((scene / "depth_priors").iterdir())[0]
    prior = np.load(first)
    np.save(first, np.random.default_rng(1).uniform(0.5, 3.0, prior.shape).astype(np.float32))
    xyz_all, _, alignments = _seed(scene, "depth")
    assert alignments[0] is None or alignments[0].relative_error > 0.1
    assert all(a.relative_error < 1e-3 for a in alignments[1:])
    assert np.percentile(_distance_to_scene(xyz_all), 99) < 0.005


def test_thinning_keeps_the_mean_of_each_cell():
    xyz = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.04], [0.06, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    rgb = np.array([[10, 20, 30], [20, 40, 50], [1, 2, 3], [7, 8, 9]], dtype=np.uint8)
    thinned, colours = thin_to_cells(xyz, rgb, 0.05)
    np.testing.assert_allclose(thinned, [[0.02, 0.02, 0.025], xyz[2], xyz[3]])
    assert colours.tolist() == [[15, 30, 40], [1, 2, 3], [7, 8, 9]]
    with pytest.raises(ValueError, match="cell size"):
        thin_to_cells(xyz, rgb, 0.0)


def test_dataparser_adds_seeds_in_the_normalised_frame(make_tiny_scene):
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, normalised_to_original

    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    parser = AtlasGSDataParserConfig(data=scene, eval_mode="all", depth_seed_stride=4, depth_seed_cell_m=0.05).setup()
    outputs = parser.get_dataparser_outputs("train")
    seeds = outputs.metadata["atlasgs_scene"].prior_seeds.xyz
    assert seeds.shape[0] > 100 and outputs.metadata["atlasgs_scene"].prior_seeds.rgb.shape == seeds.shape
    original = normalised_to_original(seeds, outputs.dataparser_transform, outputs.dataparser_scale).numpy()
    assert np.percentile(_distance_to_scene(original), 99) < 0.005
    cells = np.floor(original / 0.05).astype(int)
    assert len(np.unique(cells, axis=0)) == len(cells)  # one seed per 5 cm cell (cell means stay inside)
    test_outputs = parser.get_dataparser_outputs("test")
    assert test_outputs.metadata["atlasgs_scene"].prior_seeds is None  # only the training split seeds anchors


def test_seeding_without_depth_priors_is_a_clear_error(make_tiny_scene):
    from atlasgs_ns.data.contract import SceneDataError
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig

    scene = make_tiny_scene(n_images=4, hw=(48, 64), depth=False)
    parser = AtlasGSDataParserConfig(data=scene, eval_mode="all", depth_seed_stride=4).setup()
    with pytest.raises(SceneDataError, match="depth_priors.*needs the depth priors"):
        parser.get_dataparser_outputs("train")


def test_views_without_sfm_points_are_aligned_to_the_seeds_of_the_others(make_tiny_scene):
    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    views[1].keypoint_point_ids[:] = -1  # as if SfM had matched nothing in this view (a bare wall)
    priors = [scene / "depth_priors" / f"{Path(v.name).stem}.npy" for v in views]
    images = [scene / "images" / f"{Path(v.name).stem}.png" for v in views]
    xyz, _, alignments = depth_prior_seed_points(model, views, priors, images, "depth", 4)
    assert [a.reference for a in alignments] == ["sfm", "seeds", "sfm", "sfm"]
    assert alignments[1].relative_error < 0.01
    assert np.percentile(_distance_to_scene(xyz), 99) < 0.005
    alone, _, none_aligned = depth_prior_seed_points(model, views[1:2], priors[1:2], images[1:2], "depth", 4)
    assert len(alone) == 0 and none_aligned == [None]  # nothing to align to: no seeds, no guess


def test_cloud_references_take_the_middle_of_the_front_surface_not_its_nearest_point():
    """A plane 2 m in front of the camera whose seeds scatter by +-4 % of the depth, a second plane 3 m away
    behind it: each block's reference depth is the front plane's, unbiased by the scatter."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
    view = SimpleNamespace(world_to_camera=np.eye(4), K=K, width=64, height=48)
    pix = np.stack([rng.uniform(1, 63, 20000), rng.uniform(1, 47, 20000)], 1)
    rays = np.concatenate([(pix - K[:2, 2]) / 50.0, np.ones((20000, 1))], 1)
    front = rays[:12000] * (2.0 * (1 + rng.uniform(-0.04, 0.04, 12000)))[:, None]
    behind = rays[12000:] * 3.0
    xy, z = cloud_references(view, np.concatenate([front, behind]))
    assert len(z) == 8 * 6  # one reference per 8-pixel block
    assert np.all(z < 2.1) and abs(np.median(z) - 2.0) < 0.01
    nearest = cloud_references(view, np.concatenate([front, behind]), front_layer=0.0)[1]  # the nearest point
    assert np.median(nearest) < 1.93


def test_the_model_builds_anchors_from_sfm_points_and_seeds(make_tiny_scene, tmp_path):
    import warnings

    from atlasgs_ns.configs.method_configs import build_trainer_config
    from atlasgs_ns.model.voxel_grid import unique_voxel_centres

    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    counts = {}
    for stride in (0, 4):
        config = build_trainer_config("atlasgs-small", "indoor")
        config.pipeline.datamanager.data = scene
        config.pipeline.datamanager.dataparser.downscale_factor = 1
        config.pipeline.datamanager.dataparser.depth_seed_stride = stride
        config.output_dir = tmp_path / f"runs_{stride}"
        config.vis = "tensorboard"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pipeline = config.pipeline.setup(device="cpu", test_mode="val")
        model, metadata = pipeline.model, pipeline.datamanager.train_dataparser_outputs.metadata
        expected = unique_voxel_centres(
            torch.cat([metadata["points3D_xyz"]] + ([metadata["atlasgs_scene"].prior_seeds.xyz] if stride else [])),
            model.voxel_size)
        torch.testing.assert_close(model.anchor_params["anchors"].data, expected)
        counts[stride] = model.num_anchors
    assert counts[4] > counts[0]  # seeds add anchors where the (here dense) SfM points left cells empty


@pytest.mark.parametrize("stride", [0, 4])
def test_dataparser_aligns_each_training_prior_to_the_normalised_depth(make_tiny_scene, stride):
    """The depth loss's fixed targets: a * prior + b is the image's z-depth in the normalised frame."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig

    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    parser = AtlasGSDataParserConfig(data=scene, eval_mode="all", depth_seed_stride=stride).setup()
    outputs = parser.get_dataparser_outputs("train")
    meta = outputs.metadata["atlasgs_scene"]
    assert (meta.prior_seeds is None) == (stride == 0)
    alignment = meta.prior_alignment
    assert alignment.scale_shift.shape == (4, 2) and bool(alignment.usable.all())
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    row_of_id = {int(pid): row for row, pid in enumerate(model.point_ids)}
    for i, (view, path) in enumerate(zip(views, meta.priors.depth)):
        prior, valid = contract.read_depth_prior(path, (view.height, view.width))
        a, b = alignment.scale_shift[i].tolist()
        xy, z = sfm_references(view, model.points_xyz, row_of_id)
        px = np.clip(np.floor(xy).astype(int), 0, [view.width - 1, view.height - 1])
        ok = valid[px[:, 1], px[:, 0]]
        predicted = a * prior[px[ok, 1], px[ok, 0]] + b
        true = outputs.dataparser_scale * z[ok]
        assert np.median(np.abs(predicted - true) / true) < 0.02
    assert parser.get_dataparser_outputs("test").metadata["atlasgs_scene"].prior_alignment is None


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_export_prior_points_reuse_the_dataparsers_alignments(make_tiny_scene, kind):
    """The exporter's prior points back-project the dataparser's alignments (converted back to the metric frame)
    instead of fitting them again: the same alignments and the same points as the refit, and a view the
    dataparser could not use gives none."""
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
    from atlasgs_ns.data.prior_seeds import aligned_prior_points
    from atlasgs_ns.export.render_views import metric_prior_alignments
    from atlasgs_ns.export.scene_defaults import input_scene_box

    scene = make_tiny_scene(n_images=4, hw=(48, 64), depth_kind=kind)
    outputs = AtlasGSDataParserConfig(data=scene, eval_mode="all").setup().get_dataparser_outputs("train")
    meta = outputs.metadata["atlasgs_scene"]
    assert abs(float(meta.dataparser_scale) - 1.0) > 0.05  # the unit conversion is exercised
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    refit, _, fitted = depth_prior_seed_points(model, views, meta.priors.depth, None, kind, 4)
    reused = metric_prior_alignments(meta)
    for mine, theirs in zip(reused, fitted):
        assert mine.scale == pytest.approx(theirs.scale, rel=1e-3) and mine.shift == pytest.approx(
            theirs.shift, rel=1e-3, abs=1e-4)
    xyz = aligned_prior_points(views, meta.priors.depth, reused, kind, 4)
    assert abs(len(xyz) - len(refit)) <= 0.02 * len(refit) and len(xyz) > 100
    assert np.median(_distance_to_scene(xyz)) < 0.01
    centres = np.stack([np.linalg.inv(v.world_to_camera)[:3, 3] for v in views])
    box_refit = input_scene_box(model.points_xyz, refit, centres)
    box_reused = input_scene_box(model.points_xyz, xyz, centres)
    assert np.allclose(box_refit.lo, box_reused.lo, atol=2e-3) and np.allclose(box_refit.hi, box_reused.hi, atol=2e-3)
    meta.prior_alignment.usable[1] = False
    assert metric_prior_alignments(meta)[1] is None
    fewer = aligned_prior_points(views, meta.priors.depth, metric_prior_alignments(meta), kind, 4)
    assert len(fewer) < len(xyz)


@pytest.mark.parametrize("stride", [0, 4])
def test_the_alignment_cache_is_read_back_only_for_the_same_inputs(make_tiny_scene, tmp_path, monkeypatch, stride):
    """prior_alignment_cache: the first load aligns and writes the file, a second load reads the same alignment,
    seeds and plane points without aligning; other settings or a changed prior file align again."""
    import os

    from atlasgs_ns.data.dataparser import AtlasGSDataParser, AtlasGSDataParserConfig

    scene = make_tiny_scene(n_images=4, hw=(48, 64))
    cache = tmp_path / "run" / "prior_alignment.pt"
    cache.parent.mkdir()

    def load(**kwargs):
        config = AtlasGSDataParserConfig(data=scene, eval_mode="all", depth_seed_stride=stride,
                                         prior_alignment_cache=cache, **kwargs)
        return config.setup().get_dataparser_outputs("train").metadata["atlasgs_scene"]

    first = load()
    assert cache.is_file()
    calls = []
    original = AtlasGSDataParser._align_depth_priors
    monkeypatch.setattr(AtlasGSDataParser, "_align_depth_priors",
                        lambda self, *a: calls.append(1) or original(self, *a))
    second = load()
    assert calls == []
    assert torch.equal(first.prior_alignment.scale_shift, second.prior_alignment.scale_shift)
    assert torch.equal(first.prior_alignment.usable, second.prior_alignment.usable)
    assert torch.equal(first.prior_plane_points.xyz, second.prior_plane_points.xyz)
    assert (first.prior_seeds is None) == (second.prior_seeds is None) == (stride == 0)
    if stride:
        assert torch.equal(first.prior_seeds.xyz, second.prior_seeds.xyz)
        assert torch.equal(first.prior_seeds.rgb, second.prior_seeds.rgb)
    load(depth_seed_max_error=0.05)
    assert calls == [1]
    prior = first.priors.depth[0]
    stat = prior.stat()
    os.utime(prior, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    load(depth_seed_max_error=0.05)
    assert calls == [1, 1]
    load(depth_seed_max_error=0.05)
    assert calls == [1, 1]
