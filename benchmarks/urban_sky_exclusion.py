"""Which rule keeps the sky out of the TSDF? Renders a trained run's training views and scores pixel rules
against the ground truth's sky (gt/depth == 0, nearest pixel at the training resolution).

    python benchmarks/urban_sky_exclusion.py --load-config RUN/config.yml --scene SCENE --out OUT.json

For each rule: the share of the true sky pixels it removes (want 100 %) and of the true surface pixels it
removes (want 0 %). Rules: accumulation below a threshold (the exporter's --min-accumulation), outside the scene
box of the SfM and aligned depth-prior points (the exporter's --exclude-background; "SfM box" in the rule names), rendered depth beyond the farthest SfM point seen by that
camera, and farther than r from every SfM and aligned depth-prior point (the exporter's --exclude-sky, at its
default radius and at 0.5 / 1 m).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


@torch.no_grad()
def render_training_views(pipeline):
    """Per training view: (depth m [H, W], accumulation [H, W], K [3, 3], viewmat [4, 4], image stem)."""
    from atlasgs_ns.data.scene_metadata import scene_metadata
    from atlasgs_ns.export.render_views import intrinsics, original_viewmat

    model, manager = pipeline.model, pipeline.datamanager
    meta = manager.train_dataparser_outputs
    transform, scale = meta.dataparser_transform, float(meta.dataparser_scale)
    cameras = manager.train_dataset.cameras
    stems = scene_metadata(meta.metadata).image_stems
    model.eval()
    model.set_background(torch.zeros(3, device=model.device))
    for index in range(len(cameras)):
        camera = cameras[index : index + 1]
        out = model.get_outputs_for_camera(camera.to(model.device))
        key = "depth_median" if "depth_median" in out else "depth"
        yield (out[key][..., 0].cpu().numpy() / scale, out["accumulation"][..., 0].cpu().numpy(), intrinsics(camera),
               original_viewmat(camera.camera_to_worlds.reshape(3, 4), transform, scale), stems[index])


def gt_sky(scene: Path, stem: str, shape: tuple) -> np.ndarray:
    depth = np.load(scene / "gt" / "depth" / f"{stem}.npy")
    rows = (np.arange(shape[0]) + 0.5) * depth.shape[0] / shape[0]
    cols = (np.arange(shape[1]) + 0.5) * depth.shape[1] / shape[1]
    return depth[rows.astype(int)[:, None], cols.astype(int)[None, :]] <= 0


def main() -> None:
    from nerfstudio.utils.eval_utils import eval_setup

    from scipy.spatial import cKDTree

    from atlasgs_ns.export.render_views import prior_points_original, sfm_points_original
    from atlasgs_ns.export.scene_defaults import input_scene_box, support_radius
    from atlasgs_ns.fusion.frames import DepthFrame

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--load-config", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    _, pipeline, _, _ = eval_setup(args.load_config, test_mode="inference")
    points = sfm_points_original(pipeline)
    views = list(render_training_views(pipeline))
    priors = prior_points_original(pipeline)
    box = input_scene_box(points, priors, np.stack([DepthFrame(d, K, V).camera_center() for d, _, K, V, _ in views]))
    support = points if priors is None else np.concatenate([points, priors[box.contains(priors)]])
    tree = cKDTree(support)
    radii = {"0.5 m": 0.5, "1 m": 1.0, f"the default {support_radius(box):.2f} m": support_radius(box)}
    rules = {f"accumulation < {t}": [] for t in (0.5, 0.9, 0.99)}
    rules.update({"outside SfM box": [], "beyond farthest SfM point": [], "accumulation < 0.5 or outside SfM box": []})
    rules.update({f"farther than {name} from SfM + prior points": [] for name in radii})
    sky_all, depth_sky, depth_surface = [], [], []
    for depth, acc, K, viewmat, stem in views:
        sky = gt_sky(args.scene, stem, depth.shape)
        frame = DepthFrame(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), K, viewmat)
        rows, cols = np.nonzero(frame.depth > 0)
        outside = np.ones(depth.shape, bool)
        outside[rows, cols] = ~box.contains(frame.backproject(np.inf))
        cam_points = points @ viewmat[:3, :3].T + viewmat[:3, 3]
        farthest = np.percentile(cam_points[cam_points[:, 2] > 0, 2], 99.5)
        for t in (0.5, 0.9, 0.99):
            rules[f"accumulation < {t}"].append(acc < t)
        rules["outside SfM box"].append(outside)
        rules["beyond farthest SfM point"].append(frame.depth > farthest)
        rules["accumulation < 0.5 or outside SfM box"].append((acc < 0.5) | outside)
        distance = np.full(depth.shape, np.inf)
        distance[rows, cols] = tree.query(frame.backproject(np.inf))[0]
        for name, radius in radii.items():
            rules[f"farther than {name} from SfM + prior points"].append(distance > radius)
        sky_all.append(sky)
        depth_sky.append(frame.depth[sky])
        depth_surface.append(frame.depth[~sky])
    sky = np.concatenate([s.ravel() for s in sky_all])
    result = {"sky_share_percent": 100.0 * sky.mean(), "support_points": int(len(support)), "rules": {}}
    for name, masks in rules.items():
        removed = np.concatenate([m.ravel() for m in masks])
        result["rules"][name] = {"sky_removed_percent": round(100.0 * removed[sky].mean(), 2),
                                 "surface_removed_percent": round(100.0 * removed[~sky].mean(), 2)}
    for label, values in (("sky", depth_sky), ("surface", depth_surface)):
        v = np.concatenate(values)
        v = v[v > 0]
        result[f"rendered_depth_m_{label}_p5_p50_p95"] = np.percentile(v, [5, 50, 95]).round(2).tolist() if len(v) else None
    text = json.dumps(result, indent=2)
    print(text)
    args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
