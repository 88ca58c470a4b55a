"""Segmentation label names (ADE20K, COCO-panoptic / COCO-stuff) -> the contract's 4 groups.

Groups: 0 other, 1 wall, 2 floor, 3 ceiling (`contract.CLASS_NAMES`). Classes are matched by *name*
(the checkpoint's `config.id2label`), never by id, so any label order works. A name matches when one
of its comma-separated synonyms (lower-cased, stripped: "floor, flooring" -> {"floor", "flooring"})
is listed below; COCO names like "wall-brick" also match by their prefix before the first "-".

Decisions (tested in tests/test_priors.py):
- Doors and windows are part of the wall plane: "door", "double door", "screen door", "windowpane",
  "window", "door-stuff", "window-other", and blinds ("blind", "window-blind", which cover windows).
  Curtains hang in front of the wall and stay "other".
- Rugs and carpets lie on the floor: "rug", "carpet", "carpeting", "rug-merged".
- Urban scenes (scene.json "kind": "urban") follow the paper's Atlanta world for cities: building
  facades are walls ("building", "edifice", "house", "skyscraper", "building-other-merged"), and
  the ground is the floor ("road", "sidewalk", "pavement", "path", "earth", "ground", "land", "runway",
  "dirt track", "grass", "field", "pavement-merged", "dirt-merged", "grass-merged", "gravel",
  "playingfield", "railroad", "platform"). Indoors those are "other"
  (a building seen through a window is not a wall of the room).
- Every other class, including things on walls (paintings, mirrors, shelves) and stairs, is "other".
"""

from __future__ import annotations

from typing import Dict, Literal, Mapping

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from atlasgs_ns.data.contract import CLASS_NAMES, NUM_CLASSES

OTHER, WALL, FLOOR, CEILING = 0, 1, 2, 3
SceneKind = Literal["indoor", "urban"]

_INDOOR_SYNONYMS: Dict[str, int] = {
    **dict.fromkeys(["wall", "door", "double door", "screen door", "windowpane", "window", "blind",
                     "door-stuff", "window-other", "window-blind"], WALL),
    **dict.fromkeys(["floor", "flooring", "rug", "carpet", "carpeting", "rug-merged"], FLOOR),
    **dict.fromkeys(["ceiling"], CEILING),
}
_URBAN_SYNONYMS: Dict[str, int] = {
    **_INDOOR_SYNONYMS,
    **dict.fromkeys(["building", "edifice", "house", "skyscraper", "building-other-merged"], WALL),
    **dict.fromkeys(["road", "route", "sidewalk", "pavement", "path", "earth", "ground", "land", "soil",
                     "runway", "dirt track", "grass", "field", "pavement-merged", "dirt-merged",
                     "grass-merged", "gravel", "playingfield", "railroad", "platform"], FLOOR),
}
# COCO-stuff style names "<prefix>-<material>" ("wall-brick", "floor-marble", "ceiling-tile").
_COCO_PREFIXES: Dict[str, int] = {"wall": WALL, "window": WALL, "door": WALL, "floor": FLOOR, "ceiling": CEILING}


def group_of_label(name: str, scene_kind: SceneKind = "indoor") -> int:
    """The group (0 other, 1 wall, 2 floor, 3 ceiling) of one segmentation class name."""
    table = _URBAN_SYNONYMS if scene_kind == "urban" else _INDOOR_SYNONYMS
    synonyms = [s.strip().lower() for s in str(name).split(",") if s.strip()]
    for synonym in synonyms:
        if synonym in table:
            return table[synonym]
    for synonym in synonyms:
        prefix, dash, _ = synonym.partition("-")
        if dash and prefix in _COCO_PREFIXES:
            return _COCO_PREFIXES[prefix]
    return OTHER


def class_to_group(id2label: Mapping[int, str], scene_kind: SceneKind = "indoor") -> np.ndarray:
    """Group per class id -> int64 [C] with C = max id + 1 (ids missing from id2label are "other").

    Raises ValueError when no class maps to wall or to floor: the checkpoint was not trained on a label
    set this mapping knows (ADE20K, COCO-panoptic, COCO-stuff).
    """
    ids = {int(k): v for k, v in id2label.items()}
    if not ids:
        raise ValueError("the checkpoint has no class names (config.id2label is empty)")
    groups = np.zeros(max(ids) + 1, dtype=np.int64)
    for class_id, name in ids.items():
        groups[class_id] = group_of_label(name, scene_kind)
    missing = [CLASS_NAMES[g] for g in (WALL, FLOOR) if not (groups == g).any()]
    if missing:
        raise ValueError(
            f"no class of the checkpoint maps to {' or '.join(missing)} (its labels: {_preview(ids)}); "
            "use an ADE20K or COCO-panoptic Mask2Former checkpoint"
        )
    return groups


def group_probabilities(
    class_probs: Float[Tensor, "B C H W"], groups: np.ndarray
) -> Float[Tensor, "B 4 H W"]:
    """Sums per-class probabilities into the 4 groups (input need not be normalised; output sums to 1
    wherever the input sums to a positive value, and is all-zero elsewhere)."""
    if class_probs.shape[1] != len(groups):
        raise ValueError(f"{class_probs.shape[1]} class channels but a mapping for {len(groups)} classes")
    one_hot = torch.zeros(len(groups), NUM_CLASSES, dtype=class_probs.dtype, device=class_probs.device)
    one_hot[torch.arange(len(groups)), torch.as_tensor(groups, device=class_probs.device)] = 1.0
    grouped = torch.einsum("bchw,cg->bghw", class_probs, one_hot)
    total = grouped.sum(1, keepdim=True)
    return torch.where(total > 0, grouped / total.clamp_min(1e-12), torch.zeros_like(grouped))


def _preview(ids: Mapping[int, str], n: int = 8) -> str:
    names = [repr(ids[i]) for i in sorted(ids)[:n]]
    return ", ".join(names) + (f", ... ({len(ids) - n} more)" if len(ids) > n else "")
