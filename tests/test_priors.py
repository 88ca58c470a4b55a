"""atlasgs-priors: class mapping on constructed logits, normals from depth, and the real transformers
loading + inference code on tiny randomly initialised Depth Anything / Mask2Former checkpoints."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from atlasgs_ns.data import contract
from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.priors.checkpoints import MissingWeightsError, check_model_folder
from atlasgs_ns.priors.class_mapping import CEILING, FLOOR, OTHER, WALL, class_to_group, group_of_label
from atlasgs_ns.priors.cli import main as cli_main
from atlasgs_ns.priors.normals import depth_from_prior, normals_from_depth, pixel_rays
from atlasgs_ns.priors.pipeline import PriorsConfig, compute_priors
from atlasgs_ns.priors.semantics import grouped_probabilities, labels_from_probabilities
from scene_factory import intrinsics

transformers = pytest.importorskip("transformers")

ADE_NAMES = ["wall", "building, edifice", "sky", "floor, flooring", "tree", "ceiling", "road, route", "bed",
             "windowpane, window", "door, double door", "rug, carpet, carpeting", "screen door, screen",
             "screen, silver screen, projection screen", "chair", "curtain, drape"]


# ----------------------------------------------------------------------------------------------
# Tiny checkpoints (same architectures, random weights), saved like real ones
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def depth_checkpoint(tmp_path_factory) -> Path:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(0)
    backbone = Dinov2Config(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32,
                            patch_size=14, image_size=28, out_indices=[1, 2, 3, 4], apply_layernorm=True,
                            reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=16, neck_hidden_sizes=[8, 8, 8, 8],
                                 fusion_hidden_size=8, head_hidden_size=4)
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():  # random heads end in ReLU and may output all zeros; keep the map positive
        model.head.conv3.bias.fill_(1.0)
    folder = tmp_path_factory.mktemp("models") / "Depth-Anything-V2-Small-hf"
    model.save_pretrained(folder)
    DPTImageProcessor(size={"height": 28, "width": 28}, keep_aspect_ratio=True, ensure_multiple_of=14, do_pad=False,
                      resample=3, image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def semantics_checkpoint(tmp_path_factory) -> Path:
    from transformers import Mask2FormerConfig, Mask2FormerForUniversalSegmentation, Mask2FormerImageProcessor, SwinConfig

    torch.manual_seed(0)
    backbone = SwinConfig(image_size=32, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                          window_size=2, out_features=["stage1", "stage2", "stage3", "stage4"])
    config = Mask2FormerConfig(backbone_config=backbone, feature_size=32, mask_feature_size=32, hidden_dim=32,
                               encoder_feedforward_dim=32, dim_feedforward=32, encoder_layers=1, decoder_layers=2,
                               num_attention_heads=2, num_queries=6, common_stride=4,
                               id2label=dict(enumerate(ADE_NAMES)), label2id={n: i for i, n in enumerate(ADE_NAMES)})
    folder = tmp_path_factory.mktemp("models") / "mask2former-tiny-ade"
    Mask2FormerForUniversalSegmentation(config).eval().save_pretrained(folder)
    Mask2FormerImageProcessor(size={"shortest_edge": 32, "longest_edge": 64}, size_divisor=32).save_pretrained(folder)
    return folder


@pytest.fixture
def bare_scene(make_tiny_scene) -> Path:
    """4 images 24x32 with a COLMAP model and scene.json, no priors."""
    return make_tiny_scene(semantics=None, depth=False, normals=False)


def _config(scene: Path, depth_checkpoint: Path, semantics_checkpoint: Path, **kwargs) -> PriorsConfig:
    return PriorsConfig(scene=scene, depth_model=depth_checkpoint, semantics_model=semantics_checkpoint, device="cpu",
                        progress=False, batch_size=3, **kwargs)


def _hw(scene: Path) -> dict:
    return {stem: contract.image_size(p) for stem, p in contract.list_images(scene).items()}


# ----------------------------------------------------------------------------------------------
# Class mapping
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, indoor, urban", [
    ("wall", WALL, WALL), ("floor, flooring", FLOOR, FLOOR), ("floor", FLOOR, FLOOR), ("ceiling", CEILING, CEILING),
    ("door, double door", WALL, WALL), ("windowpane, window", WALL, WALL), ("screen door, screen", WALL, WALL),
    ("rug, carpet, carpeting", FLOOR, FLOOR), ("blind, screen", WALL, WALL), ("bed ", OTHER, OTHER),
    ("screen, silver screen, projection screen", OTHER, OTHER), ("curtain, drape, drapery", OTHER, OTHER),
    ("building, edifice", OTHER, WALL), ("road, route", OTHER, FLOOR), ("sidewalk, pavement", OTHER, FLOOR),
    # COCO-panoptic
    ("wall-other-merged", WALL, WALL), ("wall-brick", WALL, WALL), ("wall-stone", WALL, WALL), ("wall-tile", WALL, WALL),
    ("wall-wood", WALL, WALL), ("floor-other-merged", FLOOR, FLOOR), ("floor-wood", FLOOR, FLOOR),
    ("ceiling-merged", CEILING, CEILING), ("door-stuff", WALL, WALL), ("window-other", WALL, WALL),
    ("window-blind", WALL, WALL), ("rug-merged", FLOOR, FLOOR), ("pavement-merged", OTHER, FLOOR), ("road", OTHER, FLOOR),
    ("building-other-merged", OTHER, WALL), ("person", OTHER, OTHER), ("mirror-stuff", OTHER, OTHER),
    ("tv", OTHER, OTHER),
])
def test_label_names_map_to_groups(name, indoor, urban):
    assert group_of_label(name, "indoor") == indoor
    assert group_of_label(name, "urban") == urban


def test_mapping_follows_names_not_ids():
    names = ["chair", "ceiling", "rug, carpet, carpeting", "door, double door", "floor, flooring", "wall"]
    ids = [17, 3, 0, 9, 5, 1]  # sparse, shuffled ids
    groups = class_to_group({i: n for i, n in zip(ids, names)})
    assert groups.shape == (18,)
    assert [int(groups[i]) for i in ids] == [OTHER, CEILING, FLOOR, WALL, FLOOR, WALL]
    assert int(groups[2]) == OTHER  # an id without a name


def test_mapping_rejects_checkpoints_without_structure_classes():
    with pytest.raises(ValueError, match="no class of the checkpoint maps to wall or floor"):
        class_to_group({0: "cat", 1: "dog", 2: "ceiling"})


def test_grouped_probabilities_on_constructed_logits():
    """Left half: queries say door / wall / chair (chair the single most likely class, wall+door the most
    likely group); right half: one floor query; the no-object logit is ignored."""
    names = {0: "wall", 1: "door, double door", 2: "chair", 3: "floor, flooring", 4: "ceiling"}
    groups = class_to_group(names)
    big = 20.0
    class_logits = torch.full((1, 4, 6), -big)
    class_logits[0, 0, 1] = 0.0  # door query: certain
    class_logits[0, 1, 0] = 0.0  # wall query
    class_logits[0, 2, 2] = 0.0  # chair query
    class_logits[0, 3, 3] = 0.0  # floor query
    class_logits[0, 2, 5] = 0.0  # chair query also has "no object" (dropped): its class prob is 0.5
    masks = torch.full((1, 4, 2, 4), -big)
    masks[0, :3, :, :2] = torch.tensor([np.log(0.3 / 0.7), np.log(0.3 / 0.7), np.log(0.9 / 0.1)]).view(3, 1, 1).float()
    masks[0, 3, :, 2:] = big
    probs = grouped_probabilities(class_logits, masks, groups)[0].permute(1, 2, 0).numpy()
    # left: door 0.3, wall 0.3, chair 0.5 * 0.9 = 0.45 (argmax class), normalised by 1.05
    expected_left = np.array([0.45, 0.6, 0.0, 0.0]) / 1.05
    np.testing.assert_allclose(probs[:, :2], np.broadcast_to(expected_left, (2, 2, 4)), atol=1e-4)
    np.testing.assert_allclose(probs[:, 2:], np.broadcast_to([0, 0, 1.0, 0], (2, 2, 4)), atol=1e-4)
    labels = labels_from_probabilities(probs)
    assert (labels[:, :2] == WALL).all() and (labels[:, 2:] == FLOOR).all()
    empty = np.zeros((1, 1, 4), np.float32)
    assert labels_from_probabilities(empty)[0, 0] == contract.IGNORE_LABEL


# ----------------------------------------------------------------------------------------------
# Normals from depth
# ----------------------------------------------------------------------------------------------


def test_normals_from_plane_depth_and_disparity():
    hw = (24, 32)
    K = intrinsics(hw)
    rays = pixel_rays(K, hw)
    normal = np.array([0.3, -0.5, -0.8])
    normal /= np.linalg.norm(normal)
    depth = -1.5 / (rays @ normal)  # plane n.X = -1.5 in front of the camera
    assert (depth > 0).all()
    for kind, prior in (("depth", 2.0 * depth), ("disparity", 1.0 / depth)):
        z = depth_from_prior(prior, prior > 0, kind)
        normals, valid = normals_from_depth(z, K)
        assert normals.shape == (24, 32, 3) and normals.dtype == np.float32
        assert valid[1:-1, 1:-1].all() and not valid[0].any() and not valid[:, -1].any()
        np.testing.assert_allclose(normals[valid], np.broadcast_to(normal, normals[valid].shape), atol=1e-5)
        assert (normals[~valid] == 0).all()
    holes = depth.copy()
    holes[10, 10] = 0.0
    _, valid = normals_from_depth(holes, K)
    assert not valid[9:12, 10].any() and not valid[10, 9:12].any() and valid[12, 12]


# ----------------------------------------------------------------------------------------------
# Full runs on the tiny checkpoints
# ----------------------------------------------------------------------------------------------


def test_depth_priors_written_in_contract(bare_scene, depth_checkpoint, semantics_checkpoint):
    from atlasgs_ns.priors.depth import DepthAnythingPredictor

    results = compute_priors(_config(bare_scene, depth_checkpoint, semantics_checkpoint, tasks=("depth",)))
    stems = sorted(contract.list_images(bare_scene))
    assert results["depth"].written == stems and results["depth"].skipped == []
    files = contract.list_map_files(bare_scene / "depth_priors")
    assert sorted(files) == stems and {p.suffix for p in files.values()} == {".npy"}
    hw = _hw(bare_scene)
    predictor = DepthAnythingPredictor.load(depth_checkpoint, torch.device("cpu"))
    expected = predictor.predict([contract.read_image(contract.list_images(bare_scene)[stems[0]])])[0]
    for stem, path in files.items():
        depth, valid = contract.read_depth_prior(path, hw[stem])
        assert depth.shape == (24, 32) and valid.all() and np.isfinite(depth).all()
    np.testing.assert_allclose(np.load(files[stems[0]]), expected, rtol=1e-5)
    meta = json.loads((bare_scene / "scene.json").read_text())
    assert meta["depth_prior"] == "disparity" and meta["kind"] == "indoor" and meta["units"] == "meters"
    assert "Depth-Anything-V2-Small-hf (disparity)" == meta["priors"]["depth"]
    assert not list((bare_scene / "depth_priors").glob(".*"))  # no temporary files left


def test_rerun_skips_and_overwrite_replaces(bare_scene, depth_checkpoint, semantics_checkpoint):
    config = _config(bare_scene, depth_checkpoint, semantics_checkpoint, tasks=("depth",))
    compute_priors(config)
    folder = bare_scene / "depth_priors"
    sentinel = np.full((24, 32), 7.0, np.float32)
    np.save(folder / "img_000.npy", sentinel)
    (folder / "img_002.npy").unlink()
    again = compute_priors(config)["depth"]
    assert again.written == ["img_002"] and again.skipped == ["img_000", "img_001", "img_003"]
    np.testing.assert_array_equal(np.load(folder / "img_000.npy"), sentinel)  # user data untouched
    config.overwrite = True
    forced = compute_priors(config)["depth"]
    assert len(forced.written) == 4 and forced.skipped == []
    assert not np.allclose(np.load(folder / "img_000.npy"), sentinel)


def test_refuses_to_mix_depth_with_disparity(make_tiny_scene, depth_checkpoint, semantics_checkpoint):
    scene = make_tiny_scene(semantics=None, depth=True, normals=False, depth_kind="depth")
    (scene / "depth_priors" / "img_001.npy").unlink()
    before = {p.name: p.read_bytes() for p in (scene / "depth_priors").iterdir()}
    config = _config(scene, depth_checkpoint, semantics_checkpoint, tasks=("depth",))
    with pytest.raises(SceneDataError, match=r'scene.json: says "depth_prior": "depth" and .* 3 map\(s\) .*mix'):
        compute_priors(config)
    assert {p.name: p.read_bytes() for p in (scene / "depth_priors").iterdir()} == before
    assert json.loads((scene / "scene.json").read_text())["depth_prior"] == "depth"
    config.overwrite = True
    assert len(compute_priors(config)["depth"].written) == 4
    assert json.loads((scene / "scene.json").read_text())["depth_prior"] == "disparity"


def test_normals_derived_from_depth_priors(bare_scene, depth_checkpoint, semantics_checkpoint):
    config = _config(bare_scene, depth_checkpoint, semantics_checkpoint, tasks=("depth", "normals"))
    results = compute_priors(config)
    assert len(results["normals"].written) == 4
    meta = json.loads((bare_scene / "scene.json").read_text())
    assert meta["normal_prior"] == "derived_from_depth"
    hw = _hw(bare_scene)
    K = intrinsics((24, 32))
    for stem, path in contract.list_map_files(bare_scene / "normal_priors").items():
        assert path.suffix == ".png"
        normals, valid = contract.read_normal_prior(path, hw[stem])
        assert valid.sum() > 0.5 * valid.size and not valid[0].any()
        facing = (normals * pixel_rays(K, hw[stem])).sum(-1)
        assert (facing[valid] < 0).all()


@pytest.mark.parametrize("saved_as", [".pt2", ".pt"])
def test_normals_from_user_estimator(bare_scene, depth_checkpoint, semantics_checkpoint, tmp_path, saved_as):
    class Constant(torch.nn.Module):  # OpenGL frame (y up, z backward): normal (0, 2, 0.4), not unit
        def forward(self, rgb):
            n = torch.zeros_like(rgb)
            n[:, 1] = 2.0
            n[:, 2] = 0.4
            return n + 0.0 * rgb

    path = tmp_path / f"normals{saved_as}"
    example = torch.rand(2, 3, 24, 32)
    if saved_as == ".pt2":
        batch = {0: torch.export.Dim("batch", min=1, max=64)}
        torch.export.save(torch.export.export(Constant(), (example,), dynamic_shapes=(batch,)), str(path))
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # torch.jit is deprecated in torch 2.14, still supported
            torch.jit.trace(Constant(), example).save(str(path))
    config = _config(bare_scene, depth_checkpoint, semantics_checkpoint, tasks=("normals",), normal_model=path,
                     normal_convention="opengl", normals_format="npy")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        assert len(compute_priors(config)["normals"].written) == 4
    opencv = np.array([0.0, -1.0, -0.2]) / np.hypot(1.0, 0.2)  # y down, z forward
    rays = pixel_rays(intrinsics((24, 32)), (24, 32))
    expected = np.where((rays @ opencv)[..., None] > 0, -opencv, opencv)  # flipped where it would face away
    assert (expected[0] == -opencv).all() and (expected[-1] == opencv).all()
    for stem, file in contract.list_map_files(bare_scene / "normal_priors").items():
        normals, valid = contract.read_normal_prior(file, (24, 32))
        assert file.suffix == ".npy" and valid.all()
        np.testing.assert_allclose(normals, expected, atol=1e-6)
    meta = json.loads((bare_scene / "scene.json").read_text())
    assert meta["normal_prior"] == "estimator" and meta["priors"]["normals"] == f"estimator: normals{saved_as} (opengl frame)"
    assert not (bare_scene / "depth_priors").exists()


def test_semantics_labels_then_probabilities(bare_scene, depth_checkpoint, semantics_checkpoint):
    from atlasgs_ns.priors.semantics import Mask2FormerSegmenter

    config = _config(bare_scene, depth_checkpoint, semantics_checkpoint, tasks=("semantics",))
    assert len(compute_priors(config)["semantics"].written) == 4
    hw = _hw(bare_scene)
    images = contract.list_images(bare_scene)
    segmenter = Mask2FormerSegmenter.load(semantics_checkpoint, torch.device("cpu"))
    assert segmenter.groups.tolist() == [group_of_label(n) for n in ADE_NAMES]
    labels_written = {}
    for stem, path in contract.list_map_files(bare_scene / "semantics").items():
        labels, probs = contract.read_semantics(path, hw[stem])
        assert path.suffix == ".png" and probs is None and set(np.unique(labels)) <= {0, 1, 2, 3}
        expected = labels_from_probabilities(segmenter.predict([contract.read_image(images[stem])])[0])
        np.testing.assert_array_equal(labels, expected)
        labels_written[stem] = labels

    config.semantics_format = "probs"
    assert compute_priors(config)["semantics"].written == []  # labels exist: skipped
    config.overwrite = True
    assert len(compute_priors(config)["semantics"].written) == 4
    files = contract.list_map_files(bare_scene / "semantics")  # no duplicate stems: the PNGs were replaced
    assert {p.suffix for p in files.values()} == {".npy"}
    for stem, path in files.items():
        labels, probs = contract.read_semantics(path, hw[stem])
        assert probs.shape == (24, 32, 4) and (probs >= 0).all()
        np.testing.assert_allclose(probs.sum(-1), 1.0, atol=5e-3)
        agree = (labels == labels_written[stem]).mean()
        assert agree > 0.97  # float16 rounding may flip near-ties only
    meta = json.loads((bare_scene / "scene.json").read_text())
    assert meta["priors"]["semantics"] == "mask2former-tiny-ade (probs, indoor class mapping)"


def test_missing_weights_say_what_to_download(bare_scene, depth_checkpoint, tmp_path):
    missing = tmp_path / "nowhere" / "Depth-Anything-V2-Small-hf"
    with pytest.raises(MissingWeightsError) as err:
        check_model_folder(missing, "depth-anything/Depth-Anything-V2-Small-hf", "--depth-model")
    message = str(err.value)
    assert message.startswith(str(missing)) and "model folder not found" in message
    assert f"huggingface-cli download depth-anything/Depth-Anything-V2-Small-hf --local-dir {missing}" in message
    incomplete = tmp_path / "incomplete"
    incomplete.mkdir()
    (incomplete / "config.json").write_text("{}")
    with pytest.raises(MissingWeightsError, match="missing preprocessor_config.json, model.safetensors or pytorch_model.bin"):
        check_model_folder(incomplete, "x/y", "--depth-model")
    # a run that needs a missing model fails before computing anything else
    config = _config(bare_scene, depth_checkpoint, tmp_path / "models" / "mask2former", tasks=("depth", "semantics"))
    with pytest.raises(MissingWeightsError, match="facebook/mask2former-swin-large-ade-semantic"):
        compute_priors(config)
    assert not (bare_scene / "depth_priors").exists()
    # and derived normals without depth priors say how to get them
    config = _config(bare_scene, depth_checkpoint, tmp_path, tasks=("normals",))
    with pytest.raises(SceneDataError, match="no depth prior for 4 image"):
        compute_priors(config)


def test_cli_writes_a_valid_scene(bare_scene, depth_checkpoint, semantics_checkpoint, capsys):
    args = [str(bare_scene), "--depth-model", str(depth_checkpoint), "--semantics-model", str(semantics_checkpoint),
            "--device", "cpu", "--no-progress", "--batch-size", "2"]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert "depth: 4 written from Depth-Anything-V2-Small-hf (disparity), 0 already present" in out
    assert "normals: 4 written" in out and "semantics: 4 written" in out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = contract.validate_scene(bare_scene)
    assert report.ok, [str(p) for p in report.problems]
    assert cli_main(args) == 0
    assert "semantics: 0 written, 4 already present (skipped)" in capsys.readouterr().out
    assert cli_main([str(bare_scene), "--tasks", "depth", "--depth-model", str(bare_scene / "none"), "--overwrite"]) == 1
    assert "huggingface-cli download" in capsys.readouterr().err
