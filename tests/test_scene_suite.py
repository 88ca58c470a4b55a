"""Tests of the suite benchmark (benchmarks/scene_suite.py): the baseline's alignment, resuming, the outputs."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from atlasgs_ns.synth.make_scene import make_scene

_SPEC = importlib.util.spec_from_file_location(
    "scene_suite", Path(__file__).resolve().parents[1] / "benchmarks" / "scene_suite.py")
suite_bench = importlib.util.module_from_spec(_SPEC)
sys.modules["scene_suite"] = suite_bench  # dataclasses look their module up there
_SPEC.loader.exec_module(suite_bench)


@pytest.fixture(scope="module")
def affine_scene(tmp_path_factory):
    """A small scene whose depth priors are exactly 0.5 * depth + 0.3 (an affine prior without warp)."""
    scene = make_scene(tmp_path_factory.mktemp("bench") / "s", seed=4, num_views=12, width=200, height=150).out_dir
    for path in sorted((scene / "gt/depth").glob("*.npy")):
        np.save(scene / "depth_priors" / path.name, (0.5 * np.load(path) + 0.3).astype(np.float32))
    return scene


@pytest.mark.slow  # generates a scene (COLMAP) and fuses it
def test_baseline_aligns_each_prior_to_the_sfm_depths(affine_scene):
    frames, counts = suite_bench.baseline_frames(affine_scene)
    assert counts["sfm"] >= 1 and sum(counts.values()) == 12 and len(frames) == counts["sfm"] + counts["seeds"]
    truth = suite_bench.exact_frames(affine_scene)
    by_pose = {f.viewmat.tobytes(): f for f in truth}
    for frame in frames:
        gt = by_pose[frame.viewmat.tobytes()].depth
        valid = gt > 0
        assert np.median(np.abs(frame.depth[valid] - gt[valid]) / gt[valid]) < 0.05  # SfM noise: a few %
        raw = 0.5 * gt[valid] + 0.3
        assert np.median(np.abs(raw - gt[valid]) / gt[valid]) > 0.2  # what the alignment undid


@pytest.mark.slow  # generates a scene (COLMAP) and fuses it
def test_exact_fusion_scores_near_perfect(affine_scene, tmp_path):
    member = suite_bench.Member("s", affine_scene, "tuning")
    result = suite_bench.run_fusion_part("exact-fusion", member, tmp_path, None)
    assert result["F1"] > 90 and result["views_fused"] == 12 and (tmp_path / "meshes/s.exact-fusion.ply").is_file()


def _fake(tmp_path: Path) -> dict:
    scenes = {"a": {"group": "tuning", "kind": "indoor", "views": 32, "sfm_points": 100, "views_under_10_points": 3},
              "b": {"group": "held-out", "kind": "indoor", "views": 24, "sfm_points": 50, "views_under_10_points": 9}}
    results = {"a/baseline/-": {"F1": 40.0, "CD": 9.0, "aligned": {"sfm": 20, "seeds": 10, "unaligned": 2}},
               "a/exact-fusion/-": {"F1": 97.0, "CD": 1.0},
               "a/preset/42": {"F1": 50.0, "CD": 6.0, "gravity_error_deg": 0.5, "floor_height_error_m": -0.02,
                               "ceiling_height_error_m": 0.03, "wall_dir_max_deg": 4.0},
               "a/preset/1": {"F1": 60.0, "CD": 5.0, "gravity_error_deg": 0.3, "floor_height_error_m": -0.01,
                              "ceiling_height_error_m": 0.01, "wall_dir_max_deg": 2.0},
               "b/baseline/-": {"F1": 30.0, "CD": 12.0},
               "b/preset/42": {"error": "training failed (see log)"},
               "b/preset/1": {"F1": 20.0, "CD": 30.0, "gravity_error_deg": 2.0, "floor_height_error_m": 0.1,
                              "ceiling_height_error_m": None, "wall_dir_max_deg": 9.0}}
    return {"scenes": scenes, "results": results}


def test_pending_jobs_skip_done_entries_and_retry_failed_ones(tmp_path):
    data = _fake(tmp_path)
    members = [suite_bench.Member("a", tmp_path, "tuning"), suite_bench.Member("b", tmp_path, "held-out")]
    jobs = suite_bench.pending_jobs(members, ["baseline", "exact-fusion", "preset"], [42, 1], data["results"])
    names = [(m.name, part, seed) for m, part, seed in jobs]
    assert names == [("b", "exact-fusion", None), ("b", "preset", 42)]  # b/preset/1 is done, 42 failed


def test_rows_table_csv_and_plot(tmp_path):
    data = _fake(tmp_path)
    rows = {r["scene"]: r for r in suite_bench.scene_rows(data)}
    a = rows["a"]
    assert a["preset_F1"] == 55.0 and a["preset_F1_worst"] == 50.0 and a["preset_F1_best"] == 60.0
    assert a["preset_floor_cm"] == pytest.approx(1.5) and a["preset_wall_dir_max_deg"] == 3.0
    assert rows["b"]["preset_F1"] == 20.0 and rows["b"]["baseline_F1"] == 30.0 and rows["b"]["preset_seeds"] == 1
    assert rows["b"]["preset_no_ceiling"] == 1 and a["preset_no_ceiling"] == 0
    text = suite_bench.table(data)
    assert text.index("### tuning") < text.index("### held-out")
    assert "| a | 32 | 100 | 3 | 40.0 | 9.00 | 97.0 | 55.0 (50.0-60.0) |" in text
    assert "| held-out | 1 | 30.0 (1) | - | 20.0 (1) | - |" in text
    assert "- (no ceiling in 1 of 1)" in text  # a run without a ceiling is said so
    suite_bench.write_outputs(tmp_path, data)
    assert json.loads((tmp_path / "results.json").read_text()) == data
    with (tmp_path / "results.csv").open() as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == 7 and {r["group"] for r in table} == {"tuning", "held-out"}
    assert next(r for r in table if r["part"] == "baseline" and r["scene"] == "a")["aligned_unaligned"] == "2"
    assert (tmp_path / "f1_per_scene.png").stat().st_size > 1000
