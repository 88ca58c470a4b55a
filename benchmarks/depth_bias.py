"""Where a trained run's surfaces sit against the truth, per true class: the signed error of the rendered depth
over the training views (rendered minus true z-depth, pixels with accumulation >= 0.5), and the signed distance of
the run's depth-prior seeds (the points its anchors start from) to the true mesh (positive: inside the room, towards
the cameras). Needs a scene made by atlasgs-make-scene (gt/depth/, gt/semantics/, gt/mesh.ply, gt/face_labels.npy).

    python benchmarks/depth_bias.py --config RUN/config.yml --scene SCENE --out OUT.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from atlasgs_ns.data import contract
from atlasgs_ns.file_modes import replace_atomically
from atlasgs_ns.fusion.mesh_io import read_mesh


def _summary(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"n": 0}
    p25, p50, p75 = np.percentile(values, [25, 50, 75])
    return {"n": int(len(values)), "median_cm": 100 * float(p50), "p25_cm": 100 * float(p25), "p75_cm": 100 * float(p75),
            "mean_cm": 100 * float(values.mean())}


def rendered_depth_errors(pipeline, scene: Path, keys=("depth", "depth_median")) -> dict:
    """{key: {class: summary}} of rendered minus true z-depth (metres) over the training views, rendered as the
    exporter renders them (`render_depth_frames`, pixels with accumulation >= 0.5)."""
    from atlasgs_ns.export.render_views import render_depth_frames

    names = [Path(f).stem for f in pipeline.datamanager.train_dataparser_outputs.image_filenames]
    label_files = contract.list_map_files(scene / "gt" / "semantics")
    out = {}
    for key in keys:
        errors = {c: [] for c in range(contract.NUM_CLASSES)}
        for name, frame in zip(names, render_depth_frames(pipeline, key, min_accumulation=0.5)):
            true = np.load(scene / "gt" / "depth" / f"{name}.npy")
            labels, _ = contract.read_semantics(label_files[name], true.shape)
            h, w = frame.depth.shape
            fy, fx = true.shape[0] // h, true.shape[1] // w  # the run's downscale
            true, labels = true[fy // 2::fy, fx // 2::fx][:h, :w], labels[fy // 2::fy, fx // 2::fx][:h, :w]
            valid = (frame.depth > 0) & (true > 0)
            for c in errors:
                m = valid & (labels == c)
                errors[c].append(frame.depth[m] - true[m])
        out[key] = {contract.CLASS_NAMES[c]: _summary(np.concatenate(v)) for c, v in errors.items()}
    return out


def seed_offsets(pipeline, scene: Path) -> dict:
    """{class: summary} of the signed distance of the depth-prior seeds to the nearest true face (positive:
    towards the mean camera centre), or {} for a run without seeds."""
    import open3d as o3d

    from atlasgs_ns.data.dataparser import normalised_to_original
    from atlasgs_ns.data.scene_metadata import SCENE_METADATA_KEY

    outputs = pipeline.datamanager.train_dataparser_outputs
    meta = outputs.metadata[SCENE_METADATA_KEY]
    if meta.prior_seeds is None or len(meta.prior_seeds.xyz) == 0:
        return {}
    transform, scale = outputs.dataparser_transform.double(), float(outputs.dataparser_scale)
    seeds = normalised_to_original(meta.prior_seeds.xyz.double(), transform, scale).numpy()
    centre = normalised_to_original(meta.camera_centres.double(), transform, scale).mean(0).numpy()
    gt = read_mesh(scene / "gt" / "mesh.ply")
    labels = np.load(scene / "gt" / "face_labels.npy")
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.faces.astype(np.uint32)))
    hit = raycast.compute_closest_points(o3d.core.Tensor(seeds.astype(np.float32)))
    face, nearest = hit["primitive_ids"].numpy().astype(np.int64), hit["points"].numpy().astype(np.float64)
    normals = gt.face_normals()[face]
    normals *= np.sign(((centre - nearest) * normals).sum(1))[:, None]
    signed = ((seeds - nearest) * normals).sum(1)
    return {name: _summary(signed[labels[face] == c]) for c, name in enumerate(contract.CLASS_NAMES)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    for path in (args.scene / "gt" / "depth", args.scene / "gt" / "semantics", args.scene / "gt" / "mesh.ply"):
        if not path.exists():
            print(f"depth_bias: error: {path}: missing (a scene made by atlasgs-make-scene has it)", file=sys.stderr)
            return 2
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(args.config, test_mode="inference")
    result = {"config": str(args.config), "scene": str(args.scene),
              "rendered_minus_true_depth": rendered_depth_errors(pipeline, args.scene),
              "seed_offset_inside": seed_offsets(pipeline, args.scene)}
    for kind, table in (("rendered - true depth", result["rendered_minus_true_depth"]["depth"]),
                        ("seeds, inside the room", result["seed_offset_inside"])):
        for name, s in table.items():
            if s.get("n"):
                print(f"{kind:24s} {name:8s} n={s['n']:7d} median {s['median_cm']:+7.2f} cm "
                      f"(p25 {s['p25_cm']:+7.2f}, p75 {s['p75_cm']:+7.2f})")
    replace_atomically(args.out, json.dumps(result, indent=2).encode("utf-8"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
