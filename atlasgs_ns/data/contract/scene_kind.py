"""The scene kind a method trains with: scene.json's "kind" must agree with the method's own kind.

The methods differ in more than the ceiling plane (`atlasgs-urban` also has K = 5 surfels per anchor), so an
urban scene given to `atlasgs` is refused with the method to use, instead of silently training a city with
indoor settings or an indoor preset without its ceiling. A scene whose scene.json has no "kind" (or no
scene.json) takes the method's kind.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from atlasgs_ns.data.contract.errors import SceneDataError

SceneKind = Literal["indoor", "urban"]

METHOD_FOR_KIND = {"indoor": "atlasgs", "urban": "atlasgs-urban"}
WHAT_THE_KIND_MEANS = {"indoor": "floor and ceiling planes", "urban": "a ground plane, no ceiling"}


def resolve_scene_kind(method_kind: str, scene_kind: Optional[str], scene_json: Path,
                       method: str = "this method") -> SceneKind:
    """`method_kind` when the scene declares no kind (`scene_kind` None) or the same one; otherwise a
    SceneDataError naming scene.json, the method to use instead and the option that keeps this one."""
    if scene_kind is None or scene_kind == method_kind:
        return method_kind  # type: ignore[return-value]
    raise SceneDataError(
        scene_json,
        f'"kind" is "{scene_kind}" but {method} trains {method_kind} scenes ({WHAT_THE_KIND_MEANS[method_kind]}); '
        f"train it with `ns-train {METHOD_FOR_KIND[scene_kind]}`, or keep this method's other settings with "
        f"`--pipeline.model.scene-kind {scene_kind}`",
    )
