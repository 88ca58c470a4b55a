"""Shared test setup: the repo root and tests/ on sys.path, and tiny contract scenes."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent
for path in (str(REPO_ROOT), str(TESTS_DIR)):
    if path not in sys.path:
        sys.path.insert(0, path)

from scene_factory import write_tiny_scene  # noqa: E402

from atlasgs_ns.engine.cpu_threads import apply_cpu_threads  # noqa: E402

apply_cpu_threads()  # the tests use the thread count training uses (README, "CPU threads")


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a test module: the test machine's 2 cores are shared and torch's pool thrashes."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def tiny_scene(tmp_path: Path) -> Path:
    """A valid 4-image contract scene (24x32, PNG semantics, npy depth and normal priors, sparse/0 .bin)."""
    return write_tiny_scene(tmp_path / "scene")


@pytest.fixture
def make_tiny_scene(tmp_path: Path):
    """write_tiny_scene(**kwargs) into a fresh folder under tmp_path (call it several times if needed)."""
    counter = iter(range(1_000_000))

    def make(**kwargs) -> Path:
        return write_tiny_scene(tmp_path / f"scene_{next(counter)}", **kwargs)

    return make
