"""Presets and variants as data (atlasgs_ns/presets/*.json; `configs/` at the repository root links there).

A preset (one per method) lists only what differs from the dataclass defaults (the paper's values), each
leaf with its reason in `_why`. Its sections are named after the config they fill: `trainer`
(AtlasGSTrainerConfig), `machine` (MachineConfig), `model` (AtlasGSModelConfig, nested dataclasses as
nested objects) and `dataparser` (AtlasGSDataParserConfig). A variant (variants.json) is a named overlay
of `model` and `dataparser` fields applied on top of any method's preset: `ns-train METHOD --variant NAME`;
a variant with a `base` preset also takes that preset's settings wherever the method's own preset sets nothing.
"""

from __future__ import annotations

import dataclasses
import json
from importlib import resources
from typing import Any, Dict, Iterator, List, Tuple

from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
from atlasgs_ns.model.atlasgs_model import AtlasGSModelConfig

PRESET_SECTIONS = ("trainer", "machine", "model", "dataparser")
VARIANT_SECTIONS = ("model", "dataparser")


class PresetError(ValueError):
    """A preset or variant file that does not say what it must (message names the file and the key)."""


def _read(file_name: str) -> Dict[str, Any]:
    path = resources.files("atlasgs_ns.presets").joinpath(file_name)
    if not path.is_file():
        raise PresetError(f"atlasgs_ns/presets/{file_name}: no such preset")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise PresetError(f"atlasgs_ns/presets/{file_name}: not valid JSON ({err})") from None


def leaf_paths(tree: Dict[str, Any], prefix: str = "") -> Iterator[Tuple[str, Any]]:
    """('section.field.subfield', value) for every non-object value of a nested dict."""
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from leaf_paths(value, path + ".")
        else:
            yield path, value


def _check_sections(data: Dict[str, Any], allowed: Tuple[str, ...], where: str) -> None:
    for key, value in data.items():
        if key not in allowed:
            raise PresetError(f"{where}: key '{key}' is not a section ({', '.join(allowed)})")
        if not isinstance(value, dict):
            raise PresetError(f"{where}: section '{key}' must be an object, got {type(value).__name__}")


def _check_reasons(settings: Dict[str, Any], why: Dict[str, str], where: str) -> None:
    """Every leaf needs a reason on itself or on a section above it; every reason must name something listed."""
    leaves = [path for path, _ in leaf_paths(settings)]
    for path in leaves:
        if not any(path == key or path.startswith(key + ".") for key in why):
            raise PresetError(f"{where}: '{path}' has no reason in _why (say why it differs from the default)")
    for key in why:
        if not any(path == key or path.startswith(key + ".") for path in leaves):
            raise PresetError(f"{where}: _why names '{key}', which the preset does not set")


def check_preset(data: Dict[str, Any], where: str) -> Dict[str, Any]:
    """The sections of a preset's JSON object, checked (known sections, a reason for every setting)."""
    data = dict(data)
    data.pop("_comment", None)
    why = data.pop("_why", {})
    _check_sections(data, PRESET_SECTIONS, where)
    _check_reasons(data, why, where)
    return data


def load_preset(name: str) -> Dict[str, Any]:
    """The checked sections of preset `name` (atlasgs_ns/presets/NAME.json)."""
    return check_preset(_read(f"{name}.json"), f"atlasgs_ns/presets/{name}.json")


def load_variants() -> Dict[str, Dict[str, Any]]:
    """name -> {"base": preset name (optional), "model": {...}, "dataparser": {...}} from
    atlasgs_ns/presets/variants.json (the "about" text checked and dropped)."""
    data = _read("variants.json")
    data.pop("_comment", None)
    variants = {}
    for name, variant in data.items():
        where = f"atlasgs_ns/presets/variants.json: variant '{name}'"
        variant = dict(variant)
        if not str(variant.pop("about", "")).strip():
            raise PresetError(f"{where}: needs an 'about' text")
        base = variant.pop("base", None)
        _check_sections(variant, VARIANT_SECTIONS, where)
        if base is not None:
            load_preset(str(base))  # an unknown base preset fails here, naming its file
            variant["base"] = str(base)
        variants[name] = variant
    return variants


def _set_path(tree: Dict[str, Any], path: str, value: Any) -> None:
    *parents, leaf = path.split(".")
    for key in parents:
        tree = tree.setdefault(key, {})
    tree[leaf] = value


def variant_overlay(variant: Dict[str, Any], method_name: str) -> Dict[str, Dict[str, Any]]:
    """The `model` / `dataparser` fields `variant` sets over `method_name`'s preset: its `base` preset's
    settings of those sections that the method's preset does not set, then the variant's own fields."""
    overlay: Dict[str, Dict[str, Any]] = {}
    if "base" in variant:
        own = {path for path, _ in leaf_paths(load_preset(method_name))}
        base = {k: v for k, v in load_preset(variant["base"]).items() if k in VARIANT_SECTIONS}
        for path, value in leaf_paths(base):
            if path not in own:
                _set_path(overlay, path, value)
    for path, value in leaf_paths({k: v for k, v in variant.items() if k in VARIANT_SECTIONS}):
        _set_path(overlay, path, value)
    return overlay


def apply_overrides(config: Any, overrides: Dict[str, Any], where: str = "config") -> Any:
    """Sets dataclass fields from a nested dict; unknown keys are errors (a typo must not pass silently)."""
    names = {f.name for f in dataclasses.fields(config)}
    for key, value in overrides.items():
        if key not in names:
            raise PresetError(f"preset key '{where}.{key}' is not a field of {type(config).__name__}")
        current = getattr(config, key)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            apply_overrides(current, value, f"{where}.{key}")
        else:
            setattr(config, key, value)
    return config


def field_value(config: Any, path: str) -> Any:
    """The value of dotted field `path` ('growth.start_step') of a nested dataclass."""
    for name in path.split("."):
        config = getattr(config, name)
    return config


def overlay_conflicts(current: Any, baseline: Any, overrides: Dict[str, Any], where: str) -> List[str]:
    """Fields the overlay `overrides` sets that `current` already changed away from `baseline` to a third
    value (a command-line flag and a variant disagreeing): 'where.field = value (variant: value)'."""
    out = []
    for path, value in leaf_paths(overrides):
        now = field_value(current, path)
        if now != field_value(baseline, path) and now != value:
            out.append(f"{where}.{path} = {now!r} (variant: {value!r})")
    return out


def preset_model_and_dataparser(method_name: str) -> Tuple[AtlasGSModelConfig, AtlasGSDataParserConfig]:
    """The model and dataparser configs of a method: the dataclass defaults with its preset applied."""
    preset = load_preset(method_name)
    model = apply_overrides(AtlasGSModelConfig(), preset.get("model", {}), "model")
    dataparser = apply_overrides(AtlasGSDataParserConfig(), preset.get("dataparser", {}), "dataparser")
    return model, dataparser


def apply_variant(config: Any) -> None:
    """Applies variant `config.variant` (atlasgs_ns/presets/variants.json) over the model and dataparser
    configs of `config` (an AtlasGSTrainerConfig: method_name, variant, pipeline). A field the command line
    changed from the preset to a value other than the variant's is an error naming both, so neither silently
    wins."""
    variants = load_variants()
    if config.variant not in variants:
        raise PresetError(f"--variant {config.variant!r}: unknown; atlasgs_ns/presets/variants.json has "
                          f"{', '.join(sorted(variants))}")
    method_name = config.method_name or "atlasgs"
    overlay = variant_overlay(variants[config.variant], method_name)
    model, dataparser = preset_model_and_dataparser(method_name)
    targets = {"model": (config.pipeline.model, model),
               "dataparser": (config.pipeline.datamanager.dataparser, dataparser)}
    conflicts = []
    for section, overrides in overlay.items():
        current, baseline = targets[section]
        conflicts += overlay_conflicts(current, baseline, overrides, section)
    if conflicts:
        raise PresetError(f"--variant {config.variant} and the command line both set " + "; ".join(conflicts))
    for section, overrides in overlay.items():
        apply_overrides(targets[section][0], overrides, section)
