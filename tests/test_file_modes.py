"""Outputs get the user's umask (tempfile's 0600 files and 0700 folders must not leak through)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from atlasgs_ns.eval.eval_mesh import write_json_atomic
from atlasgs_ns.file_modes import current_umask
from atlasgs_ns.fusion.mesh import TriangleMesh
from atlasgs_ns.fusion.mesh_io import write_mesh


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_current_umask_reads_without_changing_it(umask_027):
    assert current_umask() == 0o027 and current_umask() == 0o027


def test_mesh_and_metrics_files_follow_the_umask(tmp_path, umask_027):
    mesh = TriangleMesh(np.eye(3), np.array([[0, 1, 2]]))
    write_mesh(tmp_path / "mesh.ply", mesh)
    write_json_atomic(tmp_path / "mesh_metrics.json", {"F1": 1.0})
    assert _mode(tmp_path / "mesh.ply") == 0o640
    assert _mode(tmp_path / "mesh_metrics.json") == 0o640
    write_mesh(tmp_path / "mesh.ply", mesh, overwrite=True)  # a replaced file too
    assert _mode(tmp_path / "mesh.ply") == 0o640
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


def test_generated_scene_folder_follows_the_umask(tmp_path, umask_027):
    from atlasgs_ns.synth.make_scene import make_scene

    summary = make_scene(tmp_path / "scene", preset="small", num_views=4, width=80, height=60)
    assert _mode(summary.out_dir) == 0o750
    assert _mode(summary.out_dir / "scene.json") == 0o640
    assert "per ground-truth class (label of the GT face nearest to each point)" in summary.format()


def test_atomic_write_replaces_or_refuses_and_leaves_no_temporary_file(tmp_path):
    from atlasgs_ns.file_modes import replace_atomically

    target = tmp_path / "sub" / "out.json"
    replace_atomically(target, b"one")
    replace_atomically(target, b"two")
    assert target.read_bytes() == b"two"
    with pytest.raises(FileExistsError, match="out.json: exists"):
        replace_atomically(target, b"three", overwrite=False)
    assert target.read_bytes() == b"two"
    assert [p.name for p in target.parent.iterdir()] == ["out.json"]
