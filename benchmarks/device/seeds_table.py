"""The table of `gpu.sh seeds`: per seed the training's figures, the mesh scores and the no-ceiling flag.

    python benchmarks/device/seeds_table.py OUT_DIR EXPORT_DIR SEED [SEED ...]
"""

from __future__ import annotations

import json
import re
import statistics
import sys
from pathlib import Path


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def main(out: Path, exports: Path, seeds: list) -> None:
    print("| seed | s / 1k (concurrent) | test PSNR | anchors | F1 % | CD cm | ceiling rejected (log lines) |")
    print("|---|---|---|---|---|---|---|")
    scores = []
    for seed in seeds:
        train = _load(out / f"seed_{seed}.json")
        mesh = _load(exports / f"seed_{seed}.export.metrics.json")
        log = out / f"seed_{seed}.log"
        rejected = len(re.findall(r"ceiling rejected", log.read_text(errors="replace"))) if log.is_file() else "-"
        if "F1" in mesh:
            scores.append(mesh["F1"])
        print(f"| {seed} | {train.get('seconds_per_1k_steps', '-')} | {train.get('test_psnr', float('nan')):.2f} | "
              f"{train.get('anchors', '-')} | {mesh.get('F1', float('nan')):.1f} | {mesh.get('CD', float('nan')):.2f} | "
              f"{rejected} |")
    if scores:
        median = statistics.median(scores)
        print(f"\nmedian F1 {median:.1f}, worst {min(scores):.1f} ({median - min(scores):.1f} below the median)")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:])
