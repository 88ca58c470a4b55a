"""`ns-export atlasgs-mesh`: the hook mechanism and a real export through the installed executable."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
NS_EXPORT = BIN / "ns-export"
NERFSTUDIO_SUBCOMMANDS = ("pointcloud", "tsdf", "poisson", "marching-cubes", "cameras", "gaussian-splat")


def _run(args, **kwargs):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(args, capture_output=True, text=True, timeout=600, env=env, **kwargs)


@pytest.mark.skipif(not NS_EXPORT.exists(), reason="ns-export is not installed next to this interpreter")
def test_ns_export_lists_our_subcommand_and_keeps_nerfstudios():
    result = _run([str(NS_EXPORT), "--help"])
    assert result.returncode == 0, result.stderr[-2000:]
    for name in NERFSTUDIO_SUBCOMMANDS + ("atlasgs-mesh",):
        assert name in result.stdout, f"'{name}' missing from ns-export --help"
    sub = _run([str(NS_EXPORT), "atlasgs-mesh", "--help"])
    assert sub.returncode == 0 and "--voxel-size" in sub.stdout and "--load-config" in sub.stdout
    assert _run([str(NS_EXPORT), "tsdf", "--help"]).returncode == 0


def test_hook_extends_a_fresh_commands_union_once():
    import importlib

    import atlasgs_ns_export_hook as _export_hook

    exporter = importlib.import_module("nerfstudio.scripts.exporter")
    assert _export_hook.extend_commands(exporter)  # already extended: stays extended, no duplicate
    import typing

    members = typing.get_args(typing.get_args(exporter.Commands)[0])
    names = [typing.get_args(m)[1].name for m in members]
    assert names.count("atlasgs-mesh") == 1 and set(NERFSTUDIO_SUBCOMMANDS) <= set(names)


def test_wheel_ships_the_pth_in_its_record(tmp_path):
    """pip removes exactly what RECORD lists, so uninstall takes the .pth away with the package;
    nerfstudio's own RECORD does not list it, so reinstalling nerfstudio leaves it in place."""
    result = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
                   str(REPO)])
    assert result.returncode == 0, result.stderr[-2000:]
    wheel = next(tmp_path.glob("atlasgs_ns-*.whl"))
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        record = zf.read(next(n for n in names if n.endswith("RECORD"))).decode()
        pth = zf.read("atlasgs_ns_export.pth").decode()
    assert "atlasgs_ns_export.pth" in names and "atlasgs_ns_export.pth," in record
    assert "atlasgs_ns_export_hook" in pth and "atlasgs_ns_export_hook.py" in names
    import importlib.metadata as md

    nerfstudio_files = [str(f) for f in (md.distribution("nerfstudio").files or [])]
    assert not any("atlasgs" in f for f in nerfstudio_files)


def test_stale_pth_without_the_package_is_harmless(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    from atlasgs_ns._pth_line import PTH_LINE, PTH_NAME

    (site / PTH_NAME).write_text(PTH_LINE)
    code = f"import site, sys; sys.path[:] = [p for p in sys.path if 'site-packages' not in p and '{REPO}' not in p]; site.addsitedir('{site}'); print('ok')"
    result = _run([sys.executable, "-S", "-c", code], cwd=tmp_path)
    assert result.returncode == 0 and result.stdout.strip() == "ok" and result.stderr == ""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from scene_factory import write_tiny_scene

    from atlasgs_ns.configs.method_configs import build_trainer_config

    root = tmp_path_factory.mktemp("export")
    scene = write_tiny_scene(root / "scene", n_images=6, hw=(48, 64))
    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = scene
    config.pipeline.datamanager.dataparser.downscale_factor = 1
    config.pipeline.datamanager.dataparser.eval_mode = "all"
    config.pipeline.model.voxel_size_m = 0.15
    config.output_dir = root / "runs"
    config.vis = "tensorboard"
    config.max_num_iterations = 150
    config.steps_per_save = 150
    config.set_timestamp()
    config.save_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        trainer.train()
    return root, config.get_base_dir() / "config.yml", trainer


@pytest.mark.skipif(not NS_EXPORT.exists(), reason="ns-export is not installed next to this interpreter")
def test_export_through_the_real_executable_writes_a_metric_mesh(tiny_run):
    root, config_path, _ = tiny_run
    out = root / "mesh_out"
    args = [str(NS_EXPORT), "atlasgs-mesh", "--load-config", str(config_path), "--output-dir", str(out),
            "--voxel-size", "0.05", "--backend", "open3d"]
    result = _run(args, cwd=root)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    from atlasgs_ns.fusion.mesh_io import read_mesh

    mesh = read_mesh(out / "mesh.ply")
    assert mesh.num_faces > 500
    # metric, original frame: most of the surface lies on the tiny room's walls x,y = +-2, floor z = 0,
    # ceiling z = 2.5 or the cabinet (in nerfstudio's normalised frame these planes are elsewhere)
    from scene_factory import CABINET_MAX, CABINET_MIN, ROOM_MAX, ROOM_MIN

    v = mesh.vertices.astype(np.float64)
    to_room = np.minimum(np.abs(v - ROOM_MIN), np.abs(v - ROOM_MAX)).min(1)
    inside_cabinet_box = np.all((v > CABINET_MIN - 0.1) & (v < CABINET_MAX + 0.1), axis=1)
    near_surface = (to_room < 0.15) | inside_cabinet_box
    assert near_surface.mean() > 0.6, near_surface.mean()
    info = json.loads((out / "export.json").read_text())
    assert info["faces"] == mesh.num_faces and info["views"] == 6
    # the automatic scene box (rendered depth + 0.5 m) holds every vertex and is about the room's size
    lo, hi = np.array(info["crop_box"][0]), np.array(info["crop_box"][1])
    assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)
    assert np.all(hi - lo > 1.0) and np.all(hi - lo < 2.0 * (np.array(ROOM_MAX) - np.array(ROOM_MIN)) + 1.0), (lo, hi)
    # a second export refuses to overwrite the user's mesh
    again = _run(args, cwd=root)
    assert again.returncode != 0 and "exists" in (again.stderr + again.stdout)
    assert read_mesh(out / "mesh.ply").num_faces == mesh.num_faces


def test_semantic_iou_of_a_trained_run(tiny_run, tmp_path):
    root, config_path, trainer = tiny_run
    from atlasgs_ns.eval.semantic_iou import EvalSemanticsArgs, evaluate_run, main

    scene = trainer.pipeline.datamanager.train_dataparser_outputs.metadata["scene_dir"]
    gt = scene / "gt" / "semantics"
    gt.mkdir(parents=True, exist_ok=True)
    for f in (scene / "semantics").iterdir():  # the tiny scene's labels are exact, so they are the truth
        (gt / f.name).write_bytes(f.read_bytes())
    table = evaluate_run(EvalSemanticsArgs(load_config=config_path, scene=scene, split="train"))
    assert table["pseudo_labels"]["mean"] == pytest.approx(100.0)
    assert 50.0 < table["rendered"]["mean"] <= 100.0
    assert all(table["rendered"][k] > 30.0 for k in ("wall", "floor"))
    out = tmp_path / "iou.json"
    assert main(["--load-config", str(config_path), "--scene", str(scene), "--split", "train", "--output", str(out)]) == 0
    assert json.loads(out.read_text())["rendered"]["mean"] == pytest.approx(table["rendered"]["mean"], abs=1e-6)
    assert main(["--load-config", str(config_path), "--scene", str(scene), "--output", str(out)]) == 2  # no overwrite


def test_confusion_matrix_iou_values():
    from atlasgs_ns.eval.semantic_iou import ConfusionMatrix

    truth = np.array([[1, 1, 2, 2], [3, 3, 255, 0]])
    pred = np.array([[1, 2, 2, 2], [3, 1, 0, 0]])
    cm = ConfusionMatrix()
    cm.add(truth, pred)
    iou = cm.iou()
    assert iou["wall"] == pytest.approx(100 / 3) and iou["floor"] == pytest.approx(200 / 3)
    assert iou["ceiling"] == pytest.approx(50.0) and iou["mean"] == pytest.approx((100 / 3 + 200 / 3 + 50) / 3)
    with pytest.raises(ValueError, match="shape"):
        cm.add(truth, pred[:, :2])


def test_scene_box_of_the_depth_ignores_far_floaters():
    from atlasgs_ns.fusion.frames import DepthFrame
    from atlasgs_ns.fusion.tsdf_torch import fused_bounds, robust_depth_box

    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[0, :3] = 7.5  # three floater pixels far behind the wall
    frame = DepthFrame(depth=depth, K=K, viewmat=np.eye(4))
    lo, hi = robust_depth_box([frame], depth_trunc=8.0, margin=0.5, every=1)
    assert hi[2] == pytest.approx(2.5, abs=1e-6) and lo[2] == pytest.approx(1.5, abs=1e-6)
    assert fused_bounds([frame], depth_trunc=8.0, pad=0.0)[1][2] == pytest.approx(7.5)  # the plain box keeps them
    assert robust_depth_box([DepthFrame(depth=np.zeros((4, 4), np.float32), K=K, viewmat=np.eye(4))], 8.0, 0.5) is None
