"""Benchmark on an urban scene: atlasgs-urban vs splatfacto and the structure ablation, same steps, one exporter
(`python -m atlasgs_ns.export` = `ns-export atlasgs-mesh`, scene-following voxel / depth truncation / background
exclusion) and one evaluator (`atlasgs-eval-mesh` at the urban scale: 25 cm, 2M samples, max depth).

    atlasgs-make-scene /tmp/urban_small --preset urban-small
    python benchmarks/urban_benchmark.py --scene /tmp/urban_small --mode cpu --steps 600 --out OUT
    atlasgs-make-scene /tmp/urban_full --preset urban-full
    python benchmarks/urban_benchmark.py --scene /tmp/urban_full --mode gpu --steps 7000 --out OUT --methods atlasgs-urban
    python benchmarks/urban_benchmark.py --merge RUN_A/results.json RUN_B/results.json --out OUT   # runs made at once

--mode cpu: atlasgs-urban with the variant `cpu-city-block` (atlasgs_ns/presets/variants.json: the CPU settings
and 600-step schedule of atlasgs-small, with 20 cm anchors and depth-prior seeds on 50 cm cells for a 48 m block),
exactly the variant's 600 steps, the learning rates decaying over 40k steps (--lr-decay-steps 40000). --mode gpu: the atlasgs-urban preset as shipped, its 40k-step schedule scaled to
--steps. splatfacto needs CUDA (gsplat); on the CPU its training fails and is recorded as such.
For atlasgs runs the learned ground plane and facade directions are compared with gt/planes.json
(atlasgs_ns.bench.structure_accuracy). Writes OUT/results.json and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_methods import NO_EVAL, train_export_evaluate  # noqa: E402

from atlasgs_ns.file_modes import replace_atomically  # noqa: E402

# benchmark name -> (ns-train method, variant of atlasgs_ns/presets/variants.json or None)
METHODS = {
    "atlasgs-urban": ("atlasgs-urban", None),
    "atlasgs-urban-no-2d": ("atlasgs-urban", "no-2d"),
    "atlasgs-urban-no-structure": ("atlasgs-urban", "no-structure"),
    "splatfacto": ("splatfacto", None),
}
CPU_VARIANT = "cpu-city-block"
CPU_STEPS = 600  # the length the variant's schedule is written for (a variant's step fields are not scaled)
CPU_LR = ["--lr-decay-steps", "40000"]  # the rates of the paper schedule's first steps (decaying over 600 steps
# the block stops fitting: AtlasGSTrainerConfig.lr_decay_steps)
STRUCTURE_FLAGS = {"no-2d": ["--pipeline.model.structure.use-2d", "False"],
                   "no-structure": ["--pipeline.model.structure.enabled", "False"]}


def ns_train_args(name: str, mode: str, scene: Path, steps: int, output_dir: Path, extra: list = ()) -> list:
    """ns-train arguments of benchmark method `name` in `mode` ('cpu' or 'gpu'), `extra` ns-train arguments
    appended (before splatfacto's dataparser). On the CPU the ablations are the cpu-city-block variant plus the
    ablation's flag (one variant per run)."""
    method, variant = METHODS[name]
    common = ["--data", str(scene), "--max-num-iterations", str(steps), "--output-dir", str(output_dir),
              "--experiment-name", name, *NO_EVAL]
    device = ["--machine.device-type", "cpu"] if mode == "cpu" else []
    if method == "splatfacto":
        return [method, *common, *device, *extra, "atlasgs-data"]
    if mode == "cpu":
        return [method, "--variant", CPU_VARIANT, *common, *device, *CPU_LR, *STRUCTURE_FLAGS.get(variant, []),
                *extra]
    return [method, *(["--variant", variant] if variant else []), *common, *extra]


def structure_accuracy(config: Path, scene: Path, mesh: Path, out: Path, env: dict) -> dict:
    cmd = [sys.executable, "-m", "atlasgs_ns.bench.structure_accuracy", "--load-config", str(config),
           "--scene", str(scene), "--output", str(out), *(["--mesh", str(mesh)] if mesh.is_file() else [])]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        return {"error": (done.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(out.read_text())


def table(results: dict) -> str:
    rows = ["| method | steps | train s | primitives | test PSNR | voxel cm | depth trunc m | background % | "
            "Acc cm | Comp cm | CD cm | Prec % | Recall % | F1 % | ground deg | max facade deg (surfels / mesh) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "error" in r and "Acc" not in r:
            rows.append(f"| {name} | {r['error']} |" + " |" * 14)
            continue
        export, structure = r.get("export", {}), r.get("structure", {})
        background = (export.get("background_excluded") or {}).get("percent", float("nan"))
        ground = structure.get("ground_angle_deg")
        facade = [structure.get(k) for k in ("max_facade_error_deg", "mesh_max_facade_error_deg")]
        facade_text = " / ".join("-" if v is None else f"{v:.2f}" for v in facade)
        rows.append(
            f"| {name} | {r['steps']} | {r['train_seconds']} | {r.get('anchors', r.get('gaussians', ''))} | "
            f"{r.get('test_psnr', float('nan')):.2f} | {100 * export.get('voxel_size', float('nan')):.2f} | "
            f"{export.get('depth_trunc', float('nan')):.1f} | {background:.1f} | {r['Acc']:.1f} | {r['Comp']:.1f} | "
            f"{r['CD']:.1f} | {r['Prec']:.1f} | {r['Recall']:.1f} | {r['F1']:.1f} | "
            f"{'-' if ground is None else f'{ground:.2f}'} | {facade_text} |")
    return "\n".join(rows)


def merge(paths: list, out: Path) -> None:
    """The results of several runs (one results.json each) into out/results.json and out/table.md; a run that
    left no file (cut off by the call's time limit) is named and skipped."""
    results = {}
    for path in paths:
        if not path.is_file():
            print(f"urban_benchmark: {path}: no results (the run did not finish)")
            continue
        results.update(json.loads(path.read_text()))
    out.mkdir(parents=True, exist_ok=True)
    replace_atomically(out / "results.json", json.dumps(results, indent=2).encode("utf-8"))
    write_table(results, out)


def write_table(results: dict, out: Path) -> None:
    """out/table.md of `results`, also printed."""
    text = table(results)
    replace_atomically(out / "table.md", (text + "\n").encode("utf-8"))
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path)
    ap.add_argument("--mode", choices=("cpu", "gpu"))
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--runs", type=Path, default=Path("/tmp/runs_urban"))
    ap.add_argument("--train-args", default="", help="extra ns-train arguments for every method, e.g. "
                    "'--pipeline.model.losses.depth 0'")
    ap.add_argument("--reuse-training", action="store_true",
                    help="keep an existing OUT/NAME.train.json (finished training): export and evaluate only")
    ap.add_argument("--merge", type=Path, nargs="+",
                    help="no training: the results.json files of runs made one method each (at the same time) into "
                         "OUT/results.json and OUT/table.md")
    args = ap.parse_args()
    if args.merge:
        merge(args.merge, args.out)
        return
    if args.scene is None or args.mode is None:
        ap.error("--scene and --mode are required (unless --merge)")
    if args.mode == "cpu" and args.steps != CPU_STEPS:
        raise SystemExit(f"urban_benchmark: error: --mode cpu trains the {CPU_VARIANT} variant's {CPU_STEPS}-step "
                         f"schedule; got --steps {args.steps}")
    scene_json = args.scene / "scene.json"
    if not scene_json.is_file() or json.loads(scene_json.read_text()).get("kind") != "urban":
        raise SystemExit(f"urban_benchmark: error: {scene_json}: not an urban scene (\"kind\": \"urban\" expected)")
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    env = dict(os.environ)
    backend = "open3d" if args.mode == "cpu" else "torch"
    for name in args.methods:
        train_args = ns_train_args(name, args.mode, args.scene, args.steps, args.runs / name,
                                   shlex.split(args.train_args))
        result = train_export_evaluate(name, train_args, args.scene, args.out, None, backend=backend, env=env,
                                       reuse_training=args.reuse_training)
        if "output_dir" in result and METHODS[name][0] != "splatfacto":
            result["structure"] = structure_accuracy(Path(result["output_dir"]) / "config.yml", args.scene,
                                                     args.out / f"{name}_mesh" / "mesh.ply",
                                                     args.out / f"{name}.structure.json", env)
        results[name] = {"mode": args.mode, **result}
        replace_atomically(results_path, json.dumps(results, indent=2).encode("utf-8"))
    write_table(results, args.out)


if __name__ == "__main__":
    main()
