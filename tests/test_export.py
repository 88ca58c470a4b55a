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

pytestmark = pytest.mark.slow  # trains, exports, runs SfM or generates scenes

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
    import typing

    from atlasgs_ns.export import ns_export_hook

    exporter = importlib.import_module("nerfstudio.scripts.exporter")
    assert ns_export_hook.extend_commands(exporter)  # already extended: stays extended, no duplicate
    members = typing.get_args(typing.get_args(exporter.Commands)[0])
    names = [typing.get_args(m)[1].name for m in members]
    assert names.count("atlasgs-mesh") == 1 and set(NERFSTUDIO_SUBCOMMANDS) <= set(names)


def _site_packages() -> list:
    import site

    return [p for p in site.getsitepackages() if Path(p).is_dir()]


def test_entry_points_alone_add_the_subcommand(tmp_path):
    """What makes `ns-export atlasgs-mesh` work in every install mode: importing the exporter imports our
    entry points. Checked with -S and site-packages on a bare sys.path, so no .pth file (an old install's
    hook, an editable finder) takes part: only the package's metadata and code."""
    code = "\n".join([
        "import sys, typing",
        f"sys.path[:0] = [{str(REPO)!r}]",
        f"sys.path += {_site_packages()!r}",
        "assert 'atlasgs_ns' not in sys.modules",
        "from nerfstudio.scripts.exporter import entrypoint",  # what the ns-export console script does
        "import nerfstudio.scripts.exporter as e",
        "names = [typing.get_args(m)[1].name for m in typing.get_args(typing.get_args(e.Commands)[0])]",
        "print(sorted(names)); print(type(e).__name__); print('atlasgs_ns_export_hook' in sys.modules)",
    ])
    result = _run([sys.executable, "-S", "-c", code], cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    names, module_type, old_hook = result.stdout.strip().splitlines()[-3:]
    assert "'atlasgs-mesh'" in names and all(f"'{n}'" in names for n in NERFSTUDIO_SUBCOMMANDS), names
    assert module_type == "module" and old_hook == "False"  # the temporary module class is gone again


FAKE_EXPORTER = """
import dataclasses, typing
import tyro
from atlasgs_ns.export.ns_export_hook import install

STATE = install(__name__)  # as when our entry points are imported from inside the exporter's imports


@dataclasses.dataclass
class A:
    x: int = 0


@dataclasses.dataclass
class B:
    y: int = 0


Commands = tyro.conf.FlagConversionOff[typing.Union[typing.Annotated[A, tyro.conf.subcommand(name="a")],
                                                    typing.Annotated[B, tyro.conf.subcommand(name="b")]]]


def entrypoint():
    return Commands
"""


@pytest.fixture
def fake_package(tmp_path, monkeypatch):
    import types

    package = tmp_path / "fakens"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name in ("mid", "before", "after"):
        (package / f"{name}.py").write_text(FAKE_EXPORTER.replace("STATE = install(__name__)", "STATE = None")
                                            if name != "mid" else FAKE_EXPORTER)
    monkeypatch.syspath_prepend(str(tmp_path))
    meta_path = list(sys.meta_path)
    yield types
    sys.meta_path[:] = meta_path
    for name in [m for m in sys.modules if m == "fakens" or m.startswith("fakens.")]:
        del sys.modules[name]


def _names(commands) -> list:
    import typing

    return sorted(typing.get_args(m)[1].name for m in typing.get_args(typing.get_args(commands)[0]))


def test_hook_handles_the_exporter_before_during_and_after_its_import(fake_package):
    import importlib

    from atlasgs_ns.export.ns_export_hook import install

    types = fake_package
    from fakens.mid import STATE, entrypoint  # install() ran while the module was half-executed

    assert STATE == "after import"
    assert _names(entrypoint()) == ["a", "atlasgs-mesh", "b"]  # the module's own global, as ns-export reads it
    assert type(sys.modules["fakens.mid"]) is types.ModuleType
    assert install("fakens.before") == "on import"
    assert _names(importlib.import_module("fakens.before").Commands) == ["a", "atlasgs-mesh", "b"]
    after = importlib.import_module("fakens.after")
    assert _names(after.Commands) == ["a", "b"]
    assert install("fakens.after") == "in place" and _names(after.Commands) == ["a", "atlasgs-mesh", "b"]
    assert install("fakens.after") == "in place" and _names(after.Commands) == ["a", "atlasgs-mesh", "b"]


def test_two_finders_that_ask_each_other_do_not_recurse(fake_package):
    """An older install's hook (also a finder asking every other finder) beside ours: one import, no recursion."""
    import importlib

    from atlasgs_ns.export.ns_export_hook import _ExporterFinder

    install_order = [_ExporterFinder("fakens.before"), _ExporterFinder("fakens.before")]
    sys.meta_path[:0] = install_order
    module = importlib.import_module("fakens.before")
    assert _names(module.Commands) == ["a", "atlasgs-mesh", "b"]


def test_wheel_carries_the_hook_in_the_package_and_no_pth(tmp_path):
    """The wheel installs nothing outside the package: the entry points bring the hook in."""
    result = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
                   str(REPO)])
    assert result.returncode == 0, result.stderr[-2000:]
    wheel = next(tmp_path.glob("atlasgs_ns-*.whl"))
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        entry_points = zf.read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "atlasgs_ns/export/ns_export_hook.py" in names
    assert not [n for n in names if n.endswith(".pth") or "/" not in n], names
    assert "[nerfstudio.method_configs]" in entry_points and "atlasgs_ns.configs.method_configs" in entry_points


def test_read_run_config_names_the_file(tmp_path):
    from atlasgs_ns.export.run_config import RunConfigError, read_run_config

    garbage = tmp_path / "config.yml"
    garbage.write_text("!!python/object:nerfstudio.engine.trainer.TrainerConfig\n  a: [1, 2\n b: }\n")
    with pytest.raises(RunConfigError, match=r"config\.yml: not a valid run config, YAML error at line \d+"):
        read_run_config(garbage)
    garbage.write_text("just: a mapping\n")
    with pytest.raises(RunConfigError, match=r"config\.yml: not a nerfstudio run config \(it holds a dict\)"):
        read_run_config(garbage)
    garbage.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(RunConfigError, match=r"config\.yml: cannot be read as text"):
        read_run_config(garbage)
    with pytest.raises(RunConfigError, match="no such config file"):
        read_run_config(tmp_path / "missing.yml")


@pytest.mark.skipif(not NS_EXPORT.exists(), reason="ns-export is not installed next to this interpreter")
def test_export_of_a_garbage_config_is_one_line_without_traceback(tmp_path):
    garbage = tmp_path / "config.yml"
    garbage.write_text("method_name: [unclosed\n  - {\n")
    result = _run([str(NS_EXPORT), "atlasgs-mesh", "--load-config", str(garbage), "--output-dir", str(tmp_path / "out")])
    assert result.returncode == 2, (result.stdout[-2000:], result.stderr[-2000:])
    assert "Traceback" not in result.stderr + result.stdout
    errors = [line for line in result.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1 and str(garbage) in errors[0] and "YAML error at line" in errors[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_python_m_export_takes_boolean_values_as_ns_export_does(tmp_path):
    """`python -m atlasgs_ns.export` parses `--exclude-background False` like `ns-export atlasgs-mesh` (a value, not
    a bare flag): the command gets past parsing and fails on the missing config, naming it."""
    missing = tmp_path / "missing.yml"
    result = _run([sys.executable, "-m", "atlasgs_ns.export", "--load-config", str(missing), "--output-dir",
                   str(tmp_path / "out"), "--exclude-background", "False", "--semantic-mesh", "False"])
    assert result.returncode == 2 and "Unrecognized arguments" not in result.stderr + result.stdout, result.stderr
    assert str(missing) in result.stderr and not (tmp_path / "out").exists()


def test_the_benchmarks_export_command_parses(tmp_path):
    """The export command line the benchmarks run (compare_methods.export_args) is one the exporter accepts."""
    import tyro

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from compare_methods import export_args

    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    parsed = tyro.cli(tyro.conf.FlagConversionOff[ExportAtlasGSMesh],
                      args=export_args(tmp_path / "config.yml", tmp_path / "mesh", None, "torch"))
    assert parsed.overwrite is True and parsed.backend == "torch" and parsed.voxel_size is None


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
    # an atlasgs run: fused class probabilities on every vertex, and the structured outputs where the run's
    # plane indicators hold a gravity (the export says which files it wrote)
    assert info["semantic"] and mesh.vertex_probs is not None and mesh.vertex_probs.shape == (mesh.num_vertices, 4)
    assert np.allclose(mesh.vertex_probs.sum(1), 1.0, atol=1e-5)
    assert (mesh.vertex_labels == 1).mean() > 0.2  # most of the tiny room is wall
    from atlasgs_ns.structure_export.structure import read_structure

    for name in info["structure_files"]:
        assert Path(name).is_file()
    if (out / "structure.json").exists():
        assert read_structure(out / "structure.json")["gravity"][2] > 0.99  # the tiny room is upright
    # the automatic scene box (rendered depth + max(0.5, 10 % of its side): 0.5 for a 4 m room) holds every
    # vertex and is about the room's size
    assert info["scene_box_margin"] == pytest.approx(0.5)
    lo, hi = np.array(info["crop_box"][0]), np.array(info["crop_box"][1])
    assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)
    assert np.all(hi - lo > 1.0) and np.all(hi - lo < 2.0 * (np.array(ROOM_MAX) - np.array(ROOM_MIN)) + 1.0), (lo, hi)
    # a second export refuses to overwrite the user's mesh
    again = _run(args, cwd=root)
    assert again.returncode != 0 and "exists" in (again.stderr + again.stdout)
    assert read_mesh(out / "mesh.ply").num_faces == mesh.num_faces


def test_export_defaults_follow_the_scene_and_are_recorded(tiny_run, tmp_path, capsys):
    """In-process export with no --voxel-size / --depth-trunc: a 4 m room keeps 1 cm voxels, the truncation
    follows its rendered depth, both are printed and written to export.json; a bad value fails before rendering."""
    _, config_path, _ = tiny_run
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    out = tmp_path / "auto"
    ExportAtlasGSMesh(load_config=config_path, output_dir=out, backend="open3d").main()
    info = json.loads((out / "export.json").read_text())
    assert info["voxel_size"] == pytest.approx(0.01)
    assert 2.0 < info["depth_trunc"] < 8.0  # the tiny room's rendered depth, not the old 8 m constant
    assert info["settings_source"]["voxel_size"].startswith("scene side")
    assert info["settings_source"]["scene_box_margin"].startswith("10% of the rendered depth box")
    assert info["background_excluded"]["percent"] < 5.0  # a closed room: almost nothing outside its SfM box
    printed = capsys.readouterr().out
    assert "voxel_size: 0.01" in printed and "depth_trunc:" in printed and "Background:" in printed
    with pytest.raises(SystemExit) as exc:
        ExportAtlasGSMesh(load_config=config_path, output_dir=tmp_path / "bad", voxel_size=-0.1).main()
    assert exc.value.code != 0
    assert "--voxel-size must be positive, got -0.1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_sky_rule_reads_the_runs_sfm_and_prior_points(tiny_run, tmp_path):
    """The sky rule's support comes from the run's typed scene metadata: the SfM points in the original frame
    and the depth-prior points (the run's seeds); with --exclude-sky both are used and recorded."""
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.contract import find_sparse_dir
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh
    from atlasgs_ns.export.render_views import prior_points_original, sfm_points_original

    root, config_path, trainer = tiny_run
    sfm = sfm_points_original(trainer.pipeline)
    colmap = read_colmap_model(find_sparse_dir(trainer.config.pipeline.datamanager.data)).points_xyz
    assert sfm.shape == colmap.shape and np.allclose(np.sort(sfm, 0), np.sort(colmap, 0), atol=1e-5)
    priors = prior_points_original(trainer.pipeline)
    assert priors is not None and priors.shape[1] == 3 and len(priors) > 10
    out = tmp_path / "sky"
    ExportAtlasGSMesh(load_config=config_path, output_dir=out, backend="open3d", exclude_sky=True,
                      semantic_mesh=False).main()
    sky = json.loads((out / "export.json").read_text())["sky_excluded"]
    assert sky["depth_priors"] is True and sky["support_points"] > len(sfm)


def test_target_faces_writes_a_compact_mesh_beside_the_full_one(tiny_run, tmp_path):
    """--target-faces: mesh.ply stays the full mesh; mesh_compact.ply has at most that many faces, with colours and
    class probabilities, and export.json records it (flattened onto the fitted planes where structure.json was
    written) with the seconds of each phase; a second export refuses to overwrite it."""
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh
    from atlasgs_ns.fusion.mesh_io import read_mesh

    _, config_path, _ = tiny_run
    out = tmp_path / "compact"
    ExportAtlasGSMesh(load_config=config_path, output_dir=out, backend="open3d", voxel_size=0.03,
                      target_faces=3000).main()
    full, small = read_mesh(out / "mesh.ply"), read_mesh(out / "mesh_compact.ply")
    info = json.loads((out / "export.json").read_text())
    assert info["faces"] == full.num_faces > 3000 >= small.num_faces > 2000
    assert small.vertex_colors is not None and small.vertex_probs.shape == (small.num_vertices, 4)
    assert info["compact"]["faces"] == small.num_faces and info["compact"]["target_faces"] == 3000
    assert info["compact"]["planes_flattened"] == (out / "structure.json").exists()
    phases = ("load", "render", "settings", "fuse", "structure", "write", "compact")
    assert set(info["seconds"]) == set(phases) | {"total"} and all(info["seconds"][k] >= 0 for k in phases)
    assert info["seconds"]["total"] == pytest.approx(sum(info["seconds"][k] for k in phases), abs=0.05)
    lo, hi = full.vertices.min(0), full.vertices.max(0)
    assert np.all(small.vertices >= lo - 1e-3) and np.all(small.vertices <= hi + 1e-3)
    with pytest.raises(SystemExit):
        ExportAtlasGSMesh(load_config=config_path, output_dir=out, backend="open3d", voxel_size=0.03,
                          target_faces=3000).main()


def test_semantic_iou_of_a_trained_run(tiny_run, tmp_path):
    root, config_path, trainer = tiny_run
    from atlasgs_ns.eval.semantic_iou import EvalSemanticsArgs, evaluate_run, main

    scene = trainer.pipeline.datamanager.train_dataparser_outputs.metadata["atlasgs_scene"].scene_dir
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
