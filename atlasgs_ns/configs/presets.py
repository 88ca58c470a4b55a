"""Loading the JSON presets of `configs/` (`configs/` at the repository root links to `atlasgs_ns/presets/`)."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources
from typing import Any, Dict


def load_preset(name: str) -> Dict[str, Any]:
    text = resources.files("atlasgs_ns.presets").joinpath(f"{name}.json").read_text()
    data = json.loads(text)
    data.pop("_comment", None)
    return data


def apply_overrides(config: Any, overrides: Dict[str, Any], where: str = "config") -> Any:
    """Sets dataclass fields from a nested dict; unknown keys are errors (a typo must not pass silently)."""
    names = {f.name for f in dataclasses.fields(config)}
    for key, value in overrides.items():
        if key not in names:
            raise KeyError(f"preset key '{where}.{key}' is not a field of {type(config).__name__}")
        current = getattr(config, key)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            apply_overrides(current, value, f"{where}.{key}")
        else:
            setattr(config, key, value)
    return config
