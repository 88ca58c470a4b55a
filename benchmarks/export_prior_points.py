"""Seconds of the export's depth-prior points (the background box's support) of a run trained without prior seeds:
fitting the priors' alignments again (the exporter before) against back-projecting the dataparser's alignments.

Parses SCENE with the atlasgs-data parser (depth_seed_stride 0, as the atlasgs method trains), then builds the
prior points both ways and compares them and the scene box they give (export/scene_defaults.input_scene_box).
Times are wall seconds and, in brackets, the process's CPU seconds.

    python benchmarks/export_prior_points.py /work/runs/shared/demo_scene --json benchmarks/results/2026-12-25_export_speed/prior_points.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def _clock():
    return time.perf_counter(), time.process_time()


def _since(start) -> dict:
    wall, cpu = _clock()
    return {"wall_s": round(wall - start[0], 2), "cpu_s": round(cpu - start[1], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    from atlasgs_ns.data import contract
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, normalised_to_original
    from atlasgs_ns.data.prior_seeds import aligned_prior_points, depth_prior_seed_points
    from atlasgs_ns.data.scene_metadata import SCENE_METADATA_KEY
    from atlasgs_ns.export.render_views import metric_prior_alignments
    from atlasgs_ns.export.scene_defaults import input_scene_box

    start = _clock()
    outputs = AtlasGSDataParserConfig(data=args.scene, depth_seed_stride=0).setup().get_dataparser_outputs("train")
    parse = _since(start)
    scene = outputs.metadata[SCENE_METADATA_KEY]
    model = read_colmap_model(contract.find_sparse_dir(scene.scene_dir))
    by_stem = {Path(v.name).stem: v for v in model.views}
    views = [by_stem[stem] for stem in scene.image_stems]

    start = _clock()
    refit, _, _ = depth_prior_seed_points(model, views, scene.priors.depth, outputs.image_filenames,
                                          scene.depth_prior_kind, 8)
    before = _since(start)
    start = _clock()
    reused = aligned_prior_points(views, scene.priors.depth, metric_prior_alignments(scene), scene.depth_prior_kind, 8)
    after = _since(start)

    sfm = normalised_to_original(scene.points.xyz.double(), outputs.dataparser_transform.double(),
                                 float(outputs.dataparser_scale)).numpy()
    centres = np.stack([np.linalg.inv(v.world_to_camera)[:3, 3] for v in views])
    box_before, box_after = input_scene_box(sfm, refit, centres), input_scene_box(sfm, reused, centres)
    result = {
        "scene": str(args.scene), "views": len(views), "dataparser_load": parse,
        "prior_points_refit": dict(before, points=int(len(refit))),
        "prior_points_reused": dict(after, points=int(len(reused))),
        "scene_box_refit": [box_before.lo.tolist(), box_before.hi.tolist()],
        "scene_box_reused": [box_after.lo.tolist(), box_after.hi.tolist()],
        "scene_box_max_abs_diff_m": float(max(np.abs(box_before.lo - box_after.lo).max(),
                                              np.abs(box_before.hi - box_after.hi).max())),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
