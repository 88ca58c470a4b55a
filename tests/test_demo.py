"""scripts/demo.sh: resume after a kill, the summary, and which warnings it silences (stand-in commands)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from atlasgs_ns.bench.demo_summary import summary_lines

REPO = Path(__file__).resolve().parents[1]
FAKE_BIN = Path(__file__).resolve().parent / "fake_demo_bin"


@pytest.fixture
def demo_repo(tmp_path):
    """A copy of scripts/demo.sh whose .venv/bin holds the stand-ins of tests/fake_demo_bin and a real python."""
    root = tmp_path / "repo"
    (root / "scripts").mkdir(parents=True)
    shutil.copy(REPO / "scripts" / "demo.sh", root / "scripts" / "demo.sh")
    bin_dir = root / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    for tool in FAKE_BIN.iterdir():
        (bin_dir / tool.name).symlink_to(tool)
    (bin_dir / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (bin_dir / "python").chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(REPO), "FAKE_LOG": str(tmp_path / "calls.log")}
    env.pop("DEMO_DIR", None)
    return root, env, tmp_path / "calls.log"


def _demo(root: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "scripts/demo.sh"], cwd=root, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow  # runs scripts/demo.sh twice
@pytest.mark.parametrize("cut_short", [False, True], ids=["killed", "killed-while-saving"])
def test_killed_demo_resumes_from_its_checkpoint_and_prints_the_summary(demo_repo, cut_short):
    root, env, calls = demo_repo
    if cut_short:  # the kill also left a newer, incomplete checkpoint: resume from the last complete one
        env = {**env, "FAKE_CUT_CKPT": "1"}
    first = _demo(root, env)
    assert first.returncode == 137, (first.stdout, first.stderr)  # training was killed half-way
    assert "[demo] train failed" in first.stderr and "300 (50.00%)" in first.stdout
    run = root / "outputs/demo/runs/scene/atlasgs-small/demo"
    assert (run / "nerfstudio_models/step-000000300.ckpt").is_file()

    second = _demo(root, env)
    assert second.returncode == 0, (second.stdout, second.stderr)
    trains = [line for line in calls.read_text().splitlines() if line.startswith("ns-train ")]
    assert len(trains) == 2 and "--load-dir" not in trains[0]
    assert f"--load-dir outputs/demo/runs/scene/atlasgs-small/demo/nerfstudio_models" in trains[1]
    assert (run / "nerfstudio_models/step-000000300.ckpt").is_file()  # the checkpoint survived the re-run
    assert (run / "step-000000400.ckpt.incomplete").is_file() == cut_short
    assert not (run / "nerfstudio_models/step-000000400.ckpt").exists()
    assert sum(line.startswith("atlasgs-make-scene") for line in calls.read_text().splitlines()) == 1  # reused
    out = second.stdout
    assert "resuming the interrupted run" in out
    assert "PSNR 27.50 dB, SSIM 0.875" in out and "Acc 3.21 cm, Comp 4.56 cm, CD 3.88 cm, F1 64.6 % (at 5 cm)" in out
    assert re.search(r"time: +scene 0 s \(reused\), check \d+ s, train \d+ s \(resumed from step-000000300\.ckpt\)", out)
    assert (root / "outputs/demo/logs/train.log").is_file()

    third = _demo(root, env)  # trained: nothing is trained again
    assert third.returncode == 0 and "train: reused" in third.stdout
    assert sum(line.startswith("ns-train ") for line in calls.read_text().splitlines()) == 2


def test_summary_without_results_says_what_is_missing(tmp_path):
    lines = summary_lines(tmp_path)
    assert "no eval.json" in lines[1] and "no mesh_metrics.json" in lines[2]
    (tmp_path / "eval.json").write_text(json.dumps({"results": {"psnr": 20.0, "ssim": 0.5, "lpips": 0.25}}))
    assert "PSNR 20.00 dB, SSIM 0.500, LPIPS 0.250" in summary_lines(tmp_path)[1]


def _demo_warning_filters() -> str:
    match = re.search(r'^export PYTHONWARNINGS="([^"]*)"$', (REPO / "scripts/demo.sh").read_text(), re.M)
    assert match, "demo.sh sets no PYTHONWARNINGS line"
    return match.group(1)


def test_demo_silences_only_the_known_third_party_notices():
    filters = _demo_warning_filters()
    assert all(f.split(":")[0] == "ignore" and len(f.split(":")) >= 4 and f.split(":")[3] for f in filters.split(","))
    code = "\n".join([
        "import warnings",
        "from pathlib import Path",
        "from atlasgs_ns.data import contract",
        "contract.warn_missing_folder(Path('scene') / 'depth_priors')",  # the plugin's own
        "warnings.warn('LPIPS is unavailable and will not be reported (OSError: offline)')",
        "warnings.warn_explicit('`torch.jit.script` is deprecated.', FutureWarning, 'x.py', 1, module='torch.jit._script')",
    ])
    env = {**os.environ, "PYTHONWARNINGS": filters, "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "depth_priors: not found, depth prior loss switched off" in result.stderr
    assert "LPIPS is unavailable" in result.stderr
    assert "torch.jit.script" not in result.stderr
