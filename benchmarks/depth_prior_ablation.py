"""Benchmark: what the monocular depth loss does to the mesh, on and off (CPU, `atlasgs-small`).

    python benchmarks/depth_prior_ablation.py --scene warped=scenes/small --scene exact=scenes/small_exact \
        --variants off sfm --seeds 0 1 --out benchmarks/results/depth_prior --jobs 2

Each (scene, variant, seed) trains `atlasgs-small` for --steps, exports its mesh and scores it with the same
tools as compare_methods.py. Jobs run --jobs at a time, each with one CPU thread (two torch processes with
the default thread count slow each other down many times over on a 2-core machine). An "exact" scene is a copy
of a synthetic scene whose depth_priors/ are its gt/depth/ maps (`--make-exact-copy SRC DST` writes one).
Writes OUT/results.json and OUT/table.md (mean over seeds, then every run) and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from statistics import mean

sys.path.insert(0, str(Path(__file__).parent))
from compare_methods import NO_EVAL, train_export_evaluate  # noqa: E402

# ablation name -> variant of atlasgs_ns/presets/variants.json (None: the preset's own depth term)
VARIANTS = {
    "off": "no-depth",
    "sfm": None,  # the preset's term: each prior mapped by its fixed alignment to the SfM depths
}
COLUMNS = ["test_psnr", "anchors", "Acc", "Comp", "CD", "Prec", "Recall", "F1"]


def make_exact_copy(source: Path, target: Path) -> None:
    """A copy of a synthetic scene whose depth priors are its exact ground-truth depth maps."""
    if target.exists():
        raise SystemExit(f"{target}: exists; remove it or choose another folder")
    gt = source / "gt" / "depth"
    if not gt.is_dir():
        raise SystemExit(f"{gt}: missing; --make-exact-copy needs a synthetic scene with gt/depth/")
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    shutil.rmtree(tmp / "depth_priors")
    shutil.copytree(gt, tmp / "depth_priors")
    meta = json.loads((tmp / "scene.json").read_text())
    meta["depth_prior"] = "depth"
    (tmp / "scene.json").write_text(json.dumps(meta, indent=2))
    os.replace(tmp, target)


def train_args(scene: Path, variant: str, seed: int, steps: int, runs: Path) -> list:
    return ["atlasgs-small", "--data", str(scene), "--max-num-iterations", str(steps), "--output-dir", str(runs),
            "--experiment-name", f"{variant}-s{seed}", "--pipeline.model.seed", str(seed), *NO_EVAL,
            *(["--variant", VARIANTS[variant]] if VARIANTS[variant] else [])]


def table(results: dict) -> str:
    """Mean over seeds per (scene, variant), then one row per run."""
    head = "| scene | variant | seeds | test PSNR | anchors | Acc cm | Comp cm | CD cm | Prec % | Recall % | F1 % |"
    rows = [head, "|" + "---|" * 11]
    groups: dict = {}
    for key, r in results.items():
        scene, variant, seed = key.split("/")
        if "error" not in r:
            groups.setdefault((scene, variant), []).append(r)
    for (scene, variant), runs in groups.items():
        cells = [f"{mean(float(r[c]) for r in runs):.2f}" if c != "anchors" else f"{mean(r[c] for r in runs):.0f}"
                 for c in COLUMNS]
        rows.append(f"| {scene} | {variant} | {len(runs)} | " + " | ".join(cells) + " |")
    rows += ["", head.replace("| seeds |", "| seed |"), "|" + "---|" * 11]
    for key, r in results.items():
        scene, variant, seed = key.split("/")
        if "error" in r:
            rows.append(f"| {scene} | {variant} | {seed} | {r['error']} |" + " |" * 7)
            continue
        cells = [f"{float(r[c]):.2f}" if c != "anchors" else str(r[c]) for c in COLUMNS]
        rows.append(f"| {scene} | {variant} | {seed} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--variants", nargs="+", default=["off", "sfm"], choices=sorted(VARIANTS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--voxel-size", type=float, default=0.02)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--runs", type=Path, default=Path("/tmp/depth_prior_runs"))
    ap.add_argument("--make-exact-copy", nargs=2, type=Path, metavar=("SRC", "DST"))
    args = ap.parse_args()
    if args.make_exact_copy:
        make_exact_copy(*args.make_exact_copy)
        return
    if not args.scene or args.out is None:
        ap.error("--scene NAME=PATH (one or more) and --out are required")
    scenes = dict(item.split("=", 1) for item in args.scene)
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    jobs = [(name, variant, seed) for name in scenes for variant in args.variants for seed in args.seeds
            if f"{name}/{variant}/{seed}" not in results]

    def one(job):
        name, variant, seed = job
        tag = f"{name}-{variant}-s{seed}"
        scene = Path(scenes[name])
        return job, train_export_evaluate(tag, train_args(scene, variant, seed, args.steps, args.runs / name),
                                          scene, args.out, args.voxel_size, backend="auto", env=env)

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for (name, variant, seed), result in pool.map(one, jobs):
            results[f"{name}/{variant}/{seed}"] = {k: v for k, v in result.items() if not isinstance(v, (list, dict))}
            tmp = results_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(results, indent=2))
            os.replace(tmp, results_path)
            print(f"done {name}/{variant}/{seed}: F1 {result.get('F1', float('nan'))}", flush=True)
    text = table(results)
    (args.out / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
