"""How far each training image's aligned depth prior (the depth term's fixed metric target and the seeds' source)
lies from the true depth, per class, with no training: the dataparser's alignment run on a scene that has gt/depth.

For every training view (the dataparser's split): its alignment (scale, shift, reference, usable) and the aligned
prior minus the true z-depth over its pixels of each true class (gt/semantics): median and 25th / 75th percentiles
in cm. The summary pools the pixels of all usable views per class, and counts the views whose aligned prior is
off by more than 5 cm (median absolute) or that got no usable alignment. "oracle" is the same for each view's
least-squares scale and shift to its true depth over all its pixels: what an alignment can reach at best.

    python benchmarks/prior_alignment_accuracy.py SCENE [SCENE ...] --out results.json
Run it with PYTHONPATH at another checkout to measure that checkout's alignment (same script, before / after).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
from PIL import Image

CLASSES = {1: "wall", 2: "floor", 3: "ceiling", 0: "other"}


def measure(scene: Path) -> dict:
    import atlasgs_ns
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig, split_indices
    from atlasgs_ns.data.prior_seeds import depth_prior_seed_points, usable

    config = AtlasGSDataParserConfig(data=scene)
    meta = contract.read_scene_json(scene)
    model = read_colmap_model(contract.find_sparse_dir(scene))
    views = sorted(model.views, key=lambda v: v.name)
    views = [views[i] for i in split_indices(len(views), config.eval_mode, config.eval_interval)["train"]]
    stems = [Path(v.name).stem for v in views]
    priors = contract.list_map_files(scene / contract.DEPTH_DIR)
    start = time.perf_counter()
    _, _, alignments = depth_prior_seed_points(model, views, [priors[s] for s in stems], None, meta.depth_prior, 16,
                                               max_relative_error=config.depth_seed_max_error)
    seconds = time.perf_counter() - start
    per_view, pooled = [], {name: [] for name in CLASSES.values()}
    oracle_pooled, oracle_off = {name: [] for name in CLASSES.values()}, 0
    for view, stem, alignment in zip(views, stems, alignments):
        truth = np.load(scene / "gt" / "depth" / f"{stem}.npy").astype(np.float64)
        labels = np.asarray(Image.open(scene / "gt" / "semantics" / f"{stem}.png"))
        row = {"view": stem, "usable": usable(alignment, config.depth_seed_max_error),
               "reference": None if alignment is None else alignment.reference,
               "scale": None if alignment is None else round(alignment.scale, 4),
               "shift_m": None if alignment is None else round(alignment.shift, 4),
               "sfm_points": int((view.keypoint_point_ids >= 0).sum())}
        prior, valid = contract.read_depth_prior(priors[stem], truth.shape)
        ok = valid & (truth > 0)
        target = truth if meta.depth_prior == "depth" else 1.0 / np.where(ok, truth, 1.0)
        (a, b), *_ = np.linalg.lstsq(np.stack([prior[ok], np.ones(int(ok.sum()))], 1).astype(np.float64), target[ok],
                                     rcond=None)
        best = a * prior.astype(np.float64) + b
        best = best if meta.depth_prior == "depth" else 1.0 / np.where(best > 0, best, np.inf)
        oracle_error = best - truth
        row["oracle_abs_median_cm"] = round(100 * float(np.median(np.abs(oracle_error[ok]))), 2)
        oracle_off += row["oracle_abs_median_cm"] > 5.0
        for cls, name in CLASSES.items():
            sel = ok & (labels == cls)
            if sel.sum() >= 20:
                oracle_pooled[name].append(oracle_error[sel][:: max(1, int(sel.sum()) // 2000)])
        if row["usable"]:
            depth = alignment.depth(prior, meta.depth_prior).astype(np.float64)
            ok = valid & (truth > 0) & np.isfinite(depth) & (depth > 0)
            error = depth - truth
            row["abs_median_cm"] = round(100 * float(np.median(np.abs(error[ok]))), 2)
            for cls, name in CLASSES.items():
                sel = ok & (labels == cls)
                if sel.sum() >= 20:
                    row[f"{name}_median_cm"] = round(100 * float(np.median(error[sel])), 2)
                    pooled[name].append(error[sel][:: max(1, int(sel.sum()) // 2000)])
        per_view.append(row)
    summary = {"oracle": {}}
    for name, parts in oracle_pooled.items():
        if parts:
            e = 100 * np.concatenate(parts)
            summary["oracle"][name] = {"median_cm": round(float(np.median(e)), 2),
                                       "abs_median_cm": round(float(np.median(np.abs(e))), 2)}
    summary["oracle"]["views_off_over_5cm"] = int(oracle_off)
    for name, parts in pooled.items():
        if parts:
            e = 100 * np.concatenate(parts)
            summary[name] = {"median_cm": round(float(np.median(e)), 2), "p25_cm": round(float(np.percentile(e, 25)), 2),
                             "p75_cm": round(float(np.percentile(e, 75)), 2),
                             "abs_median_cm": round(float(np.median(np.abs(e))), 2)}
    usable_rows = [r for r in per_view if r["usable"]]
    summary["views"] = len(per_view)
    summary["views_unusable"] = len(per_view) - len(usable_rows)
    summary["views_off_over_5cm"] = sum(r["abs_median_cm"] > 5.0 for r in usable_rows)
    summary["worst_view_abs_median_cm"] = max((r["abs_median_cm"] for r in usable_rows), default=None)
    summary["seconds_cpu_contended"] = round(seconds, 1)
    return {"scene": str(scene), "code": str(Path(atlasgs_ns.__file__).parent.parent), "summary": summary,
            "per_view": per_view}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    results = [measure(scene) for scene in args.scenes]
    import atlasgs_ns
    root = Path(atlasgs_ns.__file__).parent.parent
    commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"commit": commit, "results": results}, indent=1))
    for r in results:
        print(r["scene"], json.dumps(r["summary"]))


if __name__ == "__main__":
    main()
