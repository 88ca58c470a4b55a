"""Floor plan of a structure.json (matplotlib): floor outline, wall segments from above, camera path, scale bar."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Tuple

import numpy as np

from atlasgs_ns.structure_export.atomic import write_bytes_atomic

WALL_COLOR = "#1f3b73"
FLOOR_COLOR = "#e9dcc3"
CAMERA_COLOR = "#d1495b"


def _scale_bar_length(span: float) -> float:
    """A round length (1, 2 or 5 x 10^k metres) near a fifth of the plan's span."""
    target = max(span / 5.0, 1e-3)
    power = 10.0 ** np.floor(np.log10(target))
    return float(min((m * power for m in (1.0, 2.0, 5.0, 10.0)), key=lambda v: abs(v - target)))


def render_floorplan(structure: dict, title: str = "") -> Tuple[bytes, bytes]:
    """(SVG bytes, PNG bytes) of the plan."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    fig = Figure(figsize=(7, 7), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    outline = np.asarray(structure["floor_outline_plan"], dtype=np.float64).reshape(-1, 2)
    path = np.asarray(structure["camera_path_plan"], dtype=np.float64).reshape(-1, 2)
    points = [outline, path]
    if len(outline) >= 3:
        ax.add_patch(Polygon(outline, closed=True, facecolor=FLOOR_COLOR, edgecolor="#b49a6a", lw=1.0,
                             label=f"floor ({structure.get('floor_outline_area_m2', 0.0):.1f} m²)"))
    for i, seg in enumerate(structure["wall_segments"]):
        ends = np.asarray(seg["endpoints_plan"], dtype=np.float64)
        points.append(ends)
        ax.plot(ends[:, 0], ends[:, 1], color=WALL_COLOR, lw=4, solid_capstyle="round",
                label="wall segments" if i == 0 else None)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], "-", color=CAMERA_COLOR, lw=1, alpha=0.6)
        ax.plot(path[:, 0], path[:, 1], "o", color=CAMERA_COLOR, ms=3, label="cameras")
        ax.plot(path[:1, 0], path[:1, 1], "^", color=CAMERA_COLOR, ms=8, label="first camera")
    every = np.concatenate([p for p in points if len(p)], 0) if any(len(p) for p in points) else np.zeros((1, 2))
    lo, hi = every.min(0), every.max(0)
    span = float(max(hi - lo)) or 1.0
    margin = 0.08 * span
    ax.set_xlim(lo[0] - margin, hi[0] + margin)
    ax.set_ylim(lo[1] - margin, hi[1] + margin)
    ax.set_aspect("equal")
    bar = _scale_bar_length(span)
    ax.add_artist(AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", "lower right", pad=0.6, sep=4, frameon=False,
                                  size_vertical=0.012 * span))
    ax.set_xlabel("x (m, plan frame)")
    ax.set_ylabel("y (m, plan frame)")
    ax.grid(True, lw=0.3, alpha=0.5)
    height = structure.get("room_height_m")
    ax.set_title(title + (f"  room height {height:.2f} m" if height is not None else ""), fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    out = []
    for fmt in ("svg", "png"):
        buffer = io.BytesIO()
        fig.savefig(buffer, format=fmt)
        out.append(buffer.getvalue())
    return out[0], out[1]


def write_floorplan(structure: dict, folder: Path, overwrite: bool = False, title: str = "") -> Tuple[Path, Path]:
    """floorplan.svg and floorplan.png in `folder` (atomic writes)."""
    svg, png = render_floorplan(structure, title)
    return (write_bytes_atomic(Path(folder) / "floorplan.svg", svg, overwrite),
            write_bytes_atomic(Path(folder) / "floorplan.png", png, overwrite))
