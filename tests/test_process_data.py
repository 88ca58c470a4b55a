"""atlasgs-process-data: video frames and the blur filter, bad inputs, resuming, and SfM on a synthetic
scene given without its poses (rotated world): cameras, up axis and metric scale against the truth."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import tyro

from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.synth.make_scene import make_scene
from atlasgs_ns.priors.checkpoints import MissingWeightsError
from atlasgs_ns.process import frames, sfm
from atlasgs_ns.process.cli import main
from atlasgs_ns.process.compare import compare_cameras
from atlasgs_ns.process.pipeline import ProcessOptions, ScaleWarning, process
from atlasgs_ns.process.scale import parse_points, scale_from_metric_depth, scale_from_points
from atlasgs_ns.process.state import STATE_FILE

pytestmark = pytest.mark.slow  # trains, exports, runs SfM or generates scenes


def _options(**kwargs) -> ProcessOptions:
    sfm_options = kwargs.pop("sfm", sfm.SfmOptions(num_threads=1))
    return ProcessOptions(priors=False, progress=False, sfm=sfm_options, **kwargs)


def _folder_digest(folder: Path) -> str:
    digest = hashlib.sha1()
    for path in sorted(folder.rglob("*")):
        digest.update(str(path.relative_to(folder)).encode())
        if path.is_file():
            digest.update(path.read_bytes())
            digest.update(str(path.stat().st_mtime_ns).encode())
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------------
# Video: extraction and the blur filter
# ----------------------------------------------------------------------------------------------

BLURRED = (9, 22)


def _write_video(path: Path, num_frames: int = 32, hw=(120, 160)) -> None:
    """A pan over a random texture; frames in BLURRED are blurred on purpose."""
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 256, (90, 300, 3), dtype=np.uint8), (600, 180), interpolation=cv2.INTER_NEAREST)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (hw[1], hw[0]))
    assert writer.isOpened()
    for i in range(num_frames):
        frame = np.ascontiguousarray(texture[30:30 + hw[0], 8 * i:8 * i + hw[1]])
        if i in BLURRED:
            frame = cv2.GaussianBlur(frame, (0, 0), 3.0)
        writer.write(frame)
    writer.release()


def test_video_frames_and_blur_filter(tmp_path):
    video = tmp_path / "walk.mp4"
    _write_video(video)
    out = tmp_path / "frames"
    out.mkdir()
    report = frames.extract_video_frames(video, out, max_size=80, num_target=None, rate=None, blur_ratio=0.5,
                                         progress=frames_progress)
    dropped = sorted(report.dropped_blurry)
    assert dropped == [f"frame_{i:06d}.jpg" for i in BLURRED]
    assert len(report.names) == 32 - len(BLURRED) and report.video_frames == 32
    assert sorted(p.name for p in out.iterdir()) == sorted(report.names)
    assert all(cv2.imread(str(out / n)).shape == (60, 80, 3) for n in report.names)
    sharp = [report.sharpness[n] for n in report.names]
    assert max(report.dropped_blurry.values()) < 0.5 * np.median(sharp)
    assert "dropped 2" in "\n".join(report.lines())


def test_video_target_count_and_rate(tmp_path):
    video = tmp_path / "walk.mp4"
    _write_video(video)
    out = tmp_path / "a"
    out.mkdir()
    report = frames.extract_video_frames(video, out, 0, num_target=8, rate=None, blur_ratio=0.0, progress=frames_progress)
    assert [int(n[6:12]) for n in report.names] == [round(x) for x in np.linspace(0, 31, 8)]
    assert report.size_hw[report.names[0]] == (120, 160)
    assert frames.pick_indices(32, 10.0, None, 2.5) == [0, 4, 8, 12, 16, 20, 24, 28]


def frames_progress(*args, **kwargs):
    from atlasgs_ns.process.progress import make_progress

    return make_progress(False)(*args, **kwargs)


# ----------------------------------------------------------------------------------------------
# Bad inputs: one clear message each
# ----------------------------------------------------------------------------------------------


def _noise_photos(folder: Path, count: int = 4, hw=(96, 128)) -> Path:
    folder.mkdir(parents=True)
    for i in range(count):
        image = np.random.default_rng(i).integers(0, 256, (*hw, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"img_{i:02d}.png"), image)
    return folder


def test_empty_folder(tmp_path):
    (tmp_path / "in").mkdir()
    with pytest.raises(SceneDataError, match="input folder is empty"):
        process(tmp_path / "in", tmp_path / "out", _options())


def test_unreadable_image_is_named(tmp_path):
    folder = _noise_photos(tmp_path / "in")
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    with pytest.raises(SceneDataError, match="broken.png"):
        process(folder, tmp_path / "out", _options())
    assert not (tmp_path / "out" / "_work" / "images").exists()


def test_video_opencv_cannot_open(tmp_path):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"this is not a video" * 100)
    with pytest.raises(SceneDataError, match="OpenCV cannot open"):
        process(video, tmp_path / "out", _options())


def test_too_few_images_register(tmp_path):
    folder = _noise_photos(tmp_path / "in")
    with pytest.raises(SceneDataError, match="registered"):
        process(folder, tmp_path / "out", _options())


def test_cli_prints_one_error_line(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    assert main([str(tmp_path / "in"), str(tmp_path / "out"), "--no-priors", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input folder is empty" in err[0]


def test_missing_prior_models_fail_before_sfm(tmp_path, monkeypatch):
    folder = _noise_photos(tmp_path / "in")
    monkeypatch.setattr(sfm, "extract", lambda *a, **k: pytest.fail("SfM started before the model check"))
    options = ProcessOptions(progress=False, models_dir=tmp_path / "no_models")
    with pytest.raises(MissingWeightsError, match="huggingface-cli download"):
        process(folder, tmp_path / "out", options)
    assert not (tmp_path / "out").exists()


def test_refuses_foreign_out_and_out_inside_input(tmp_path):
    folder = _noise_photos(tmp_path / "in")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SceneDataError, match="did not write"):
        process(folder, foreign, _options())
    with pytest.raises(SceneDataError, match="inside the input"):
        process(folder, folder / "out", _options())
    assert (foreign / "notes.txt").read_text() == "mine" and not (folder / "out").exists()


def test_option_errors():
    with pytest.raises(ValueError, match="IMG:x,y"):
        parse_points("a.png:1,2 b.png 3")
    with pytest.raises(ValueError, match="positive"):
        parse_points("a.png:1,2 b.png:3,4 -1")
    a, b, metres = parse_points("a.png:1.5,2 b.png:3,4e1 0.9")
    assert (a.name, a.xy, b.xy, metres) == ("a.png", (1.5, 2.0), (3.0, 40.0), 0.9)


# ----------------------------------------------------------------------------------------------
# SfM on a synthetic scene given without its poses (rotated world)
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    root = tmp_path_factory.mktemp("process_data")
    truth = root / "truth"
    make_scene(truth, preset="small", seed=1, rotate_world=True, num_views=TINY_VIEWS, width=320, height=240,
               supersample=1)
    before = _folder_digest(truth / "images")
    log: list[str] = []
    options = _options(scale_from="metric-depth", metric_depth=truth / "gt" / "depth")
    result = process(truth / "images", root / "out", options, log=log.append)
    return {"root": root, "truth": truth, "out": root / "out", "result": result, "log": log, "before": before,
            "options": options}


TINY_VIEWS = 20


def test_all_views_register_and_match_the_truth(processed):
    result, truth, out = processed["result"], processed["truth"], processed["out"]
    assert result.check_code == 0
    assert result.results["mapping"]["dropped"] == []
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    assert rec.num_reg_images() == TINY_VIEWS
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    comparison = compare_cameras(rec, pycolmap.Reconstruction(str(truth / "sparse/0")))
    assert comparison.max_rotation_deg < 1.0
    assert comparison.max_centre_fraction < 0.02
    assert abs(comparison.scale - 1.0) < 0.03  # metric scale from the metric depth maps


def test_up_axis_is_gravity(processed):
    comparison = compare_cameras(pycolmap.Reconstruction(str(processed["out"] / "sparse/0")),
                                 pycolmap.Reconstruction(str(processed["truth"] / "sparse/0")))
    rotation = comparison.true_from_recovered[:3, :3] / comparison.scale
    gravity = np.array(json.loads((processed["truth"] / "gt/planes.json").read_text())["gravity"])
    assert np.degrees(np.arccos(np.clip(rotation[:, 2] @ gravity, -1, 1))) < 2.0
    scene = json.loads((processed["out"] / "scene.json").read_text())
    assert scene["units"] == "meters" and scene["process_data"]["up"]["source"] == "floor plane"
    points = np.array([p.xyz for p in pycolmap.Reconstruction(str(processed["out"] / "sparse/0")).points3D.values()])
    assert abs(np.percentile(points[:, 2], 2)) < 0.1  # floor at z = 0


def test_input_untouched_and_state_recorded(processed):
    assert _folder_digest(processed["truth"] / "images") == processed["before"]
    state = json.loads((processed["out"] / STATE_FILE).read_text())
    assert list(state["stages"]) == ["images", "features", "matching", "mapping", "undistortion", "alignment"]
    assert processed["result"].results["matching"]["matching"] == "exhaustive"


def test_resume_reruns_only_changed_stages(processed, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(processed["out"], out)
    first = pycolmap.Reconstruction(str(out / "sparse/0"))
    again = process(processed["truth"] / "images", out, processed["options"], log=lambda _: None)
    assert again.ran == [] and again.skipped[:6] == ["images", "features", "matching", "mapping", "undistortion", "alignment"]
    with pytest.warns(ScaleWarning, match="SfM units"):
        unscaled = process(processed["truth"] / "images", out, _options(), log=lambda _: None)
    assert unscaled.ran == ["alignment"]
    scene = json.loads((out / "scene.json").read_text())
    assert scene["units"] == "unknown" and scene["process_data"]["scale"]["scale"] is None
    second = pycolmap.Reconstruction(str(out / "sparse/0"))
    c1 = np.array([first.images[i].projection_center() for i in sorted(first.reg_image_ids())])
    c2 = np.array([second.images[i].projection_center() for i in sorted(second.reg_image_ids())])
    ratio = np.linalg.norm(c1 - c1.mean(0), axis=1) / np.linalg.norm(c2 - c2.mean(0), axis=1)
    expected = processed["result"].results["alignment"]["scale"]["scale"]
    np.testing.assert_allclose(ratio, expected, rtol=1e-6)


def test_scale_from_two_image_points(processed):
    """Two triangulated keypoints in two views (pixels of the SfM images, here the input size); their true
    distance comes from the true depth and poses."""
    truth = processed["truth"]
    distorted = pycolmap.Reconstruction(str(processed["out"] / "_work/model"))
    true_rec = pycolmap.Reconstruction(str(truth / "sparse/0"))
    picks = []
    for name in ("frame_0002.png", "frame_0009.png"):
        image = next(im for im in distorted.images.values() if im.name == name)
        xy = next(p.xy for p in image.points2D if p.has_point3D())
        true_image = next(im for im in true_rec.images.values() if im.name == name)
        K = true_rec.cameras[true_image.camera_id].calibration_matrix()
        z = np.load(truth / "gt/depth" / f"{Path(name).stem}.npy")[int(xy[1]), int(xy[0])]
        pose = np.vstack([true_image.cam_from_world().matrix(), [0, 0, 0, 1]])
        cam_point = np.linalg.solve(K, np.array([xy[0], xy[1], 1.0])) * z
        picks.append((name, xy, (np.linalg.inv(pose) @ np.append(cam_point, 1.0))[:3]))
    metres = float(np.linalg.norm(picks[0][2] - picks[1][2]))
    spec = " ".join(f"{n}:{xy[0]:.2f},{xy[1]:.2f}" for n, xy, _ in picks) + f" {metres:.4f}"
    estimate = scale_from_points(distorted, spec)
    metric = processed["result"].results["alignment"]["scale"]["scale"]
    assert abs(estimate.scale / metric - 1.0) < 0.03


def test_metric_depth_maps_at_the_original_size(processed, tmp_path):
    """Depth maps are read at the input photo's size while SfM saw a resized copy: keypoints are mapped
    between the two (here: maps at twice the SfM size give the same scale)."""
    distorted = pycolmap.Reconstruction(str(processed["out"] / "_work/model"))
    for path in (processed["truth"] / "gt/depth").glob("*.npy"):
        np.save(tmp_path / path.name, cv2.resize(np.load(path), (640, 480), interpolation=cv2.INTER_NEAREST))
    names = processed["result"].results["images"]["names"]
    estimate = scale_from_metric_depth(distorted, tmp_path, {n: (480, 640) for n in names})
    metric = processed["result"].results["alignment"]["scale"]["scale"]
    assert abs(estimate.scale / metric - 1.0) < 0.01
    assert estimate.details["images_used"] == TINY_VIEWS
    with pytest.raises(SceneDataError, match="wrong size"):
        scale_from_metric_depth(distorted, tmp_path, {n: (240, 320) for n in names})


def test_sequential_pairs_have_neighbours_and_loop_candidates(tmp_path):
    folder = _noise_photos(tmp_path / "in", count=12, hw=(48, 64))
    database = tmp_path / "features.db"
    options = sfm.SfmOptions(num_threads=1, overlap=3, loop_stride=5)
    sfm.extract(database, folder, sorted(p.name for p in folder.iterdir()), options, frames_progress)
    pairs = {tuple(sorted((int(a[4:-4]), int(b[4:-4])))) for a, b in sfm.image_pairs(database, "sequential", options)}
    linear = {(i, j) for i in range(12) for j in range(i + 1, min(i + 4, 12))}
    quadratic = {(i, i + 4) for i in range(8)}  # offsets 1, 2, 4
    loops = {(0, 5), (0, 10), (5, 10)}  # every 5th image with every other 5th one
    assert pairs == linear | quadratic | loops
    exhaustive = sfm.image_pairs(database, "exhaustive", options)
    assert len(exhaustive) == 12 * 11 // 2
    assert sfm.choose_matching("auto", "video", 5) == "sequential"
    assert sfm.choose_matching("auto", "photos", 40) == "exhaustive"
    assert sfm.choose_matching("exhaustive", "video", 5) == "exhaustive"


def test_priors_stage_runs_atlasgs_priors_on_out(processed, tmp_path, monkeypatch):
    import atlasgs_ns.priors.pipeline as priors_pipeline

    out = tmp_path / "out"
    shutil.copytree(processed["out"], out)
    calls = []

    def fake_compute(config):
        calls.append(config)
        return {"depth": priors_pipeline.TaskResult(written=["frame_0000"])}

    monkeypatch.setattr(priors_pipeline, "check_model_folders", lambda config, tasks: None)
    monkeypatch.setattr(priors_pipeline, "compute_priors", fake_compute)
    options = ProcessOptions(progress=False, sfm=processed["options"].sfm, scale_from=processed["options"].scale_from,
                             metric_depth=processed["options"].metric_depth, models_dir=tmp_path / "models")
    first = process(processed["truth"] / "images", out, options, log=lambda _: None)
    assert first.ran == ["priors"] and len(calls) == 1
    assert calls[0].scene == out and calls[0].models_dir == tmp_path / "models" and calls[0].overwrite is False
    again = process(processed["truth"] / "images", out, options, log=lambda _: None)
    assert again.ran == [] and "priors" in again.skipped and len(calls) == 1


def test_cli_defaults_are_the_options_defaults(tmp_path):
    """atlasgs-process-data with no options builds exactly ProcessOptions() (SfmOptions() inside): the settings
    have one home, the options classes, and the command line only spells them."""
    from atlasgs_ns.process.cli import ProcessDataArgs

    args = tyro.cli(ProcessDataArgs, args=[str(tmp_path / "in"), str(tmp_path / "out")])
    assert args.options() == ProcessOptions()
