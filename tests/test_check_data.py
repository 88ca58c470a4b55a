"""`atlasgs-check-data`: summary output and exit codes, in-process and as `python -m`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atlasgs_ns.data import contract
from atlasgs_ns.data.check_data import main
from atlasgs_ns.data.tracks import vote_point_labels

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_valid_scene_summary(tiny_scene, capsys):
    assert main([str(tiny_scene)]) == 0
    out, err = capsys.readouterr()
    rec = contract.read_colmap_model(tiny_scene / "sparse/0")
    files = contract.list_map_files(tiny_scene / "semantics")
    counts = vote_point_labels(rec, lambda s: contract.read_semantics(files[s], (24, 32))[0]).class_counts()
    assert err == ""
    assert "images/          4 file(s) (png), size 24x32 (HxW)" in out
    assert f"sparse/0 (bin): 1 camera(s) (PINHOLE), 4 registered image(s), {len(rec.point_ids)} SfM points" in out
    assert "depth_priors/    4 file(s) (npy), kind: depth" in out
    assert "normal_priors/   4 file(s) (npy)" in out
    expected = ", ".join(f"{name} {n}" for name, n in counts.items())
    assert f"SfM points per class (majority of the semantics/ labels over each point's track observations): {expected}" in out
    assert "Losses off: none" in out and out.rstrip().endswith("OK: the scene follows the contract")


def test_missing_folders_and_text_model(make_tiny_scene, capsys):
    scene = make_tiny_scene(semantics="npz", normals=False, text_model=True, colmap_layout=True,
                            depth_kind="disparity", scene_kind="urban")
    assert main([str(scene)]) == 0
    out, _ = capsys.readouterr()
    assert "colmap/sparse/0 (txt)" in out
    assert "semantics/       4 file(s) (npz)" in out and "kind: disparity" in out
    assert "normal_priors/   absent -> normal prior loss off" in out
    assert "Losses off: normal prior loss (normal_priors/ absent)" in out
    assert "kind urban, units meters, depth prior disparity" in out


def test_problems_one_line_each_and_exit_1(tiny_scene, capsys):
    labels_path = tiny_scene / "semantics/img_001.png"
    labels_path.write_bytes(labels_path.read_bytes()[:40])
    (tiny_scene / "normal_priors/img_003.npy").unlink()
    np.save(tiny_scene / "depth_priors/img_000.npy", np.zeros((24, 32), np.float32))
    assert main([str(tiny_scene)]) == 1
    out, err = capsys.readouterr()
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 3, err
    assert any(str(labels_path) in e and "truncated PNG" in e for e in errors)
    assert any(str(tiny_scene / "normal_priors") in e and "incomplete" in e and "'img_003'" in e for e in errors)
    assert any(str(tiny_scene / "depth_priors/img_000.npy") in e and "no valid pixel" in e for e in errors)
    assert err.splitlines()[-1] == f"3 problem(s) found in {tiny_scene}"
    assert "SfM points per class: not computed (fix the problems first)" in out
    assert "OK" not in out


def test_missing_scene_and_help(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 1
    assert "scene folder does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    assert "Check a scene folder" in capsys.readouterr().out


def test_python_dash_m_subprocess(tiny_scene):
    points_file = tiny_scene / "sparse/0/points3D.bin"
    points_file.write_bytes(points_file.read_bytes()[:-5])
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "atlasgs_ns.data.check_data", str(tiny_scene)],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert f"error: {points_file}: truncated or corrupt COLMAP binary" in proc.stderr
    assert "sparse/0 (bin): invalid (see the errors)" in proc.stdout


NS_TRAIN = Path(sys.executable).parent / "ns-train"


@pytest.mark.skipif(not NS_TRAIN.exists(), reason="ns-train is not installed next to this interpreter")
@pytest.mark.slow  # runs ns-train in a subprocess
def test_ns_train_on_a_bad_scene_says_one_line_and_writes_nothing(tmp_path, make_tiny_scene):
    no_model = make_tiny_scene()
    import shutil

    shutil.rmtree(no_model / "sparse")
    cases = {tmp_path / "nonexistent": "scene folder does not exist", no_model: "no COLMAP sparse model"}
    for scene, problem in cases.items():
        out = tmp_path / "outputs"
        result = subprocess.run([str(NS_TRAIN), "atlasgs-small", "--data", str(scene), "--output-dir", str(out),
                                 "--vis", "tensorboard"], capture_output=True, text=True, timeout=600, cwd=tmp_path,
                                env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
        assert result.returncode == 2, (result.stdout[-2000:], result.stderr[-2000:])
        assert "Traceback" not in result.stdout + result.stderr
        errors = [line for line in result.stderr.splitlines() if line.startswith("ns-train: error: ")]
        assert len(errors) == 1 and str(scene) in errors[0] and problem in errors[0], result.stderr
        assert "Config" not in result.stdout  # failed before nerfstudio's config dump
        assert not out.exists() and not (tmp_path / "outputs").exists()
