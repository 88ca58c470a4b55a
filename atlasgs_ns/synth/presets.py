"""Scene presets: size, view count and SfM matching strategy."""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class ScenePreset:
    kind: str  # indoor | urban
    num_views: int
    width: int
    height: int
    hfov_deg: float = 70.0
    supersample: int = 2  # s x s rays per pixel for the RGB (antialiasing)
    matching: str = "exhaustive"  # exhaustive | covisible (pairs from the known geometry)
    num_objects: int = 3
    num_buildings: int = 6
    max_edge: float = 0.25  # GT mesh tessellation (metres)

    def with_overrides(self, **kwargs) -> "ScenePreset":
        return replace(self, **{k: v for k, v in kwargs.items() if v is not None})


PRESETS: dict[str, ScenePreset] = {
    "small": ScenePreset("indoor", 32, 320, 240),
    "full": ScenePreset("indoor", 120, 640, 480, matching="covisible"),
    "urban-small": ScenePreset("urban", 32, 320, 240),
    "urban-full": ScenePreset("urban", 120, 640, 480, matching="covisible"),
}


def get_preset(name: str) -> ScenePreset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
