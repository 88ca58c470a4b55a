"""End to end: atlasgs-small trains inside nerfstudio's own Trainer on the CPU, and resumes."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from atlasgs_ns.configs.method_configs import build_trainer_config

pytestmark = pytest.mark.slow  # trains, exports, runs SfM or generates scenes

STEPS = 240


def _config(scene: Path, out: Path, steps: int = STEPS, load_dir: Path | None = None):
    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.dataparser.downscale_factor = 1
    config.pipeline.datamanager.dataparser.eval_mode = "all"
    config.output_dir = out
    config.vis = "tensorboard"
    config.max_num_iterations = steps
    config.steps_per_save = 120
    config.save_only_latest_checkpoint = False
    config.load_dir = load_dir
    config.set_timestamp()
    model = config.pipeline.model
    model.voxel_size_m = 0.15
    model.growth.start_step, model.growth.stop_step, model.growth.interval = 30, 200, 30
    model.growth.grad_threshold = 2e-5  # tiny images: small screen-space gradients
    # Surfels start at opacity ~0.1 and in 240 steps rarely fade to the paper's 0.005; a threshold above the
    # start value makes the faintest anchors (about the lowest 5-25 %) go, exercising pruning inside the trainer.
    model.growth.min_opacity = 0.15
    model.losses.distortion_start, model.losses.normal_consistency_start = 100, 150
    model.structure.start_3d, model.structure.start_2d, model.structure.reinit_every = 120, 180, 60
    return config


@torch.no_grad()
def _train_view_scores(pipeline):
    pipeline.eval()
    l1, correct, total, majority = [], 0, 0, torch.zeros(4)
    for camera, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
        out = pipeline.model.get_outputs_for_camera(camera)
        l1.append((out["rgb"] - batch["image"][..., :3]).abs().mean())
        labels = batch["semantics"].long()
        valid = labels != 255
        correct += int((out["semantics_probs"].argmax(-1)[valid] == labels[valid]).sum())
        total += int(valid.sum())
        majority += torch.bincount(labels[valid], minlength=4).float()
    pipeline.train()
    return float(torch.stack(l1).mean()), correct / total, float(majority.max() / majority.sum())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from scene_factory import write_tiny_scene

    root = tmp_path_factory.mktemp("model")
    scene = write_tiny_scene(root / "scene", n_images=6, hw=(48, 64))
    config = _config(scene, root / "runs")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        before = _train_view_scores(trainer.pipeline)
        anchors_before = trainer.pipeline.model.num_anchors
        trainer.train()
        after = _train_view_scores(trainer.pipeline)
    return {"scene": scene, "root": root, "config": config, "trainer": trainer, "before": before, "after": after,
            "anchors_before": anchors_before}


def test_photometric_error_falls(trained):
    l1_before, l1_after = trained["before"][0], trained["after"][0]
    assert l1_after < 0.6 * l1_before, (l1_before, l1_after)


def test_anchors_grow_and_get_pruned(trained):
    state = trained["trainer"].pipeline.model.growth_state
    totals = state.totals
    assert totals["refinements"] >= 4
    assert totals["grown"] > 0 and totals["pruned"] > 0, totals
    assert state.pending is None  # every training pass was consumed after its backward
    assert state.stats.anchor_count.numel() == trained["trainer"].pipeline.model.num_anchors


def test_rendered_semantics_agree_with_labels(trained):
    accuracy, majority = trained["after"][1], trained["after"][2]
    assert accuracy > max(0.8, majority + 0.2), (accuracy, majority)


def test_plane_indicators_are_trained_and_match_the_room(trained):
    """The tiny room's floor is z = 0 and its ceiling z = 2.5 (metres, original frame), gravity +z."""
    from atlasgs_ns.atlanta.frames import planes_to_original

    model = trained["trainer"].pipeline.model
    meta = trained["trainer"].pipeline.datamanager.train_dataparser_outputs
    assert bool(model.planes.valid_gravity) and model.planes.floor_ok
    original = planes_to_original(model.planes.to_estimate(), meta.dataparser_transform, meta.dataparser_scale)
    gravity = np.asarray(original.gravity, dtype=np.float64)
    angle = np.degrees(np.arccos(np.clip(gravity @ np.array([0.0, 0.0, 1.0]), -1, 1)))
    assert angle < 2.0, angle
    assert abs(original.floor_offset) < 0.05, original.floor_offset
    assert model.structure.last_report, "re-initialisation check never ran"


def test_checkpoint_resumes_same_parameters_and_step(trained, tmp_path):
    trainer = trained["trainer"]
    ckpt_dir = trainer.checkpoint_dir
    ckpts = sorted(ckpt_dir.glob("step-*.ckpt"))
    assert ckpts, "trainer wrote no checkpoint"
    # nerfstudio loads with torch.load's default (weights_only=True on torch >= 2.6): it must work as is.
    state = torch.load(ckpts[-1], map_location="cpu")
    final_step = state["step"]
    assert final_step == STEPS - 1

    config = _config(trained["scene"], tmp_path / "resumed", steps=STEPS + 20, load_dir=ckpt_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        resumed = config.setup(local_rank=0, world_size=1)
        resumed.setup()
    original_model, resumed_model = trainer.pipeline.model, resumed.pipeline.model
    assert resumed._start_step == final_step + 1
    assert resumed_model.num_anchors == original_model.num_anchors
    for name, value in original_model.state_dict().items():
        torch.testing.assert_close(resumed_model.state_dict()[name], value, msg=f"{name} differs after resume")
    # and training goes on from there with the optimizer state attached to the resized parameters
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        resumed.train()
    assert resumed_model.num_anchors > 0
    optimizer = resumed.optimizers.optimizers["offsets"]
    assert optimizer.param_groups[0]["params"][0] is resumed_model.anchor_params["offsets"]
    # it trained up to step STEPS + 20, not 20 + STEPS more (nerfstudio's own count after a resume)
    assert resumed.step == STEPS + 19
    assert max(int(p.stem.split("-")[1]) for p in resumed.checkpoint_dir.glob("step-*.ckpt")) == STEPS + 19


def test_resume_of_a_finished_run_trains_nothing_and_keeps_its_checkpoint(trained, tmp_path):
    ckpt_dir = trained["trainer"].checkpoint_dir
    before = sorted(p.name for p in ckpt_dir.glob("step-*.ckpt"))
    config = _config(trained["scene"], tmp_path / "again", steps=STEPS, load_dir=ckpt_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = config.setup(local_rank=0, world_size=1)
        again.setup()
        again.train()
    assert again._start_step == STEPS and not list(again.checkpoint_dir.glob("step-*.ckpt"))
    assert sorted(p.name for p in ckpt_dir.glob("step-*.ckpt")) == before


def test_the_depth_loss_gets_each_training_images_fixed_prior_alignment(trained):
    """The presets' depth term maps each image's prior by its alignment to the SfM depths (the dataparser's), so
    the loss must receive the alignment of the batch's own image, and none when scoring held-out images."""
    pipeline = trained["trainer"].pipeline
    model = pipeline.model
    assert model.config.losses.depth > 0
    meta = pipeline.datamanager.train_dataparser_outputs.metadata["atlasgs_scene"]
    assert bool(meta.prior_alignment.usable.all())
    model.train()
    for _ in range(3):
        _, batch = pipeline.datamanager.next_train(0)
        got = model._prior_alignment_of(batch)
        index = int(batch["image_idx"])
        assert torch.equal(got["fixed_scale_shift"], meta.prior_alignment.scale_shift[index]) and bool(got["fixed_usable"])
    model.eval()
    assert model._prior_alignment_of(batch) == {}
    model.train()
