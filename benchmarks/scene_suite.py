"""Benchmark: every scene of the scene suite (atlasgs_ns.synth.suite) scored four ways, held-out scenes apart.

    python benchmarks/scene_suite.py --scenes-dir /work/runs/suite_cpu --out benchmarks/results/suite \
        [--suite cpu] [--scenes a,b] [--parts baseline exact-fusion preset exact-prior] [--seeds 42 1] \
        [--exact-seeds 42] \
        [--steps 600] [--jobs 2] [--extra-scenes DIR]

Parts, per scene:
  baseline      the trivial baseline from the method's own inputs: each view's depth prior aligned to the SfM
                points it sees (atlasgs_ns.data.prior_seeds, the dataparser's alignment, views without enough
                points aligned to the others' seeds), the aligned maps fused by the project's TSDF, scored.
  exact-fusion  the true depth maps (gt/depth) fused the same way: what the views hold.
  preset        `atlasgs-small` (--method) trained per --seeds, exported (ns-export atlasgs-mesh), scored with
                atlasgs-eval-mesh and atlasgs-eval-structure (gravity, floor / ceiling heights, wall directions).
  exact-prior   the same on a copy of the scene whose depth priors are its true depth maps.
Missing suite scenes are generated first (`atlasgs-make-scene DIR --suite SUITE`). Every scene folder under
--extra-scenes (default scenes/real/ where it exists; converted real captures) joins as group "real". Entries
already in OUT/results.json are skipped (resume). Trainings run --jobs at a time, one CPU thread each.
Writes OUT/results.json, OUT/results.csv, OUT/table.md and OUT/f1_per_scene.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from statistics import mean
from typing import List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from compare_methods import NO_EVAL, train_export_evaluate  # noqa: E402
from depth_prior_ablation import make_exact_copy  # noqa: E402

PARTS = ("baseline", "exact-fusion", "preset", "exact-prior")
FUSION_PARTS = ("baseline", "exact-fusion")
GROUPS = ("tuning", "held-out", "real")


@dataclass(frozen=True)
class Member:
    """One scene of the benchmark: its name, folder and group (tuning, held-out or real)."""

    name: str
    path: Path
    group: str


def members(suite: str, scenes_dir: Path, names: Optional[str], extra_root: Optional[Path]) -> List[Member]:
    """The suite's scenes under scenes_dir (generating the missing ones) and the extra scene folders; `names`
    (comma-separated) keeps only those."""
    from atlasgs_ns.synth.make_scene import make_suite
    from atlasgs_ns.synth.suite import extra_scenes, suite_scenes

    extras = extra_scenes(extra_root)
    wanted = None if not names else {n.strip() for n in names.split(",") if n.strip()}
    known = {s.name for s in suite_scenes(suite)} | {e.name for e in extras}
    if wanted and wanted - known:
        raise SystemExit(f"unknown scene(s) {sorted(wanted - known)}; the suite has {sorted(known)}")
    chosen = [s for s in suite_scenes(suite) if wanted is None or s.name in wanted]
    missing = [s.name for s in chosen if not (scenes_dir / s.name / "scene.json").is_file()]
    if missing:
        make_suite(scenes_dir, suite, ",".join(missing))
    out = [Member(s.name, scenes_dir / s.name, "held-out" if s.held_out else "tuning") for s in chosen]
    return out + [Member(e.name, e.path, "real") for e in extras if wanted is None or e.name in wanted]


def scene_facts(scene: Path) -> dict:
    """Views, SfM points per class and how many views see fewer than 10 points (from scene.json / sparse/0)."""
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.contract import find_sparse_dir

    model = read_colmap_model(find_sparse_dir(scene))
    seen = [int((v.keypoint_point_ids >= 0).sum()) for v in model.views]
    meta = json.loads((scene / "scene.json").read_text()) if (scene / "scene.json").is_file() else {}
    synthetic = meta.get("synthetic", {})
    return {"kind": meta.get("kind", "indoor"), "views": len(model.views), "sfm_points": len(model.point_ids),
            "sfm_points_per_class": synthetic.get("sfm_points_per_class"),
            "views_under_10_points": sum(s < 10 for s in seen), "depth_prior": meta.get("depth_prior", "depth")}


def baseline_frames(scene: Path) -> tuple:
    """(DepthFrames of the priors aligned to SfM as the dataparser aligns them, alignment counts)."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.dataparser import ALIGNMENT_REFERENCE_STRIDE, AtlasGSDataParserConfig
    from atlasgs_ns.data.prior_seeds import depth_prior_seed_points, usable
    from atlasgs_ns.fusion.frames import DepthFrame

    config = AtlasGSDataParserConfig()
    model = read_colmap_model(contract.find_sparse_dir(scene))
    priors = contract.list_map_files(scene / contract.DEPTH_DIR)
    views = [v for v in model.views if Path(v.name).stem in priors]
    prior_kind = contract.read_scene_json(scene).depth_prior
    _, _, alignments = depth_prior_seed_points(
        model, views, [priors[Path(v.name).stem] for v in views], None, prior_kind, ALIGNMENT_REFERENCE_STRIDE,
        max_relative_error=config.depth_seed_max_error)
    frames, counts = [], {"sfm": 0, "seeds": 0, "unaligned": 0}
    for view, alignment in zip(views, alignments):
        if not usable(alignment, config.depth_seed_max_error):
            counts["unaligned"] += 1
            continue
        counts[alignment.reference] += 1
        prior, valid = contract.read_depth_prior(priors[Path(view.name).stem], (view.height, view.width))
        depth = np.where(valid, alignment.depth(prior, prior_kind), 0.0)
        frames.append(DepthFrame(depth=np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), K=view.K,
                                 viewmat=view.world_to_camera))
    return frames, counts


def exact_frames(scene: Path) -> list:
    """DepthFrames of the true depth maps (gt/depth/<stem>.npy) at the model's poses."""
    from atlasgs_ns.data.contract.sparse_model import read_colmap_model
    from atlasgs_ns.data.contract import find_sparse_dir
    from atlasgs_ns.fusion.frames import DepthFrame

    model = read_colmap_model(find_sparse_dir(scene))
    return [DepthFrame(depth=np.load(scene / "gt/depth" / f"{Path(v.name).stem}.npy"), K=v.K, viewmat=v.world_to_camera)
            for v in model.views if (scene / "gt/depth" / f"{Path(v.name).stem}.npy").is_file()]


def fuse_and_score(frames: list, scene: Path, out_mesh: Path, voxel_size: Optional[float]) -> dict:
    """Fuse with the exporter's settings (scene-following voxel and depth cut unless voxel_size), write the
    mesh, score it with atlasgs-eval-mesh's code path."""
    from atlasgs_ns.eval.eval_mesh import EvalMeshArgs, run_eval_mesh
    from atlasgs_ns.export.mesh_export import resolve_fusion_settings
    from atlasgs_ns.fusion.fuse import fuse_tsdf
    from atlasgs_ns.fusion.mesh_io import write_mesh

    settings = resolve_fusion_settings(frames, voxel_size, None)
    voxel, trunc = settings["voxel_size"][0], settings["depth_trunc"][0]
    started = time.time()
    mesh = fuse_tsdf(frames, voxel_size=voxel, depth_trunc=trunc, backend="auto", progress=False)
    fuse_seconds = time.time() - started
    out_mesh.parent.mkdir(parents=True, exist_ok=True)
    write_mesh(out_mesh, mesh, overwrite=True)
    metrics = run_eval_mesh(EvalMeshArgs(pred=out_mesh, scene=scene))
    return {"voxel_size": voxel, "depth_trunc": trunc, "views_fused": len(frames),
            "fuse_seconds": round(fuse_seconds, 1), "eval_seconds": round(time.time() - started - fuse_seconds, 1),
            **{k: metrics[k] for k in ("Acc", "Comp", "CD", "Prec", "Recall", "F1", "threshold_m")}}


INDOOR_VOXEL_M = 0.02
"""Default TSDF voxel of indoor scenes, for the fusions and the trained exports alike (the CPU benchmarks' 2 cm);
urban scenes take the exporter's scene-following default."""


def voxel_for(kind: str, voxel_size: Optional[float]) -> Optional[float]:
    """The TSDF voxel of a scene: --voxel-size if given, else INDOOR_VOXEL_M indoors and the exporter's default
    (None) outdoors."""
    if voxel_size is not None:
        return voxel_size
    return INDOOR_VOXEL_M if kind == "indoor" else None


def run_fusion_part(part: str, member: Member, out: Path, voxel_size: Optional[float]) -> dict:
    started = time.time()
    if part == "baseline":
        frames, counts = baseline_frames(member.path)
        if not frames:
            return {"error": "no view could be aligned to the SfM points", "aligned": counts}
        extra = {"aligned": counts}
    else:
        if not (member.path / "gt/depth").is_dir():
            return {"error": "no gt/depth"}
        frames, extra = exact_frames(member.path), {}
    result = fuse_and_score(frames, member.path, out / "meshes" / f"{member.name}.{part}.ply", voxel_size)
    return {**result, **extra, "seconds": round(time.time() - started, 1)}


METHODS = ("atlasgs-small", "atlasgs")
"""Presets the suite trains: atlasgs-small on the CPU, atlasgs (with --steps 3000 or more) on a GPU."""


def train_args(scene: Path, experiment: str, seed: int, steps: int, runs: Path, method: str = "atlasgs-small") -> list:
    return [method, "--data", str(scene), "--max-num-iterations", str(steps), "--output-dir", str(runs),
            "--experiment-name", experiment, "--pipeline.model.seed", str(seed), *NO_EVAL]


STRUCTURE_KEYS = ("gravity_error_deg", "floor_height_error_m", "ceiling_height_error_m")


def structure_figures(mesh_dir: Path, scene: Path) -> dict:
    """Gravity, floor / ceiling height and wall-direction errors of an export (atlasgs-eval-structure)."""
    from atlasgs_ns.eval.eval_structure import evaluate_structure

    try:
        m = evaluate_structure(mesh_dir, scene)
    except Exception as err:  # a scene without planes truth, or an export without structure: say so in the row
        return {"structure_error": f"{type(err).__name__}: {err}"}
    directions = m["wall_direction_error_deg"]
    return {**{k: m.get(k) for k in STRUCTURE_KEYS}, "wall_dir_max_deg": directions.get("max"),
            "wall_dir_mean_deg": directions.get("mean"), "wall_dirs_true": directions.get("true"),
            "wall_dirs_exported": directions.get("exported"), "wall_dirs_recovered": directions.get("recovered")}


def run_training_part(part: str, member: Member, seed: int, out: Path, runs: Path, steps: int,
                      voxel_size: Optional[float], env: dict, method: str = "atlasgs-small") -> dict:
    scene = member.path
    if part == "exact-prior":
        if not (scene / "gt/depth").is_dir():
            return {"error": "no gt/depth"}
        exact = runs / "exact_scenes" / member.name
        if not (exact / "scene.json").is_file():
            exact.parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(exact, ignore_errors=True)
            make_exact_copy(scene, exact)
        scene = exact
    tag = f"{member.name}-{part}-s{seed}"
    (out / "runs").mkdir(parents=True, exist_ok=True)
    started = time.time()
    result = train_export_evaluate(tag, train_args(scene, tag, seed, steps, runs / "runs", method), scene, out / "runs",
                                   voxel_size, backend="auto", env=env)
    if "error" not in result:
        result.update(structure_figures(out / "runs" / f"{tag}_mesh", scene))
    keep = ("test_psnr", "anchors", "train_seconds", "export_seconds", "Acc", "Comp", "CD", "Prec", "Recall", "F1",
            "error", "structure_error", "wall_dir_max_deg", "wall_dir_mean_deg", "wall_dirs_true", "wall_dirs_exported",
            "wall_dirs_recovered", *STRUCTURE_KEYS)
    return {**{k: result[k] for k in keep if k in result}, "seconds": round(time.time() - started, 1)}


def load_results(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {"scenes": {}, "results": {}}


def save_results(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def key(scene: str, part: str, seed: Optional[int]) -> str:
    return f"{scene}/{part}/{'-' if seed is None else seed}"


def pending_jobs(scenes: List[Member], parts: List[str], seeds: List[int], results: dict,
                 exact_seeds: Optional[List[int]] = None) -> List[tuple]:
    """(scene, part, seed or None) not yet in results without an error, in order: fusions first, then trainings
    (exact-prior at `exact_seeds`, default `seeds`)."""
    jobs = [(m, p, None) for p in parts if p in FUSION_PARTS for m in scenes]
    for m in scenes:
        for p in parts:
            if p not in FUSION_PARTS:
                jobs += [(m, p, s) for s in (exact_seeds if p == "exact-prior" and exact_seeds else seeds)]
    return [j for j in jobs if "error" in results.get(key(j[0].name, j[1], j[2]), {"error": "absent"})]


def _fmt(value, digits: int = 1, scale: float = 1.0) -> str:
    return "-" if value is None else f"{scale * float(value):.{digits}f}"


def scene_rows(data: dict) -> List[dict]:
    """One summary row per scene: baseline / exact fusion F1 and CD, preset and exact-prior F1 (mean, worst and
    best over seeds), CD and structure errors (means of the absolute errors over seeds); tuning scenes first,
    then held-out, then real, each in suite order."""
    rows = []
    ordered = sorted(data["scenes"].items(), key=lambda kv: (GROUPS.index(kv[1]["group"]), kv[1].get("order", 0), kv[0]))
    for name, facts in ordered:
        res = {k: v for k, v in data["results"].items() if k.split("/")[0] == name and "error" not in v}

        def runs(part):
            return [v for k, v in sorted(res.items()) if k.split("/")[1] == part]

        def avg(items, field, scale=1.0):
            vals = [scale * abs(r[field]) for r in items if r.get(field) is not None]
            return mean(vals) if vals else None

        row = {"scene": name, "group": facts["group"], "kind": facts["kind"], "views": facts["views"],
               "sfm_points": facts["sfm_points"], "views_under_10_points": facts["views_under_10_points"]}
        for part in FUSION_PARTS:
            r = runs(part)
            row[f"{part}_F1"] = r[0]["F1"] if r else None
            row[f"{part}_CD"] = r[0]["CD"] if r else None
        for part in ("preset", "exact-prior"):
            r = runs(part)
            f1 = [x["F1"] for x in r]
            row.update({f"{part}_seeds": len(r), f"{part}_F1": mean(f1) if f1 else None,
                        f"{part}_F1_worst": min(f1) if f1 else None, f"{part}_F1_best": max(f1) if f1 else None,
                        f"{part}_CD": avg(r, "CD"), f"{part}_gravity_deg": avg(r, "gravity_error_deg"),
                        f"{part}_floor_cm": avg(r, "floor_height_error_m", 100.0),
                        f"{part}_ceiling_cm": avg(r, "ceiling_height_error_m", 100.0),
                        f"{part}_wall_dir_max_deg": avg(r, "wall_dir_max_deg"),
                        # indoor runs whose export found no ceiling (the truth has one): said, not averaged away
                        f"{part}_no_ceiling": sum(x.get("ceiling_height_error_m") is None and "structure_error" not in x
                                                  for x in r) if facts["kind"] == "indoor" else 0})
        rows.append(row)
    return rows


def table(data: dict) -> str:
    """Markdown: one table per group (tuning, held-out, real), then the group means."""
    head = ("| scene | views | SfM pts | views <10 pts | baseline F1 | baseline CD cm | exact fusion F1 | preset F1 "
            "(worst-best) | preset CD cm | exact-prior F1 | gravity deg | floor cm | ceiling cm | wall dir max deg |")
    rule = "|" + "---|" * 14
    rows = scene_rows(data)
    text = []
    for group in GROUPS:
        members_ = [r for r in rows if r["group"] == group]
        if not members_:
            continue
        text += [f"### {group}", "", head, rule]
        for r in members_:
            spread = "" if r["preset_seeds"] < 2 else f" ({_fmt(r['preset_F1_worst'])}-{_fmt(r['preset_F1_best'])})"
            text.append(" | ".join([
                f"| {r['scene']}", str(r["views"]), str(r["sfm_points"]), str(r["views_under_10_points"]),
                _fmt(r["baseline_F1"]), _fmt(r["baseline_CD"], 2), _fmt(r["exact-fusion_F1"]),
                _fmt(r["preset_F1"]) + spread, _fmt(r["preset_CD"], 2), _fmt(r["exact-prior_F1"]),
                _fmt(r["preset_gravity_deg"], 2), _fmt(r["preset_floor_cm"]),
                _fmt(r["preset_ceiling_cm"]) + (f" (no ceiling in {r['preset_no_ceiling']} of {r['preset_seeds']})"
                                                if r["preset_no_ceiling"] else ""),
                _fmt(r["preset_wall_dir_max_deg"]) + " |"]))
        text.append("")
    text += ["### group means (scenes with the part measured)", "",
             "| group | scenes | baseline F1 | exact fusion F1 | preset F1 | exact-prior F1 |", "|---|---|---|---|---|---|"]
    for group in GROUPS:
        members_ = [r for r in rows if r["group"] == group]
        if not members_:
            continue
        cells = []
        for field in ("baseline_F1", "exact-fusion_F1", "preset_F1", "exact-prior_F1"):
            vals = [r[field] for r in members_ if r[field] is not None]
            cells.append(f"{mean(vals):.1f} ({len(vals)})" if vals else "-")
        text.append(f"| {group} | {len(members_)} | " + " | ".join(cells) + " |")
    text += ["", "F1 in % at the scene kind's threshold (indoor 5 cm), CD in cm (atlasgs-eval-mesh); preset and "
             "exact-prior: mean over seeds; structure columns: the preset's export (atlasgs-eval-structure)."]
    return "\n".join(text)


def write_csv(path: Path, data: dict) -> None:
    """One row per (scene, part, seed) result, flat columns."""
    rows = []
    for k, v in sorted(data["results"].items()):
        scene, part, seed = k.split("/")
        flat = {kk: vv for kk, vv in v.items() if not isinstance(vv, (dict, list))}
        flat.update({f"aligned_{kk}": vv for kk, vv in v.get("aligned", {}).items()})
        rows.append({"scene": scene, "group": data["scenes"].get(scene, {}).get("group"), "part": part, "seed": seed,
                     **flat})
    fields = ["scene", "group", "part", "seed"] + sorted({f for r in rows for f in r} - {"scene", "group", "part", "seed"})
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def plot(path: Path, data: dict) -> None:
    """F1 per scene: baseline, exact fusion, preset (worst-best seed as an error bar), exact prior; held-out and
    real scenes on a shaded background, their names marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = scene_rows(data)
    if not rows:
        return
    bars = [("baseline_F1", "baseline (priors aligned to SfM, fused)", "#999999"),
            ("exact-fusion_F1", "true depth fused", "#cccccc"),
            ("preset_F1", "atlasgs-small", "#1f77b4"), ("exact-prior_F1", "atlasgs-small, exact prior", "#2ca02c")]
    x = np.arange(len(rows))
    width = 0.2
    fig, ax = plt.subplots(figsize=(max(8, 0.9 * len(rows) + 2), 4.5))
    for i, r in enumerate(rows):
        if r["group"] != "tuning":
            ax.axvspan(i - 0.5, i + 0.5, color="#fff2cc" if r["group"] == "held-out" else "#e6f0ff", zorder=0)
    for j, (field, label, color) in enumerate(bars):
        vals = np.array([np.nan if r[field] is None else r[field] for r in rows], dtype=float)
        err = None
        if field == "preset_F1":
            lo = np.array([np.nan if r["preset_F1_worst"] is None else r["preset_F1"] - r["preset_F1_worst"] for r in rows])
            hi = np.array([np.nan if r["preset_F1_best"] is None else r["preset_F1_best"] - r["preset_F1"] for r in rows])
            err = None if np.isnan(lo).all() else np.nan_to_num(np.stack([lo, hi]))
        ax.bar(x + (j - 1.5) * width, vals, width, label=label, color=color, yerr=err, capsize=2, zorder=2)
    names = [r["scene"] + {"tuning": "", "held-out": "\n(held out)", "real": "\n(real)"}[r["group"]] for r in rows]
    ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("mesh F1 (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("scene suite: F1 per scene (shaded: held out / real)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(out: Path, data: dict) -> None:
    save_results(out / "results.json", data)
    write_csv(out / "results.csv", data)
    (out / "table.md").write_text(table(data) + "\n")
    plot(out / "f1_per_scene.png", data)


def main(argv: Optional[List[str]] = None) -> None:
    from atlasgs_ns.synth.suite import SUITES, default_extra_root

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", choices=SUITES, default="cpu")
    ap.add_argument("--scenes-dir", type=Path, required=True, help="where the suite's scenes are (or are generated)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenes", default=None, help="comma-separated subset of scene names")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[42, 1], help="model seeds of the preset part")
    ap.add_argument("--exact-seeds", nargs="+", type=int, default=None,
                    help="model seeds of the exact-prior part (default: --seeds)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--method", choices=METHODS, default="atlasgs-small", help="the preset trained")
    ap.add_argument("--voxel-size", type=float, default=None,
                    help=f"TSDF voxel (m) of every fusion and export; default {INDOOR_VOXEL_M} indoors, the exporter's outdoors")
    ap.add_argument("--jobs", type=int, default=2, help="trainings at once, one CPU thread each")
    ap.add_argument("--runs", type=Path, default=None, help="training runs and exact-prior copies (default OUT/work)")
    ap.add_argument("--extra-scenes", type=Path, default=None,
                    help="folder whose scene folders join the suite as group real (default scenes/real/ if present)")
    args = ap.parse_args(argv)
    extra_root = args.extra_scenes if args.extra_scenes is not None else default_extra_root()
    args.out.mkdir(parents=True, exist_ok=True)
    runs = args.runs or args.out / "work"
    scenes = members(args.suite, args.scenes_dir, args.scenes, extra_root)
    data = load_results(args.out / "results.json")
    for order, m in enumerate(scenes):
        data["scenes"][m.name] = {**scene_facts(m.path), "group": m.group, "path": str(m.path), "order": order}
    jobs = pending_jobs(scenes, args.parts, args.seeds, data["results"], args.exact_seeds)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ATLASGS_CPU_THREADS": "1"}
    def voxel(m: Member) -> Optional[float]:
        return voxel_for(data["scenes"][m.name]["kind"], args.voxel_size)

    for m, part, _ in [j for j in jobs if j[1] in FUSION_PARTS]:
        result = run_fusion_part(part, m, args.out, voxel(m))
        data["results"][key(m.name, part, None)] = result
        print(f"{m.name}/{part}: F1 {result.get('F1', result.get('error'))} ({result.get('seconds')} s)", flush=True)
        write_outputs(args.out, data)
    training = [j for j in jobs if j[1] not in FUSION_PARTS]

    def one(job):
        m, part, seed = job
        try:
            return job, run_training_part(part, m, seed, args.out, runs, args.steps, voxel(m), env, args.method)
        except Exception as err:  # one broken entry is recorded and retried on resume, the others go on
            return job, {"error": f"{type(err).__name__}: {err}"}

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for (m, part, seed), result in pool.map(one, training):
            data["results"][key(m.name, part, seed)] = result
            print(f"{m.name}/{part}/{seed}: F1 {result.get('F1', result.get('error'))} ({result.get('seconds')} s)",
                  flush=True)
            write_outputs(args.out, data)
    write_outputs(args.out, data)
    print(table(data))


if __name__ == "__main__":
    main()
