"""The summary that `scripts/demo.sh` prints at its end: what the demo got, where it is, how long each stage took.

    python -m atlasgs_ns.bench.demo_summary DEMO_DIR

Reads DEMO_DIR/eval.json (ns-eval), DEMO_DIR/mesh_metrics.json (atlasgs-eval-mesh),
DEMO_DIR/mesh/export.json (ns-export atlasgs-mesh) and DEMO_DIR/logs/timings.tsv (one
`stage<TAB>seconds<TAB>note` line per stage the demo ran or reused), and prints a few lines.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

RUN = Path("runs/scene/atlasgs-small/demo")


def read_json(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_timings(path: Path) -> List[Tuple[str, float, str]]:
    """(stage, seconds, note) per line of timings.tsv; malformed lines are skipped."""
    rows = []
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return rows
    for line in lines:
        parts = line.split("\t")
        try:
            rows.append((parts[0], float(parts[1]), parts[2] if len(parts) > 2 else ""))
        except (IndexError, ValueError):
            continue
    return rows


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{int(seconds // 60)} min {seconds % 60:02.0f} s"


def render_line(eval_json: Optional[dict]) -> str:
    if eval_json is None:
        return "renders:  no eval.json (ns-eval did not finish)"
    r: Dict[str, float] = eval_json.get("results", {})
    parts = [f"PSNR {r['psnr']:.2f} dB" if "psnr" in r else "PSNR n/a",
             f"SSIM {r['ssim']:.3f}" if "ssim" in r else "SSIM n/a",
             f"LPIPS {r['lpips']:.3f}" if "lpips" in r else "LPIPS n/a (weights not available offline)"]
    return "renders:  test views (ns-eval): " + ", ".join(parts)


def mesh_line(metrics: Optional[dict]) -> str:
    if metrics is None:
        return "mesh:     no mesh_metrics.json (export or evaluation did not finish)"
    threshold_cm = 100.0 * float(metrics.get("threshold_m", 0.05))
    return (f"mesh:     vs gt/mesh.ply: Acc {metrics['Acc']:.2f} cm, Comp {metrics['Comp']:.2f} cm, "
            f"CD {metrics['CD']:.2f} cm, F1 {metrics['F1']:.1f} % (at {threshold_cm:g} cm)")


def summary_lines(demo: Path) -> List[str]:
    demo = Path(demo)
    export = read_json(demo / "mesh" / "export.json")
    faces = f" ({export['faces']} faces)" if export and "faces" in export else ""
    lines = [f"[demo] summary of {demo}",
             "  " + render_line(read_json(demo / "eval.json")),
             "  " + mesh_line(read_json(demo / "mesh_metrics.json")),
             f"  files:    run {demo / RUN} (config.yml, checkpoints), renders' metrics {demo / 'eval.json'},",
             f"            mesh {demo / 'mesh' / 'mesh.ply'}{faces}, mesh metrics {demo / 'mesh_metrics.json'}, "
             f"logs {demo / 'logs'}"]
    timings = read_timings(demo / "logs" / "timings.tsv")
    if timings:
        stages = ", ".join(f"{name} {_duration(s)}" + (f" ({note})" if note else "") for name, s, note in timings)
        lines.append(f"  time:     {stages}; total {_duration(sum(s for _, s, _ in timings))}")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1 or args[0].startswith("-"):
        print("usage: python -m atlasgs_ns.bench.demo_summary DEMO_DIR", file=sys.stderr)
        return 2
    print("\n".join(summary_lines(Path(args[0]))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
