"""Per training view, the median height error (cm, along the true up vector) of the rendered ceiling pixels, grouped
by how the view's depth prior was aligned ('sfm': to its own SfM points; 'seeds': to the other views' seed cloud).
Tells whether a low rendered ceiling comes from one kind of alignment. Needs a scene made by atlasgs-make-scene.

    python benchmarks/ceiling_by_view.py --config RUN/config.yml --scene SCENE
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

CEILING = 3
MIN_PIXELS = 50  # views with fewer ceiling pixels are left out


def alignment_references(scene: Path) -> dict:
    """{image stem: 'sfm' | 'seeds' | None} of the scene's depth priors, as the dataparser aligns them."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.colmap_model import read_colmap_model
    from atlasgs_ns.data.prior_seeds import depth_prior_seed_points

    kind = json.loads((scene / "scene.json").read_text())["depth_prior"]
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    files = contract.list_map_files(scene / "depth_priors")
    _, _, alignments = depth_prior_seed_points(model, views, [files[Path(v.name).stem] for v in views], None, kind, 8)
    return {Path(v.name).stem: (a.reference if a is not None else None) for v, a in zip(views, alignments)}


def ceiling_errors(config: Path, scene: Path) -> dict:
    """{reference: [(stem, median error cm, pixels)]} over the training views with a rendered ceiling."""
    from nerfstudio.utils.eval_utils import eval_setup

    from atlasgs_ns.model.cameras import to_surfel_camera
    from atlasgs_ns.render.depth_normals import depth_to_points

    truth = json.loads((scene / "gt" / "planes.json").read_text())
    up, ceiling = np.asarray(truth["gravity"], dtype=np.float64), truth["ceiling_offset"]
    references = alignment_references(scene)
    _, pipeline, _, _ = eval_setup(config, test_mode="inference")
    model, outputs = pipeline.model.eval(), pipeline.datamanager.train_dataparser_outputs
    transform, scale = outputs.dataparser_transform.double().numpy(), float(outputs.dataparser_scale)
    cameras = pipeline.datamanager.train_dataset.cameras
    rows: dict = {}
    with torch.no_grad():
        for i in range(len(cameras)):
            out = model.get_outputs(cameras[i:i + 1])
            camera = to_surfel_camera(cameras[i:i + 1].to(model.device))
            points = depth_to_points(out["depth"], camera.K).reshape(-1, 3)
            world = (points - camera.viewmat[:3, 3]) @ camera.viewmat[:3, :3]
            probs = out["semantics_probs"].reshape(-1, 4)
            keep = ((out["accumulation"].reshape(-1) > 0.5) & (probs.argmax(-1) == CEILING)).numpy()
            if keep.sum() < MIN_PIXELS:
                continue
            original = world.double().numpy()[keep] / scale - transform[:3, 3]
            heights = (original @ transform[:3, :3]) @ up
            stem = Path(outputs.image_filenames[i]).stem
            rows.setdefault(references.get(stem), []).append((stem, 100 * float(np.median(heights) - ceiling), int(keep.sum())))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True)
    args = ap.parse_args()
    for reference, rows in ceiling_errors(args.config, args.scene).items():
        errors = np.array([e for _, e, _ in rows])
        print(f"aligned to {reference}: {len(rows)} views, median ceiling error per view (cm) "
              f"{', '.join(f'{e:+.1f}' for e in np.sort(errors))}; mean {errors.mean():+.2f}")


if __name__ == "__main__":
    main()
