"""benchmarks/device/gpu.sh, the one driver of the GPU calls: argument handling and the commands each call runs,
through its --dry-run mode (no GPU, no setup, no training)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DRIVER = REPO / "benchmarks" / "device" / "gpu.sh"
SUBCOMMANDS = ("setup", "smoke", "quick", "compare", "quality", "pair", "seeds", "long", "speed", "ab", "one-call", "urban",
               "counts")


def _run(*args: str, env: dict | None = None, dry: bool = True) -> subprocess.CompletedProcess:
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"  # python3 for ns_train_args
    full_env = {k: v for k, v in os.environ.items() if k not in ("OUT", "ALONE", "METHODS", "BEFORE")}
    full_env.update({"PATH": path, **(env or {})})
    command = ["bash", str(DRIVER)] + (["--dry-run"] if dry else []) + list(args)
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, env=full_env, timeout=120)


def _dry_commands(out: str) -> list:
    return [line[len("[dry-run] "):] for line in out.splitlines() if line.startswith("[dry-run] ")]


def test_the_driver_parses_and_lists_every_subcommand():
    assert subprocess.run(["bash", "-n", str(DRIVER)]).returncode == 0
    result = _run("help", dry=False)
    assert result.returncode == 0
    for name in SUBCOMMANDS:
        assert re.search(rf"^  {name} ", result.stdout, re.M), name
    unknown = _run("qualty", dry=False)
    assert unknown.returncode == 2 and "unknown subcommand 'qualty'" in unknown.stderr


def test_a_real_call_without_out_stops_before_the_setup(tmp_path):
    result = _run("pair", "3000", dry=False)
    assert result.returncode == 2 and "$OUT is not set" in result.stderr
    assert "pip" not in result.stdout + result.stderr


def test_quality_trains_the_alone_methods_first_then_the_variants_under_one_deadline():
    result = _run("quality", ".device/scenes/full", "3000", "atlasgs-no-depth", "550",
                  env={"ALONE": "splatfacto atlasgs"})
    assert result.returncode == 0, result.stderr
    commands = _dry_commands(result.stdout)
    trained = [re.search(r"--methods (\S+)", c).group(1) for c in commands if "compare_methods.py" in c]
    assert trained == ["splatfacto", "atlasgs", "atlasgs-no-depth"]
    assert all("--scene .device/scenes/full --steps 3000" in c for c in commands if "compare_methods.py" in c)
    limits = [int(m.group(1)) for c in commands for m in [re.match(r"timeout (\d+):", c)] if m]
    assert len(limits) == 3 and all(500 <= t <= 550 for t in limits)
    assert commands[0].startswith("setup:") and commands[1].startswith("nvidia-smi")


def test_pair_trains_each_method_alone_with_the_time_left():
    result = _run("pair", "3000", "470", env={"METHODS": "splatfacto atlasgs atlasgs-eager"})
    assert result.returncode == 0, result.stderr
    commands = [c for c in _dry_commands(result.stdout) if "train_and_measure" in c]
    assert [re.search(r"--experiment-name (\S+)", c).group(1) for c in commands] == \
        ["splatfacto", "atlasgs", "atlasgs-eager"]
    assert all("--max-num-iterations 3000" in c and "--data .device/scenes/full" in c for c in commands)
    limits = [int(m.group(1)) for c in _dry_commands(result.stdout) for m in [re.match(r"timeout (\d+):", c)] if m]
    assert limits[0] <= 465 and limits == sorted(limits, reverse=True)


@pytest.mark.parametrize("args, expected", [
    (("smoke", "S", "20"), ["rasterizer_parity.py", "-- atlasgs --data S", "-- splatfacto --data S"]),
    (("quick", "S", "30"), ["rasterizer_parity.py --quick", "--max-num-iterations 30"]),
    (("compare", "S", "40", "atlasgs", "splatfacto"), ["--methods atlasgs", "--methods splatfacto"]),
    (("long", "atlasgs", "11000"), ["--max-num-iterations 11000"]),
    (("urban", "U", "500"), ["urban_benchmark.py --scene U --mode gpu --steps 500",
                             "--methods atlasgs-urban splatfacto atlasgs-urban-no-structure"]),
    (("speed", "S", "60", "70"), ["profile_now.json", "profile_before.json", "--max-num-iterations 70"]),
    (("ab", "S", "50"), ["--steps 50", "profile_A.json", "--fast", "profile_B.json", "--slow"]),
    (("counts", "S", "40"), ["step_proxy.py --out /tmp/counts -- atlasgs --data S --max-num-iterations 40",
                             "counts.tgz"]),
    (("one-call", "S", "80", "90", "atlasgs"), ["profile.json", "--methods splatfacto", "--methods atlasgs",
                                                 "profile_separate.json", "profile_before.json", "profile_eager.json",
                                                 "rasterizer_speed.py"]),
])
def test_every_subcommand_runs_its_steps_in_order(args, expected, tmp_path):
    env = {"BEFORE": str(tmp_path / "old.tgz"), "FLAG_A": "--fast", "FLAG_B": "--slow"}
    result = _run(*args, env=env)
    assert result.returncode == 0, result.stderr
    text = "\n".join(_dry_commands(result.stdout))
    positions = [text.find(item) for item in expected]
    assert all(p >= 0 for p in positions), (expected, text)
    assert positions == sorted(positions)


def _config_has(config, flag: str) -> bool:
    node = config
    for part in flag.lstrip("-").replace("-", "_").split("."):
        if not hasattr(node, part):
            return False
        node = getattr(node, part)
    return True


def test_every_ns_train_flag_the_benchmarks_and_docs_spell_is_a_config_field():
    """A flag renamed in the config (e.g. --pipeline.model.losses.compile -> rasterizer.compile) would only fail
    on the GPU machine, minutes into a call: every --pipeline.* / --machine.* flag in the driver, the benchmark
    scripts and the READMEs must name a field of the atlasgs trainer config."""
    from atlasgs_ns.configs.method_configs import build_trainer_config

    config = build_trainer_config("atlasgs-urban", "urban")
    sources = [DRIVER, *sorted((REPO / "benchmarks").glob("*.py")), REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
               REPO / "benchmarks" / "device" / "README.md"]
    flags = {f for path in sources for f in re.findall(r"--(?:pipeline|machine)\.[a-z0-9_.-]+[a-z0-9]", path.read_text())}
    assert flags, "no flags found: the pattern no longer matches the scripts"
    assert [f for f in sorted(flags) if not _config_has(config, f)] == []


def test_urban_concurrent_starts_one_run_per_method_then_merges_their_results():
    result = _run("urban", "U", "500", "400", env={"CONCURRENT": "1", "METHODS": "atlasgs-urban splatfacto"})
    assert result.returncode == 0, result.stderr
    runs = [c for c in _dry_commands(result.stdout) if "urban_benchmark.py" in c]
    assert len(runs) == 3, runs
    started = sorted(re.search(r"--methods (\S+) --out (\S+)", c).groups() for c in runs[:2])  # in either order
    assert started == [("atlasgs-urban", "/tmp/urban/atlasgs-urban"), ("splatfacto", "/tmp/urban/splatfacto")]
    assert all("--scene U --mode gpu --steps 500" in c for c in runs[:2])
    assert "--merge" in runs[2] and runs[2].endswith("--out /tmp/urban")
    limits = [int(m.group(1)) for c in _dry_commands(result.stdout) for m in [re.match(r"timeout (\d+):", c)] if m]
    assert len(limits) == 2 and all(390 <= t <= 400 for t in limits)


def test_urban_merge_joins_the_runs_and_names_a_missing_one(tmp_path, capsys):
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("urban_benchmark", REPO / "benchmarks" / "urban_benchmark.py")
    urban = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(urban)
    for name in ("atlasgs-urban", "splatfacto"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(f'{{"{name}": {{"error": "{name} failed"}}}}')
    out = tmp_path / "merged"
    urban.merge([tmp_path / "atlasgs-urban" / "results.json", tmp_path / "gone" / "results.json",
                 tmp_path / "splatfacto" / "results.json"], out)
    assert json.loads((out / "results.json").read_text()) == {"atlasgs-urban": {"error": "atlasgs-urban failed"},
                                                             "splatfacto": {"error": "splatfacto failed"}}
    rows = (out / "table.md").read_text().splitlines()
    assert len(rows) == 4 and rows[2].startswith("| atlasgs-urban | atlasgs-urban failed")
    assert "gone/results.json: no results" in capsys.readouterr().out


def test_pair_exports_the_named_methods_with_the_defaults():
    result = _run("pair", "3000", "560", env={"METHODS": "splatfacto atlasgs", "EXPORT": "atlasgs"})
    assert result.returncode == 0, result.stderr
    commands = _dry_commands(result.stdout + result.stderr)
    exports = [c for c in commands if "-m atlasgs_ns.export" in c]
    assert len(exports) == 1 and "--voxel-size" not in exports[0] and "--semantic-mesh" not in exports[0]
    assert any("atlasgs_ns.eval.eval_mesh" in c for c in commands)


def test_seeds_trains_every_seed_and_exports_without_the_structure_step():
    result = _run("seeds", "3000", "42 7")
    assert result.returncode == 0, result.stderr
    commands = _dry_commands(result.stdout + result.stderr)
    trainings = [c for c in commands if "train_and_measure" in c]
    assert sorted(re.search(r"--machine.seed (\d+)", c).group(1) for c in trainings) == ["42", "7"]
    exports = [c for c in commands if "-m atlasgs_ns.export" in c]
    assert len(exports) == 2 and all("--semantic-mesh False" in c and "--voxel-size 0.02" in c for c in exports)


def test_seeds_table_gives_median_worst_and_rejected_ceilings(tmp_path):
    import json

    for seed, f1, rejected in (("1", 98.0, 0), ("2", 90.0, 3), ("3", 96.0, 0)):
        (tmp_path / f"seed_{seed}.json").write_text(json.dumps({"seconds_per_1k_steps": 50.0, "test_psnr": 33.0, "anchors": 10}))
        (tmp_path / f"seed_{seed}.export.metrics.json").write_text(json.dumps({"F1": f1, "CD": 2.0}))
        (tmp_path / f"seed_{seed}.log").write_text("x; ceiling rejected\n" * rejected)
    table = subprocess.run([sys.executable, str(REPO / "benchmarks" / "device" / "seeds_table.py"), str(tmp_path),
                            str(tmp_path), "1", "2", "3"], capture_output=True, text=True, check=True).stdout
    rows = [line for line in table.splitlines() if line.startswith("| 2 ")]
    assert rows and rows[0].rstrip().endswith("| 3 |")
    assert "median F1 96.0, worst 90.0 (6.0 below the median)" in table
