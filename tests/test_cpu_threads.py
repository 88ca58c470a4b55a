"""The CPU thread count (ATLASGS_CPU_THREADS): precedence, the default, and where it is applied."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from atlasgs_ns.engine.cpu_threads import apply_cpu_threads, cpu_thread_count, default_cpu_threads, effective_cpu_threads

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("cores, expected", [(1, 1), (2, 1), (3, 1), (4, 2), (16, 8)])
def test_default_leaves_half_the_cores_free(cores, expected):
    assert default_cpu_threads(cores) == expected
    assert cpu_thread_count({}, cpu_count=cores) == expected


def test_precedence_of_the_settings():
    assert cpu_thread_count({"ATLASGS_CPU_THREADS": "3", "OMP_NUM_THREADS": "1"}, cpu_count=2) == 3
    assert cpu_thread_count({"OMP_NUM_THREADS": "4"}, cpu_count=2) is None  # the user's OpenMP setting stands
    assert effective_cpu_threads({"OMP_NUM_THREADS": "4"}, cpu_count=2) == 4
    assert cpu_thread_count({"ATLASGS_CPU_THREADS": " ", "OMP_NUM_THREADS": ""}, cpu_count=8) == 4
    for bad in ("0", "-2", "two", "1.5"):
        with pytest.raises(ValueError, match="ATLASGS_CPU_THREADS"):
            cpu_thread_count({"ATLASGS_CPU_THREADS": bad})


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_apply_sets_torch_threads(restore_threads):
    torch.set_num_threads(2)
    assert apply_cpu_threads({"ATLASGS_CPU_THREADS": "1"}) == 1 and torch.get_num_threads() == 1
    assert apply_cpu_threads({"OMP_NUM_THREADS": "1"}) == 1  # left alone: still 1


def test_a_cpu_pipeline_applies_the_setting(tiny_scene, tmp_path, monkeypatch, restore_threads):
    from atlasgs_ns.configs.method_configs import build_trainer_config

    monkeypatch.setenv("ATLASGS_CPU_THREADS", "1")
    torch.set_num_threads(2)
    config = build_trainer_config("atlasgs-small", "indoor")
    config.pipeline.datamanager.data = tiny_scene
    config.pipeline.datamanager.dataparser.downscale_factor = 1
    config.pipeline.datamanager.dataparser.depth_seed_stride = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        config.pipeline.setup(device="cpu")  # what ns-train, ns-eval and ns-export all build
    assert torch.get_num_threads() == 1


def test_scripts_get_the_count_from_the_same_place():
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "ATLASGS_CPU_THREADS")}
    env["PYTHONPATH"] = str(REPO)
    run = lambda **extra: subprocess.run([sys.executable, "-m", "atlasgs_ns.engine.cpu_threads"], capture_output=True,
                                         text=True, env={**env, **extra}, timeout=120)
    assert run().stdout.strip() == str(default_cpu_threads())
    assert run(ATLASGS_CPU_THREADS="3").stdout.strip() == "3"
    assert run(OMP_NUM_THREADS="5").stdout.strip() == "5"
    for script in ("scripts/demo.sh", "scripts/test.sh"):
        text = (REPO / script).read_text()
        assert "python -m atlasgs_ns.engine.cpu_threads)" in text and "export OMP_NUM_THREADS" in text, script
