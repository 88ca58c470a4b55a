"""Evaluation settings per scene kind: a room is scored at 5 cm, a city block at 25 cm.

| kind   | threshold | samples per mesh | max depth of a scored sample                    |
|--------|-----------|------------------|-------------------------------------------------|
| indoor | 5 cm      | 200,000          | none                                            |
| urban  | 25 cm     | 2,000,000        | 95th percentile of the GT depth the cameras see |

The urban threshold is 5x the indoor one for a block ~8x wider than a room, seen from 4-36 m instead
of 1-6 m; 2M samples keep the sample spacing (about 4 cm over 3,700 m^2 of ground truth) well below the
threshold. The max depth drops the farthest 5 % of what the cameras see (ground at grazing angles at the
block's edge), where a rendered pixel covers more than the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np


@dataclass(frozen=True)
class EvalScale:
    threshold: float
    """metres"""
    n_samples: int
    max_depth_percentile: Optional[float]
    """percentile of the valid GT depth over all cameras; None: no max depth"""


EVAL_SCALES: Dict[str, EvalScale] = {
    "indoor": EvalScale(threshold=0.05, n_samples=200_000, max_depth_percentile=None),
    "urban": EvalScale(threshold=0.25, n_samples=2_000_000, max_depth_percentile=95.0),
}


def eval_scale(kind: str) -> EvalScale:
    if kind not in EVAL_SCALES:
        raise ValueError(f"unknown scene kind {kind!r}; expected one of {sorted(EVAL_SCALES)}")
    return EVAL_SCALES[kind]


def depth_percentile(depths: list, percentile: float) -> float:
    """The `percentile`-th percentile of the finite positive values of the depth maps (inf when there are none)."""
    values = [d[np.isfinite(d) & (d > 0)] for d in (np.asarray(x, dtype=np.float64) for x in depths)]
    values = np.concatenate(values) if values else np.zeros(0)
    return float(np.percentile(values, percentile)) if len(values) else float("inf")
