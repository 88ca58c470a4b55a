"""SCENE/scene.json: scene kind, units and depth-prior kind."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Literal, Optional, Sequence

from atlasgs_ns.data.contract.constants import DEPTH_PRIOR_KINDS, SCENE_JSON, SCENE_KINDS, UNIT_ALIASES, UNITS_TO_METERS
from atlasgs_ns.data.contract.errors import SceneDataError


@dataclass(frozen=True)
class SceneMeta:
    kind: Literal["indoor", "urban"] = "indoor"
    kind_declared: bool = False
    """Whether scene.json names the kind (otherwise `kind` is the default and a method's own kind applies)."""
    units: str = "meters"
    """Canonical unit name, one of UNITS_TO_METERS."""
    depth_prior: Literal["depth", "disparity"] = "depth"
    path: Optional[Path] = None
    """scene.json, or None when the scene has none (all defaults)."""
    extra: Dict[str, object] = field(default_factory=dict)
    """Keys the contract does not define (e.g. generator parameters), kept as read."""

    @property
    def declared_kind(self) -> Optional[str]:
        """`kind` when scene.json names it, else None."""
        return self.kind if self.kind_declared else None

    @property
    def meters_per_unit(self) -> Optional[float]:
        return UNITS_TO_METERS[self.units]


def _choice(path: Path, data: dict, key: str, allowed: Sequence[str], default: str) -> str:
    value = data.get(key, default)
    if not isinstance(value, str):
        raise SceneDataError(path, f'"{key}" must be a string, one of {list(allowed)}; got {value!r}')
    if value not in allowed:
        raise SceneDataError(path, f'unknown "{key}" value {value!r}; expected one of {list(allowed)}')
    return value


def read_scene_json(scene: Path) -> SceneMeta:
    """Reads SCENE/scene.json; a missing file means all defaults (indoor, meters, depth)."""
    path = Path(scene) / SCENE_JSON
    if not path.exists():
        return SceneMeta()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise SceneDataError(path, f"not UTF-8 text ({err})") from None
    except json.JSONDecodeError as err:
        raise SceneDataError(path, f"invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    if not isinstance(data, dict):
        raise SceneDataError(path, f"must hold a JSON object, got {type(data).__name__}")
    kind = _choice(path, data, "kind", SCENE_KINDS, "indoor")
    depth_prior = _choice(path, data, "depth_prior", DEPTH_PRIOR_KINDS, "depth")
    units = data.get("units", "meters")
    if not isinstance(units, str):
        raise SceneDataError(path, f'"units" must be a string; got {units!r}')
    units = UNIT_ALIASES.get(units.lower(), units.lower())
    if units not in UNITS_TO_METERS:
        raise SceneDataError(path, f'unknown "units" value {data["units"]!r}; expected one of {list(UNITS_TO_METERS)}')
    extra = {k: v for k, v in data.items() if k not in ("kind", "units", "depth_prior")}
    return SceneMeta(kind=kind, kind_declared="kind" in data, units=units, depth_prior=depth_prior, path=path,  # type: ignore[arg-type]
                     extra=extra)

