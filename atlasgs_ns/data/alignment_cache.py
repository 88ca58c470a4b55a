"""The training split's depth-prior alignment, seeds and plane points saved beside a run and read back on load.

The joint alignment of the priors (data/prior_seeds.py) is the slowest part of the dataparser; a run's later
loads (ns-export, ns-eval) need the same result, so the first load writes it and the others read it. A cache
is used only when it was made from the same inputs: the same training images, prior files (size and mtime),
dataparser settings and normalisation; anything else recomputes it.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Optional, Sequence, Tuple

import torch

from atlasgs_ns.data.scene_metadata import PriorDepthAlignment, PriorPlanePoints, PriorSeeds
from atlasgs_ns.file_modes import replace_atomically

CACHE_NAME = "prior_alignment.pt"

Aligned = Tuple[PriorDepthAlignment, Optional[PriorSeeds], Optional[PriorPlanePoints]]


def cache_key(stems: Sequence[str], prior_files: Sequence[Path], settings: dict, transform: torch.Tensor,
              scale: float) -> dict:
    """What the alignment depends on: image stems, each prior file's (name, size, mtime_ns), the dataparser
    settings, and the normalisation (transform [3, 4], scale)."""
    files = [(Path(p).name, Path(p).stat().st_size, Path(p).stat().st_mtime_ns) for p in prior_files]
    return {"stems": list(stems), "files": files, "settings": dict(settings),
            "transform": [float(v) for v in transform.reshape(-1).tolist()], "scale": float(scale)}


def save_aligned(path: Path, key: dict, aligned: Aligned) -> None:
    """Write `aligned` with its key (atomically: a concurrent reader sees the old file or the new one)."""
    import io

    alignment, seeds, planes = aligned
    buffer = io.BytesIO()
    torch.save({"key": key, "alignment": asdict(alignment), "seeds": None if seeds is None else asdict(seeds),
                "planes": None if planes is None else asdict(planes)}, buffer)
    replace_atomically(Path(path), buffer.getvalue())


def load_aligned(path: Path, key: dict) -> Optional[Aligned]:
    """The saved alignment when `path` exists and was made with `key`, else None."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # a truncated or foreign file: recompute
        return None
    if not isinstance(saved, dict) or saved.get("key") != key:
        return None
    seeds, planes = saved["seeds"], saved["planes"]
    return (PriorDepthAlignment(**saved["alignment"]), None if seeds is None else PriorSeeds(**seeds),
            None if planes is None else PriorPlanePoints(**planes))
