"""Benchmark: train methods on one scene, mesh each with the same exporter, score with the same evaluator.

    python benchmarks/compare_methods.py --scene SCENE --steps 7000 --methods atlasgs splatfacto --out OUT

Each method trains in its own process (atlasgs_ns.bench.train_and_measure), is exported with
`python -m atlasgs_ns.export` (= `ns-export atlasgs-mesh`) and evaluated with atlasgs_ns.eval.eval_mesh.
Writes OUT/results.json and OUT/table.md and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

# benchmark name -> (ns-train method, variant of atlasgs_ns/presets/variants.json or None): the same named
# configurations `ns-train METHOD --variant NAME` trains. The schedule follows --max-num-iterations.
METHODS = {
    "atlasgs": ("atlasgs", None),  # the paper's SfM-only anchor grid
    "atlasgs-no-2d": ("atlasgs", "no-2d"),
    "atlasgs-no-structure": ("atlasgs", "no-structure"),
    "atlasgs-no-priors": ("atlasgs", "no-priors"),
    "atlasgs-no-scale-cap": ("atlasgs", "no-scale-cap"),
    "atlasgs-no-depth": ("atlasgs", "no-depth"),  # the depth prior's A/B (normal prior kept)
    "atlasgs-offsets-from-surfels": ("atlasgs", "offsets-from-surfels"),  # the plane offsets learnt as in the paper
    "atlasgs-seeded": ("atlasgs", "seeded"),
    "atlasgs-eager": ("atlasgs", None),  # the compile switch's A/B: FLAGS below
    "splatfacto": ("splatfacto", None),
}
FLAGS = {"atlasgs-eager": ["--pipeline.model.rasterizer.compile", "False"]}  # ns-train flags of a benchmark method
NO_EVAL = ["--vis", "tensorboard", "--steps-per-eval-image", "1000000", "--steps-per-eval-all-images", "1000000",
           "--steps-per-eval-batch", "0", "--steps-per-save", "1000000"]


def ns_train_args(name: str, scene: Path, steps: int, output_dir: Path, extra: list = ()) -> list:
    """ns-train arguments of benchmark method `name`: its method and variant (atlasgs: the schedule scaled
    to `steps` by --max-num-iterations) or the atlasgs-data parser (splatfacto), no evaluation during
    training; `extra` goes before the dataparser subcommand."""
    method, variant = METHODS[name]
    method_args = [method] + (["--variant", variant] if variant else [])
    data_args = ["atlasgs-data"] if method == "splatfacto" else []
    return [*method_args, "--data", str(scene), "--max-num-iterations", str(steps), "--output-dir", str(output_dir),
            "--experiment-name", name, *NO_EVAL, *FLAGS.get(name, []), *extra, *data_args]


def export_args(config: Path, mesh_dir: Path, voxel_size: float | None, backend: str) -> list:
    """`python -m atlasgs_ns.export` arguments (boolean options take a value, as under ns-export)."""
    return ["--load-config", str(config), "--output-dir", str(mesh_dir),
            *([] if voxel_size is None else ["--voxel-size", str(voxel_size)]), "--backend", backend, "--overwrite", "True"]


def run(cmd, log: Path, env: dict | None = None) -> int:
    print("$", " ".join(cmd), flush=True)
    with log.open("w") as handle:
        return subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env).returncode


def train_export_evaluate(name: str, train_args: list, scene: Path, out: Path, voxel_size: float | None,
                          backend: str = "torch", env: dict | None = None, reuse_training: bool = False) -> dict:
    """Trains one ns-train command line (train_and_measure), exports its mesh with `python -m atlasgs_ns.export`
    (voxel_size None: the exporter's scene-following default) and scores it with atlasgs_ns.eval.eval_mesh
    (threshold and samples by the scene kind); files go to OUT/NAME.*. Returns the training figures and the
    mesh metrics, or {"error": ...} naming the stage that failed. reuse_training: an existing OUT/NAME.train.json
    (a finished training) is kept and only the export and evaluation run."""
    py = sys.executable
    started = time.time()
    train_json = out / f"{name}.train.json"
    cmd = [py, "-m", "atlasgs_ns.bench.train_and_measure", "--out", str(train_json),
           "--render-dir", str(out / f"{name}_renders"), "--", *train_args]
    if not (reuse_training and train_json.is_file()) and run(cmd, out / f"{name}.train.log", env) != 0:
        return {"error": "training failed (see log)"}
    train = json.loads(train_json.read_text())
    config = Path(train["output_dir"]) / "config.yml"
    mesh_dir = out / f"{name}_mesh"
    export_started = time.time()
    cmd = [py, "-m", "atlasgs_ns.export", *export_args(config, mesh_dir, voxel_size, backend)]
    if run(cmd, out / f"{name}.export.log", env) != 0:
        return {**train, "error": "export failed (see log)"}
    export_seconds = time.time() - export_started
    metrics_json = out / f"{name}.metrics.json"
    cmd = [py, "-m", "atlasgs_ns.eval.eval_mesh", "--pred", str(mesh_dir / "mesh.ply"), "--scene", str(scene),
           "--output", str(metrics_json), "--overwrite", "--backend", backend]
    if run(cmd, out / f"{name}.eval.log", env) != 0:
        return {**train, "error": "evaluation failed (see log)"}
    metrics = json.loads(metrics_json.read_text())
    exported = json.loads((mesh_dir / "export.json").read_text())
    export_info = {k: exported.get(k) for k in ("voxel_size", "depth_trunc", "background_excluded")}
    return {**train, "export_seconds": round(export_seconds, 1), "export": export_info, **metrics,
            "total_seconds": round(time.time() - started, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=7000)
    ap.add_argument("--methods", nargs="+", default=["atlasgs", "splatfacto"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--voxel-size", type=float, default=0.01)
    ap.add_argument("--runs", type=Path, default=Path("/tmp/runs"))
    ap.add_argument("--train-args", default="", help="extra ns-train arguments for every method, e.g. "
                    "'--machine.device-type cpu'")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in args.methods:
        train_args = ns_train_args(name, args.scene, args.steps, args.runs / name, shlex.split(args.train_args))
        results[name] = train_export_evaluate(name, train_args, args.scene, args.out, args.voxel_size)
        (args.out / "results.json").write_text(json.dumps(results, indent=2))
    rows = ["| method | steps | train s | s/1k steps | peak GPU GiB | primitives | test PSNR | train PSNR | test coverage | Acc cm | Comp cm | CD cm | Prec % | Recall % | F1 % |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "error" in r:
            rows.append(f"| {name} | {r.get('error')} |" + " |" * 13)
            continue
        prims = r.get("anchors", r.get("gaussians", ""))
        rows.append(
            f"| {name} | {r['steps']} | {r['train_seconds']} | {r['seconds_per_1k_steps']} | {r['peak_gpu_memory_gib']} | "
            f"{prims} | {r.get('test_psnr', float('nan')):.2f} | {r.get('train_psnr', float('nan')):.2f} | "
            f"{r.get('test_coverage', float('nan')):.3f} | {r['Acc']:.2f} | {r['Comp']:.2f} | {r['CD']:.2f} | "
            f"{r['Prec']:.1f} | {r['Recall']:.1f} | {r['F1']:.1f} |")
    table = "\n".join(rows)
    tmp = args.out / ".table.md.tmp"
    tmp.write_text(table + "\n")
    os.replace(tmp, args.out / "table.md")
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    print(table)


if __name__ == "__main__":
    main()
