"""`atlasgs-priors SCENE [options]`: monocular depth, normal and semantic priors for a scene folder."""

from __future__ import annotations

import sys
from typing import Optional, Sequence

import tyro

from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.priors.pipeline import PriorsConfig, compute_priors


def main(argv: Optional[Sequence[str]] = None) -> int:
    config = tyro.cli(PriorsConfig, args=list(argv) if argv is not None else None)
    try:
        results = compute_priors(config)
    except SceneDataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    for task, result in results.items():
        source = f" from {result.source}" if result.source else ""
        print(f"{task}: {len(result.written)} written{source}, {len(result.skipped)} already present (skipped)")
    return 0


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
