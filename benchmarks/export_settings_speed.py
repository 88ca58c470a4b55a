"""Seconds of the export's "settings" steps on synthetic frames (no model): background exclusion against a box,
depth_trunc, the rendered-depth box and resolve_fusion_settings with the voxel default.

N random 480x640 depth frames (5 % invalid pixels), like a room's rendered views. Runs the code on PYTHONPATH, so
PYTHONPATH=<other checkout> times another commit on the same frames.

    PYTHONPATH=. python benchmarks/export_settings_speed.py --views 120 --json benchmarks/results/2026-12-25_export_speed/settings_after.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=120)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    import atlasgs_ns
    from atlasgs_ns.export.mesh_export import _exclude_all, resolve_fusion_settings
    from atlasgs_ns.export.scene_defaults import SceneBox, default_depth_trunc, exclude_outside_box
    from atlasgs_ns.fusion.frames import DepthFrame
    from atlasgs_ns.fusion.tsdf_torch import robust_depth_box

    rng = np.random.default_rng(0)
    frames = []
    for _ in range(args.views):
        depth = rng.uniform(0.5, 6.0, (480, 640)).astype(np.float32)
        depth[rng.random((480, 640)) < 0.05] = 0.0
        viewmat = np.eye(4)
        viewmat[:3, 3] = rng.normal(size=3)
        frames.append(DepthFrame(depth=depth, K=np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]),
                                 viewmat=viewmat))
    seconds, values = {}, {}

    def timed(name, fn):
        start = time.perf_counter()
        out = fn()
        seconds[name] = round(time.perf_counter() - start, 3)
        return out

    box = SceneBox(np.full(3, -5.0), np.full(3, 5.0))
    kept, removed = timed("exclude_outside_box", lambda: _exclude_all(frames, lambda f: exclude_outside_box(f, box)))
    values["background_pixels"] = removed["pixels"]
    values["depth_trunc"] = timed("default_depth_trunc", lambda: default_depth_trunc(kept))
    lo, hi = timed("robust_depth_box", lambda: robust_depth_box(kept, values["depth_trunc"], 0.0))
    values["depth_box"] = [lo.tolist(), hi.tolist()]
    settings = timed("resolve_fusion_settings", lambda: resolve_fusion_settings(kept, None, None))
    values["voxel_size"] = settings["voxel_size"][0]
    result = {"code": str(Path(atlasgs_ns.__file__).parents[1]), "views": args.views, "seconds": seconds,
              "values": values}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
