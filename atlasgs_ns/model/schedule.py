"""The training schedule: the step fields of the model config, written once for `schedule_steps` steps (the
paper's 40k: the dataclass defaults), and the one function that fits them to another training length, as
gsplat's simple_trainer `Config.adjust_steps` does.

`growth.interval` is not scaled: it is how often anchors are judged (in view in 40 % of those steps),
a property of the refinement, not of the schedule's length.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Collection, List, Tuple

if TYPE_CHECKING:
    from atlasgs_ns.model.atlasgs_model import AtlasGSModelConfig

PAPER_STEPS = 40000
SCHEDULE_FIELDS: Tuple[Tuple[str, str], ...] = (
    ("growth", "start_step"), ("growth", "stop_step"),
    ("losses", "depth_start"), ("losses", "normal_start"), ("losses", "distortion_start"),
    ("losses", "normal_consistency_start"),
    ("structure", "start_3d"), ("structure", "start_2d"), ("structure", "reinit_every"),
)
STARTS = {("growth", "start_step"), ("losses", "depth_start"), ("losses", "normal_start"),
          ("losses", "distortion_start"), ("losses", "normal_consistency_start"), ("structure", "start_3d"),
          ("structure", "start_2d")}
MIN_REINIT_EVERY = 500
"""Scaling never brings the plane check below this period (each check decodes every anchor and runs RANSAC,
about 1 s at paper scale), unless the schedule already had a shorter one."""


def _scaled(section: str, name: str, value: int, factor: float) -> int:
    if value <= 0:
        return value  # 0 = from the first step; stays so at any length
    scaled = max(1, int(round(value * factor)))
    if (section, name) == ("structure", "reinit_every"):
        scaled = max(scaled, min(value, MIN_REINIT_EVERY))
    return scaled


def scale_schedule(model: AtlasGSModelConfig, steps: int,
                   keep: Collection[Tuple[str, str]] = ()) -> AtlasGSModelConfig:
    """A copy of `model` whose step fields, except the (section, field) pairs in `keep`, are scaled from
    `model.schedule_steps` to `steps` steps (rounded, at least 1 where they were positive) and whose
    `schedule_steps` is `steps`; `model` itself is unchanged."""
    if steps < 1:
        raise ValueError(f"scale_schedule: steps must be >= 1, got {steps}")
    if steps == model.schedule_steps:
        return model
    factor = steps / model.schedule_steps
    sections = {section: getattr(model, section) for section, _ in SCHEDULE_FIELDS}
    changes: dict = {section: {} for section in sections}
    for section, name in SCHEDULE_FIELDS:
        if (section, name) not in keep:
            changes[section][name] = _scaled(section, name, getattr(sections[section], name), factor)
    replaced = {section: dataclasses.replace(sections[section], **fields) for section, fields in changes.items()}
    return dataclasses.replace(model, schedule_steps=steps, **replaced)


def changed_fields(model: AtlasGSModelConfig, baseline: AtlasGSModelConfig) -> List[Tuple[str, str]]:
    """The step fields of `model` that differ from `baseline` (set on the command line or by a variant)."""
    return [(section, name) for section, name in SCHEDULE_FIELDS
            if getattr(getattr(model, section), name) != getattr(getattr(baseline, section), name)]


def starts_past_end(model: AtlasGSModelConfig, steps: int) -> List[str]:
    """'section.field = value' for every start step at or past the end of `steps` steps of training."""
    late = []
    for section, name in SCHEDULE_FIELDS:
        value = getattr(getattr(model, section), name)
        if (section, name) in STARTS and value >= steps:
            late.append(f"{section}.{name} = {value}")
    return late
