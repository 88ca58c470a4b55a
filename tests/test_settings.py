"""Settings have one home each: presets list only what differs from the defaults (with reasons), the
paper's schedule is scaled to the training length, and benchmark variants are named configurations."""

from __future__ import annotations

import re
import shlex
import sys
import warnings
from pathlib import Path

import pytest
import tyro

from atlasgs_ns.configs import presets
from atlasgs_ns.configs.method_configs import build_trainer_config
from atlasgs_ns.configs.presets import apply_variant
from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
from atlasgs_ns.model.atlasgs_model import AtlasGSModelConfig
from atlasgs_ns.model.schedule import PAPER_STEPS, SCHEDULE_FIELDS, scale_schedule, starts_past_end

METHODS = ("atlasgs", "atlasgs-urban", "atlasgs-small")
# atlasgs-small's own short schedule, before this refactor (its preset listed these values for 600 steps)
SMALL_SCHEDULE = {("growth", "start_step"): 100, ("growth", "stop_step"): 450, ("growth", "interval"): 50,
                  ("losses", "distortion_start"): 200, ("losses", "normal_consistency_start"): 300,
                  ("structure", "start_3d"): 300, ("structure", "start_2d"): 450, ("structure", "reinit_every"): 100}


def _cli(*args: str):
    """The config ns-train builds from this command line (nerfstudio's own tyro union of methods)."""
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return tyro.cli(AnnotatedBaseConfigUnion, args=list(args))


def _get(config, section: str, name: str):
    return getattr(getattr(config, section), name)


@pytest.mark.parametrize("method", METHODS)
def test_presets_list_only_what_differs_from_the_defaults(method):
    preset = presets.load_preset(method)
    defaults = {"model": AtlasGSModelConfig(), "dataparser": AtlasGSDataParserConfig()}
    for section in ("model", "dataparser"):
        for path, value in presets.leaf_paths(preset.get(section, {})):
            assert presets.field_value(defaults[section], path) != value, f"{method}: {section}.{path} is the default"
    assert "datamanager" not in preset


def test_preset_check_names_the_file_and_the_key():
    where = "atlasgs_ns/presets/x.json"
    with pytest.raises(presets.PresetError, match=r"x.json: key 'datamanager' is not a section"):
        presets.check_preset({"datamanager": {"downscale_factor": 2}, "_why": {"datamanager": "r"}}, where)
    with pytest.raises(presets.PresetError, match=r"'model.voxel_size_m' has no reason"):
        presets.check_preset({"model": {"voxel_size_m": 0.1, "seed": 2}, "_why": {"model.seed": "r"}}, where)
    with pytest.raises(presets.PresetError, match=r"_why names 'model.feature_dim', which the preset does not"):
        presets.check_preset({"model": {"seed": 2}, "_why": {"model.seed": "r", "model.feature_dim": "r"}}, where)
    # a reason on a section covers every field below it
    assert presets.check_preset({"model": {"growth": {"interval": 5}}, "_why": {"model.growth": "r"}}, where) == {
        "model": {"growth": {"interval": 5}}}
    with pytest.raises(presets.PresetError, match=r"'model.growth.intervall' is not a field of GrowthStrategy"):
        presets.apply_overrides(AtlasGSModelConfig(), {"growth": {"intervall": 5}}, "model")


def test_paper_schedule_scales_to_any_length():
    paper = AtlasGSModelConfig()
    assert paper.schedule_steps == PAPER_STEPS
    scaled = scale_schedule(paper, 10000)
    expected = {("growth", "start_step"): 375, ("growth", "stop_step"): 5000, ("losses", "depth_start"): 0,
                ("losses", "normal_start"): 0, ("losses", "distortion_start"): 750,
                ("losses", "normal_consistency_start"): 1750, ("structure", "start_3d"): 1750,
                ("structure", "start_2d"): 5000, ("structure", "reinit_every"): 500}  # 2000 / 4, at least 500
    assert {key: _get(scaled, *key) for key in SCHEDULE_FIELDS} == expected
    assert scaled.schedule_steps == 10000 and scaled.growth.interval == paper.growth.interval
    assert paper.growth.start_step == 1500 and paper.structure.reinit_every == 2000  # the input is not changed
    assert scale_schedule(scaled, PAPER_STEPS).growth.stop_step == 20000
    with pytest.raises(ValueError, match="steps must be >= 1"):
        scale_schedule(paper, 0)


def test_small_preset_keeps_its_own_schedule_exactly():
    config = build_trainer_config("atlasgs-small", "indoor")
    model = config.pipeline.model
    assert config.max_num_iterations == model.schedule_steps == 600
    assert {key: _get(model, *key) for key in SMALL_SCHEDULE} == SMALL_SCHEDULE
    assert config.optimizers["offsets"]["scheduler"].max_steps == 600
    doubled = scale_schedule(model, 1200)
    assert (doubled.growth.start_step, doubled.growth.stop_step, doubled.structure.reinit_every) == (200, 900, 200)


def test_max_num_iterations_on_the_command_line_scales_the_schedule():
    config = _cli("atlasgs", "--max-num-iterations", "10000")
    model = config.pipeline.model
    assert (model.schedule_steps, model.growth.start_step, model.growth.stop_step, model.structure.start_2d) == (
        10000, 375, 5000, 5000)
    assert {entry["scheduler"].max_steps for entry in config.optimizers.values() if entry["scheduler"]} == {10000}
    small = _cli("atlasgs-small")  # the refactor check's command line: its schedule as before
    assert {key: _get(small.pipeline.model, *key) for key in SMALL_SCHEDULE} == SMALL_SCHEDULE
    # the defaults the method registry holds are not changed by a command line
    assert _cli("atlasgs").pipeline.model.growth.start_step == 1500


def test_step_flags_given_on_the_command_line_are_taken_as_given():
    config = _cli("atlasgs", "--max-num-iterations", "3000", "--pipeline.model.growth.start-step", "100",
                  "--pipeline.model.structure.reinit-every", "250")
    model = config.pipeline.model
    assert (model.growth.start_step, model.structure.reinit_every) == (100, 250)  # as given
    assert (model.growth.stop_step, model.structure.start_3d) == (1500, 525)  # the preset's, scaled


def test_unscaled_schedule_past_the_end_warns():
    with pytest.warns(UserWarning, match=r"training ends at step 1000, before .*losses.normal_consistency_start = "
                                         r"7000.*structure.start_2d = 20000"):
        config = _cli("atlasgs", "--max-num-iterations", "1000", "--pipeline.model.schedule-steps", "1000")
    assert config.pipeline.model.structure.start_2d == 20000
    assert starts_past_end(config.pipeline.model, 1000) == [
        "growth.start_step = 1500", "losses.distortion_start = 3000", "losses.normal_consistency_start = 7000",
        "structure.start_3d = 7000", "structure.start_2d = 20000"]


def test_variant_sets_its_fields_and_refuses_a_disagreeing_flag(capsys):
    config = _cli("atlasgs", "--variant", "seeded")
    assert config.variant == "seeded"
    assert config.pipeline.model.max_initial_scale_voxels == 5.0
    assert config.pipeline.datamanager.dataparser.depth_seed_stride == 16
    same = _cli("atlasgs", "--variant", "no-depth", "--pipeline.model.losses.depth", "0")  # agrees: fine
    assert same.pipeline.model.losses.depth == 0.0
    with pytest.raises(SystemExit) as exit_info:
        _cli("atlasgs", "--variant", "no-depth", "--pipeline.model.losses.depth", "0.5")
    assert exit_info.value.code == 2
    assert "--variant no-depth and the command line both set model.losses.depth = 0.5 (variant: 0.0)" in (
        capsys.readouterr().err)
    with pytest.raises(SystemExit):
        _cli("atlasgs", "--variant", "no-such-variant")
    assert "'no-such-variant': unknown" in capsys.readouterr().err


def test_every_variant_applies_to_every_method_and_changes_something():
    variants = presets.load_variants()
    for name in variants:
        changed = False
        for method in METHODS:
            base = build_trainer_config(method, "indoor")
            config = build_trainer_config(method, "indoor")
            config.variant = name
            apply_variant(config)
            apply_variant(config)  # idempotent: a second application agrees with the first
            changed |= (config.pipeline.model != base.pipeline.model
                        or config.pipeline.datamanager.dataparser != base.pipeline.datamanager.dataparser)
        assert changed, f"variant {name} changes no method's configuration"


def test_a_variants_base_preset_fills_what_the_methods_preset_leaves():
    """cpu-city-block over atlasgs-urban: atlasgs-small's schedule and CPU settings, the urban preset's own
    choices (K = 5, pixel-weighted offsets) kept, the variant's fields over both."""
    urban = build_trainer_config("atlasgs-urban", "urban")
    small = build_trainer_config("atlasgs-small", "indoor")
    urban.variant = "cpu-city-block"
    apply_variant(urban)
    model, small_model = urban.pipeline.model, small.pipeline.model
    assert (model.offsets_per_anchor, model.structure.plane_offsets_weighting) == (5, "pixel")
    assert (model.voxel_size_m, model.rasterizer.compile, model.rasterizer.backend) == (0.2, False, "torch")
    assert (model.growth, model.losses, model.schedule_steps) == (small_model.growth, small_model.losses, 600)
    assert model.structure.start_3d == small_model.structure.start_3d == 300
    assert (model.feature_dim, model.semantic_dim) == (small_model.feature_dim, small_model.semantic_dim)
    parser = urban.pipeline.datamanager.dataparser
    assert (parser.downscale_factor, parser.depth_seed_stride, parser.depth_seed_cell_m) == (2, 8, 0.5)


def test_benchmarks_train_the_shared_variants(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import compare_methods
    import depth_prior_ablation

    variants = presets.load_variants()
    for name, (method, variant) in compare_methods.METHODS.items():
        assert variant is None or variant in variants, name
    for name, variant in depth_prior_ablation.VARIANTS.items():
        assert variant is None or variant in variants, name
    args = compare_methods.ns_train_args("atlasgs-seeded", tmp_path, 3000, tmp_path / "runs")
    assert args[:3] == ["atlasgs", "--variant", "seeded"]
    assert not any(arg.startswith("--pipeline.model.") for arg in args)  # the schedule follows --max-num-iterations
    assert args[args.index("--max-num-iterations") + 1] == "3000"


def test_urban_benchmark_extra_train_args_reach_every_method_before_the_dataparser(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import urban_benchmark

    extra = ["--pipeline.model.losses.depth", "0"]
    cpu = urban_benchmark.ns_train_args("atlasgs-urban-no-2d", "cpu", tmp_path, 600, tmp_path / "runs", extra)
    assert cpu[-4:] == ["--pipeline.model.structure.use-2d", "False", *extra]
    splat = urban_benchmark.ns_train_args("splatfacto", "gpu", tmp_path, 3000, tmp_path / "runs", extra)
    assert splat[-3:] == [*extra, "atlasgs-data"]  # after the dataparser they would be its arguments
    plain = urban_benchmark.ns_train_args("atlasgs-urban", "gpu", tmp_path, 3000, tmp_path / "runs")
    assert "--pipeline.model.losses.depth" not in plain
    assert urban_benchmark.ns_train_args("atlasgs-urban", "gpu", tmp_path, 3000, tmp_path / "runs", extra) == [
        *plain, *extra]


def test_run_configs_from_before_the_refactor_still_load():
    """tests/run_config_before_issue19.yml: the atlasgs config.yml as ns-train wrote it at commit 195ac6a
    (flat rasterizer_backend / semantic_pass / compile_surfel_math, anchor_growth.GrowthConfig, losses.compile)."""
    import yaml

    text = (Path(__file__).parent / "run_config_before_issue19.yml").read_text()
    config = yaml.load(text, Loader=yaml.Loader)
    model = config.pipeline.model
    assert model.rasterizer.backend == "auto" and model.rasterizer.semantic_pass == "merged"
    assert model.rasterizer.compile is False
    assert type(model.growth).__name__ == "GrowthStrategy" and model.growth.start_step == 1500
    assert not hasattr(model.losses, "compile") and model.losses.depth == 0.25
    assert config.variant == "" and model.schedule_steps == PAPER_STEPS


def _doc_commands() -> list:
    """The `ns-train ...` examples of README.md and docs/*.md (those without "...")."""
    root = Path(__file__).resolve().parents[1]
    text = "\n".join(p.read_text() for p in [root / "README.md", *sorted((root / "docs").glob("*.md"))])
    return [c for c in re.findall(r"`(ns-train [^`]*)`", text) if "..." not in c]


def test_documented_ns_train_examples_parse_as_written(tmp_path):
    """Every `ns-train ...` example of the README and docs/ is a valid command line (flags, variant, values)."""
    commands = _doc_commands()
    assert len(commands) >= 5, commands
    for command in commands:
        args = [str(tmp_path) if a in ("SCENE", "BLOCK") else a for a in shlex.split(command)[1:]]
        try:
            _cli(*args)
        except SystemExit as exc:  # tyro's parse error
            pytest.fail(f"documented example does not parse: {command} (exit {exc.code})")


def test_documented_scaled_schedule_example_holds():
    """docs/training.md's worked example: `--max-num-iterations 10000` grows anchors from step 375 to 5000 and
    starts the 2D structure term at 5000."""
    assert "ns-train atlasgs --data SCENE --max-num-iterations 10000" in _doc_commands()
    model = _cli("atlasgs", "--data", "SCENE", "--max-num-iterations", "10000").pipeline.model
    assert (model.growth.start_step, model.growth.stop_step, model.structure.start_2d) == (375, 5000, 5000)


def test_learning_rate_decay_follows_the_run_unless_given():
    def decay_steps(config) -> set:
        return {e["scheduler"].max_steps for e in config.optimizers.values() if e.get("scheduler") is not None}

    assert decay_steps(_cli("atlasgs", "--data", "SCENE", "--max-num-iterations", "600")) == {600}
    assert decay_steps(_cli("atlasgs-urban", "--data", "SCENE", "--max-num-iterations", "600",
                            "--lr-decay-steps", "40000")) == {40000}
    with pytest.raises(SystemExit):
        _cli("atlasgs", "--data", "SCENE", "--lr-decay-steps", "0")


def test_saving_a_run_config_puts_the_prior_alignment_cache_beside_it(tiny_scene, tmp_path):
    """ns-train's save_config points the dataparser's prior_alignment_cache at the run folder, so the config.yml
    that ns-export loads names the file training wrote; a path set by the user is kept."""
    import yaml

    config = build_trainer_config("atlasgs", "indoor")
    config.data = config.pipeline.datamanager.data = config.pipeline.datamanager.dataparser.data = tiny_scene
    config.output_dir, config.experiment_name, config.timestamp = tmp_path, "scene", "run"
    config.save_config()
    expected = config.get_base_dir() / "prior_alignment.pt"
    assert config.pipeline.datamanager.dataparser.prior_alignment_cache == expected
    saved = yaml.load((config.get_base_dir() / "config.yml").read_text(), Loader=yaml.Loader)
    assert saved.pipeline.datamanager.dataparser.prior_alignment_cache == expected
    mine = build_trainer_config("atlasgs", "indoor")
    mine.data = mine.pipeline.datamanager.data = mine.pipeline.datamanager.dataparser.data = tiny_scene
    mine.output_dir, mine.experiment_name, mine.timestamp = tmp_path, "scene", "other"
    mine.pipeline.datamanager.dataparser.prior_alignment_cache = tmp_path / "mine.pt"
    mine.save_config()
    assert mine.pipeline.datamanager.dataparser.prior_alignment_cache == tmp_path / "mine.pt"
