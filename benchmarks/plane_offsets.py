"""Where the floor and ceiling heights come from, against the truth (cm, along the true up vector, positive up):
for each run, the learned plane indicators, the median of the floor / ceiling surfels (what the paper's L_3D puts
the offsets on) and the probability-weighted median of the rendered floor / ceiling pixels of the training views
(what `plane_offsets_from = render` puts them on), and that median per training view grouped by how the view's depth
prior was aligned (to its own SfM points, 'sfm', or to the other views' seeds, 'seeds'); for the scene, the
depth-prior seeds of the views of each alignment, away from the walls, and the priors' optimum: the height of a
flat floor / ceiling that minimises the depth term itself (every view's prior through its fixed alignment, on
the true floor / ceiling pixels, weighted as the term weighs them), i.e. where the depth priors alone put the
plane. Needs a scene made by atlasgs-make-scene (gt/planes.json, gt/depth, gt/semantics).

    python benchmarks/plane_offsets.py --scene SCENE [--config RUN/config.yml ...] --out OUT.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from atlasgs_ns.file_modes import replace_atomically

FLOOR, CEILING = 2, 3
WALL_MARGIN_M = 0.4  # seeds this close to a true wall (in plan) are left out: corners mix the classes
MIN_VIEW_PIXELS = 50  # a view with fewer pixels of the class gets no per-view median


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def prior_alignments(scene: Path) -> tuple:
    """(views sorted by name, their depth-prior files, their alignments as the dataparser aligns them, the prior
    kind of scene.json: "depth" or "disparity")."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.prior_seeds import depth_prior_seed_points

    kind = json.loads((scene / "scene.json").read_text())["depth_prior"]
    model = read_colmap_model(scene / "sparse" / "0")
    views = sorted(model.views, key=lambda v: v.name)
    files = contract.list_map_files(scene / "depth_priors")
    priors = [files[Path(v.name).stem] for v in views]
    _, _, alignments = depth_prior_seed_points(model, views, priors, None, kind, 8)
    return views, priors, alignments, kind


def run_heights(config: Path, truth: dict, references: dict) -> dict:
    """{floor, ceiling: {indicator, surfels, rendered, rendered_by_view}} errors in cm of one trained run (original
    frame); rendered_by_view: {alignment reference: [median error of each view]}, `references` {image stem:
    reference}."""
    from nerfstudio.utils.eval_utils import eval_setup

    from atlasgs_ns.atlanta.frames import planes_to_original
    from atlasgs_ns.model.anchor_field import decode_surfels
    from atlasgs_ns.model.cameras import to_surfel_camera
    from atlasgs_ns.render.depth_normals import depth_to_points

    _, pipeline, _, _ = eval_setup(config, test_mode="inference")
    model, outputs = pipeline.model.eval(), pipeline.datamanager.train_dataparser_outputs
    transform, scale = outputs.dataparser_transform.double().numpy(), float(outputs.dataparser_scale)
    planes = model.structure.planes
    original = planes_to_original(planes.to_estimate(), transform, scale)
    up = np.asarray(truth["gravity"], dtype=np.float64)
    true_height = {FLOOR: -float(truth["floor_offset"]), CEILING: truth.get("ceiling_offset")}
    learned = {FLOOR: None if original.floor_offset is None else -original.floor_offset,
               CEILING: original.ceiling_offset}

    def heights(points_normalised: torch.Tensor) -> np.ndarray:  # normalised frame -> metres along the true up
        p = points_normalised.double().numpy() / scale - transform[:3, 3]
        return (p @ transform[:3, :3]) @ up

    samples = {c: {"surfels": ([], []), "rendered": ([], [])} for c in (FLOOR, CEILING)}
    by_view: dict = {FLOOR: {}, CEILING: {}}
    names = outputs.image_filenames
    with torch.no_grad():
        surfels = decode_surfels(model.anchor_params, model.decoders, model.anchor_params["anchors"].mean(0))
        probs = torch.softmax(surfels.semantic_logits, -1)
        h, label = heights(surfels.means), probs.argmax(-1).numpy()
        for c in (FLOOR, CEILING):
            samples[c]["surfels"] = ([h[label == c]], [probs[:, c].numpy()[label == c]])
        cameras = pipeline.datamanager.train_dataset.cameras
        for i in range(len(cameras)):
            out = model.get_outputs(cameras[i:i + 1])
            camera = to_surfel_camera(cameras[i:i + 1].to(model.device))
            points = depth_to_points(out["depth"], camera.K).reshape(-1, 3)
            world = (points - camera.viewmat[:3, 3]) @ camera.viewmat[:3, :3]
            p = out["semantics_probs"].reshape(-1, 4)
            p = p / p.sum(-1, keepdim=True).clamp_min(1e-6)
            ok = ((out["accumulation"].reshape(-1) > 0.5) & (out["depth"].reshape(-1) > 0)).numpy()
            h, label = heights(world), p.argmax(-1).numpy()
            for c in (FLOOR, CEILING):
                keep = ok & (label == c)
                samples[c]["rendered"][0].append(h[keep])
                samples[c]["rendered"][1].append(p[:, c].numpy()[keep])
                if true_height[c] is not None and keep.sum() >= MIN_VIEW_PIXELS:
                    reference = str(references.get(Path(names[i]).stem))
                    by_view[c].setdefault(reference, []).append(100 * (float(np.median(h[keep])) - true_height[c]))
    result = {}
    for c, name in ((FLOOR, "floor"), (CEILING, "ceiling")):
        if true_height[c] is None:
            continue
        row = {"indicator": None if learned[c] is None else 100 * (learned[c] - true_height[c])}
        for source, (values, weights) in samples[c].items():
            values, weights = np.concatenate(values), np.concatenate(weights)
            row[source] = 100 * (weighted_median(values, weights) - true_height[c]) if len(values) else None
        row["rendered_by_view"] = by_view[c]
        result[name] = row
    return result


def seed_heights(scene: Path, truth: dict, aligned: tuple) -> dict:
    """{reference: {views, floor, ceiling}}: median height error (cm) of each alignment reference's seeds;
    `aligned`: prior_alignments(scene)."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.prior_seeds import view_seeds

    views, priors, alignments, kind = aligned
    up = np.asarray(truth["gravity"], dtype=np.float64)
    walls = [np.asarray(s["endpoints"], dtype=np.float64) for s in truth.get("wall_segments", [])]
    groups: dict = {}
    for view, path, alignment in zip(views, priors, alignments):
        if alignment is not None:
            points, _ = view_seeds(contract.read_depth_prior(path, (view.height, view.width)), alignment, view, None, kind, 8)
            groups.setdefault(alignment.reference, []).append(points)
    result = {}
    for reference, chunks in groups.items():
        points = np.concatenate(chunks)
        h = points @ up
        flat = points - np.outer(h, up)
        near_wall = np.zeros(len(points), dtype=bool)
        for a, b in walls:
            a, b = a - (a @ up) * up, b - (b @ up) * up
            ab = b - a
            t = np.clip((flat - a) @ ab / (ab @ ab), 0.0, 1.0)
            near_wall |= np.linalg.norm(flat - (a + t[:, None] * ab), axis=1) < WALL_MARGIN_M
        row = {"views": len(chunks)}
        for name, height in (("floor", -float(truth["floor_offset"])), ("ceiling", truth.get("ceiling_offset"))):
            if height is not None:
                keep = ~near_wall & (np.abs(h - height) < 0.3)
                row[name] = 100 * float(np.median(h[keep] - height)) if keep.any() else None
        result[reference] = row
    return result


def prior_optimum(scene: Path, truth: dict, aligned: tuple) -> dict:
    """{floor, ceiling: cm}: the least-squares height of a flat plane under the depth term (relative residual
    of each view's fixed-aligned prior, per-view mean over its valid pixels), linearised at the true plane: a
    true-plane pixel of true depth z seen from camera height h_cam wants the height h + (z_prior - z)(h - h_cam)/z,
    with weight (z / (h - h_cam))^2 / (valid pixels x mean depth^2) of the view."""
    import cv2

    from atlasgs_ns.data import contract

    views, priors, alignments, kind = aligned
    up = np.asarray(truth["gravity"], dtype=np.float64)
    sums = {}
    for view, path, alignment in zip(views, priors, alignments):
        if alignment is None:
            continue
        stem = Path(view.name).stem
        prior, valid = contract.read_depth_prior(path, (view.height, view.width))
        z = np.load(scene / "gt" / "depth" / f"{stem}.npy")
        label = cv2.imread(str(scene / "gt" / "semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        rotation, translation = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
        camera_height = float((-rotation.T @ translation) @ up)
        usable = valid & (z > 0)
        aligned_prior = alignment.scale * prior + alignment.shift
        if kind == "disparity":
            aligned_prior = 1.0 / np.where(aligned_prior > 0, aligned_prior, np.nan)
        view_weight = 1.0 / (usable.sum() * float(np.mean(z[usable])) ** 2)
        for name, cls, height in (("floor", FLOOR, -float(truth["floor_offset"])), ("ceiling", CEILING, truth.get("ceiling_offset"))):
            pixels = usable & (label == cls) & np.isfinite(aligned_prior)
            if height is None or not pixels.any():
                continue
            lever = height - camera_height
            wanted = (aligned_prior[pixels] - z[pixels]) * lever / z[pixels]
            weight = view_weight * (z[pixels] / lever) ** 2
            total = sums.setdefault(name, [0.0, 0.0])
            total[0] += float((weight * wanted).sum())
            total[1] += float(weight.sum())
    return {name: 100 * num / den for name, (num, den) in sums.items() if den > 0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--config", type=Path, action="append", default=[])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    truth = json.loads((args.scene / "gt" / "planes.json").read_text())
    aligned = prior_alignments(args.scene)
    references = {Path(v.name).stem: (a.reference if a is not None else None) for v, a in zip(aligned[0], aligned[2])}
    report = {"scene": str(args.scene), "seeds": seed_heights(args.scene, truth, aligned),
              "prior_optimum": prior_optimum(args.scene, truth, aligned),
              "runs": {str(c): run_heights(c, truth, references) for c in args.config}}
    replace_atomically(args.out, json.dumps(report, indent=2).encode())
    print("seeds (median height error, cm):")
    for reference, row in report["seeds"].items():
        print(f"  aligned to {reference:6s} {row['views']:3d} views: " + ", ".join(
            f"{k} {v:+.2f}" for k, v in row.items() if k != "views" and v is not None))
    print("priors' optimum (height error of the plane the depth term alone fits, cm): " + ", ".join(
        f"{k} {v:+.2f}" for k, v in report["prior_optimum"].items()))
    print("runs (height error, cm): indicator / surfels' median / rendered median")
    for config, rows in report["runs"].items():
        for name, row in rows.items():
            cells = " / ".join("n/a" if row[k] is None else f"{row[k]:+.2f}" for k in ("indicator", "surfels", "rendered"))
            print(f"  {name:8s} {cells}   {config}")
            for reference, errors in row["rendered_by_view"].items():
                print(f"    per view, aligned to {reference}: {len(errors)} views, "
                      + ", ".join(f"{e:+.1f}" for e in sorted(errors)) + f"; mean {np.mean(errors):+.2f}")


if __name__ == "__main__":
    main()
