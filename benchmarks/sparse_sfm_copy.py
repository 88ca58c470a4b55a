"""Make a copy of a synthetic scene whose SfM is sparse and has a heavy error tail, optionally with the exact depth
as its prior: the conditions under which aligning each image's prior to its own SfM points breaks down.

The copy keeps `--wall` wall points, `--ceiling` ceiling points, `--floor` floor points and as many others as make
`--total` (classes: majority of the true labels, gt/semantics, at the points' observations); `--tail-fraction` of
the kept points move by a random offset of |N(0, tail_sigma)| metres. Images, semantics, normals and gt/ are
symlinked; with --exact-prior depth_priors/ links gt/depth (the true z-depth). Needs pycolmap.

    python benchmarks/sparse_sfm_copy.py SCENE OUT [--exact-prior] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import numpy as np


def point_classes(rec, scene: Path) -> dict:
    """COLMAP point id -> majority true label (0 other, 1 wall, 2 floor, 3 ceiling) over its observations."""
    from PIL import Image
    votes: dict = {}
    for image in rec.images.values():
        labels = np.asarray(Image.open(scene / "gt" / "semantics" / (Path(image.name).stem + ".png")))
        for p2d in image.points2D:
            if not p2d.has_point3D():
                continue
            x, y = int(p2d.xy[0]), int(p2d.xy[1])
            if 0 <= y < labels.shape[0] and 0 <= x < labels.shape[1] and labels[y, x] < 4:
                votes.setdefault(int(p2d.point3D_id), np.zeros(4, int))[labels[y, x]] += 1
    return {pid: int(np.argmax(v)) for pid, v in votes.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--total", type=int, default=265)
    parser.add_argument("--wall", type=int, default=6)
    parser.add_argument("--floor", type=int, default=52)
    parser.add_argument("--ceiling", type=int, default=0)
    parser.add_argument("--tail-fraction", type=float, default=0.15)
    parser.add_argument("--tail-sigma", type=float, default=0.15)
    parser.add_argument("--exact-prior", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import pycolmap

    scene, out = args.scene.resolve(), args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name in ("images", "semantics", "normal_priors", "gt"):
        os.symlink(scene / name, out / name)
    os.symlink(scene / ("gt/depth" if args.exact_prior else "depth_priors"), out / "depth_priors")
    meta = json.loads((scene / "scene.json").read_text())
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    classes = point_classes(rec, scene)
    rng = np.random.default_rng(args.seed)
    ids = np.array(sorted(rec.points3D.keys()))
    label = np.array([classes.get(int(i), 0) for i in ids])
    keep = []
    for cls, count in ((1, args.wall), (2, args.floor), (3, args.ceiling)):
        members = ids[label == cls]
        keep += list(rng.choice(members, min(count, len(members)), replace=False))
    others = ids[label == 0]
    keep += list(rng.choice(others, max(0, min(args.total - len(keep), len(others))), replace=False))
    keep_set = {int(i) for i in keep}
    for pid in ids:
        if int(pid) not in keep_set:
            rec.delete_point3D(int(pid))
    kept = sorted(keep_set)
    tail = rng.random(len(kept)) < args.tail_fraction
    for pid, moved in zip(kept, tail):
        if moved:
            direction = rng.normal(size=3)
            offset = abs(rng.normal(0.0, args.tail_sigma)) * direction / np.linalg.norm(direction)
            rec.points3D[pid].xyz = rec.points3D[pid].xyz + offset
    sparse = out / "sparse" / "0"
    sparse.mkdir(parents=True)
    rec.write(str(sparse))
    seen = [sum(p.has_point3D() for p in image.points2D) for image in rec.images.values()]
    summary = {"source": str(scene), "points": len(kept), "per_class": {
        name: int(sum(classes.get(p, 0) == c for p in kept)) for c, name in enumerate(["other", "wall", "floor", "ceiling"])},
        "moved": int(tail.sum()), "views_under_10_points": int(sum(s < 10 for s in seen)), "views": len(seen),
        "exact_prior": args.exact_prior, "seed": args.seed}
    meta.setdefault("synthetic", {})["sparse_sfm_copy"] = summary
    (out / "scene.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
