"""Markdown table of `atlasgs-eval-structure` results, one column per export, misses in bold.

    python benchmarks/structure_table.py "upright s0=DIR/up-s0_eval_structure.json" "rotated s0=..." > table.md

Each argument is `COLUMN=FILE` (or a bare FILE, named after it). Rows and targets are those of the issue's done
criteria: gravity within 1 deg, floor and ceiling heights within 2 cm, wall directions within 2 deg, and the mesh
labels at least the pseudo-labels' per-class recall (on the surface, and over all covered pixels for "other").
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

GRAVITY_DEG = 1.0
HEIGHT_M = 0.02
DIRECTION_DEG = 2.0
CLASSES = ("other", "wall", "floor", "ceiling")


def bold(text: str, miss: bool) -> str:
    return f"**{text}**" if miss else text


def height_cell(result: dict, plane: str) -> str:
    learned = result.get(f"{plane}_height_error_m")
    if learned is None:
        return "-"
    mesh = result.get(f"{plane}_mesh_fit_height_error_m")
    mesh_text = "-" if mesh is None else f"{100 * mesh:+.2f}"
    return bold(f"{100 * learned:+.2f} cm", abs(learned) > HEIGHT_M) + f"; {mesh_text}"


def directions_cell(result: dict) -> str:
    summary = result["wall_direction_error_deg"]
    count = f"{summary['recovered']} / {summary['seen']}"
    errors = [bold(f"{d['error_deg']:.2f}", d["error_deg"] > DIRECTION_DEG) for d in result["wall_directions"]]
    return bold(count, summary["recovered"] < summary["seen"]) + "; " + ", ".join(errors)


def segments_cell(result: dict) -> str:
    s = result["wall_segment_error"]
    return (f"{s['matched']} / {s['true']} ({s['exported']}); mean {100 * s['mean_abs_offset_m']:.1f}, "
            f"max {100 * s['max_abs_offset_m']:.1f}")


def labels_cell(result: dict, name: str, on_surface: bool) -> str:
    views = result["labels_in_views"]
    suffix = "_on_surface_pct" if on_surface else "_pct"
    mesh, pseudo = views["mesh_labels" + suffix][name], views["pseudo_labels" + suffix][name]
    return bold(f"{mesh:.2f} / {pseudo:.2f}", mesh < pseudo)


def rows(results: list[dict]) -> list[tuple[str, list[str]]]:
    table = [
        ("gravity error (< 1 deg)",
         [bold(f"{r['gravity_error_deg']:.2f} deg", r["gravity_error_deg"] > GRAVITY_DEG) for r in results]),
        ("floor height error, learned indicators (< 2 cm); mesh's plane", [height_cell(r, "floor") for r in results]),
        ("ceiling height error, learned indicators (< 2 cm); mesh's plane",
         [height_cell(r, "ceiling") for r in results]),
        ("wall directions recovered (< 2 deg); errors", [directions_cell(r) for r in results]),
        ("wall segments matched (exported); offset errors (cm)", [segments_cell(r) for r in results]),
    ]
    for name in CLASSES:
        table.append((f"{name} labels on the surface: mesh / pseudo (%)",
                      [labels_cell(r, name, on_surface=True) for r in results]))
    table.append(("other labels, all covered pixels: mesh / pseudo (%)",
                  [labels_cell(r, "other", on_surface=False) for r in results]))
    return table


def markdown(columns: list[str], results: list[dict]) -> str:
    lines = ["| metric (target) | " + " | ".join(columns) + " |", "| --- |" + " --- |" * len(columns)]
    lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in rows(results)]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    columns, results = [], []
    for arg in argv:
        column, _, file = arg.rpartition("=")
        path = Path(file)
        if not path.is_file():
            print(f"structure_table: {path}: no such file", file=sys.stderr)
            return 2
        columns.append(column or path.name.removesuffix("_eval_structure.json"))
        results.append(json.loads(path.read_text()))
    sys.stdout.write(markdown(columns, results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
