"""`atlasgs-check-data SCENE`: validate a scene folder against the contract and summarise it.

Prints what was found (files per folder, image sizes, camera model, SfM points, points per class
after track voting, depth prior kind, which losses are off). Every problem is printed on its own
line (to stderr) and the exit status is 1; a valid scene exits 0.
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, TextIO

import tyro

from atlasgs_ns.data import contract
from atlasgs_ns.data.tracks import vote_point_labels


@dataclass
class CheckDataArgs:
    """Check a scene folder against the atlasgs_ns scene contract (v1)."""

    scene: tyro.conf.Positional[Path]
    """Scene folder (images/, sparse/0 or colmap/sparse/0, optional semantics/, depth_priors/, normal_priors/)."""


def _sizes_text(sizes) -> str:
    counts = Counter(sizes)
    if len(counts) == 1:
        (h, w), = counts
        return f"size {h}x{w} (HxW)"
    return "sizes " + ", ".join(f"{h}x{w} ({n})" for (h, w), n in sorted(counts.items())) + " (HxW, count)"


def _files_text(paths) -> str:
    exts = Counter(p.suffix.lower().lstrip(".") for p in paths)
    return f"{len(paths)} file(s) (" + ", ".join(f"{n} {e}" if len(exts) > 1 else e for e, n in sorted(exts.items())) + ")"


def summary_lines(report: contract.ValidationReport) -> List[str]:
    """Human-readable summary of what the scene holds (as far as it could be read)."""
    inv = report.inventory
    if inv is None:
        return [f"Scene {report.scene}"]
    lines = [f"Scene {inv.root}"]
    if inv.images:
        lines.append(f"  images/          {_files_text(list(inv.images.values()))}, {_sizes_text(inv.image_sizes.values())}")
    if inv.sparse_dir is not None:
        where = f"{inv.sparse_dir.relative_to(inv.root)} ({inv.sparse_format})"
        model = report.model
        if model is not None:
            models = Counter(c.model_name for c in model.cameras.values())
            model_text = ", ".join(f"{m}" if n == 1 else f"{m} x{n}" for m, n in sorted(models.items()))
            lines.append(
                f"  sparse model     {where}: {len(model.cameras)} camera(s) ({model_text}), "
                f"{len(model.views)} registered image(s), {len(model.point_ids)} SfM points, "
                f"{model.num_observations} observations"
            )
        else:
            lines.append(f"  sparse model     {where}: invalid (see the errors)")
    for folder in contract.OPTIONAL_MAP_DIRS:
        label = f"{folder}/".ljust(17)
        if folder in inv.maps:
            text = _files_text(list(inv.maps[folder].values()))
            if folder == contract.DEPTH_DIR:
                text += f", kind: {inv.meta.depth_prior}"
            lines.append(f"  {label}{text}")
        else:
            lines.append(f"  {label}absent -> {contract.LOSSES_OFF_WHEN_MISSING[folder]} off")
    meta = inv.meta
    source = "" if meta.path is not None and meta.path.exists() else "absent, defaults: "
    lines.append(f"  scene.json       {source}kind {meta.kind}, units {meta.units}, depth prior {meta.depth_prior}"
                 + (f", other keys: {sorted(meta.extra)}" if meta.extra else ""))
    lines.append(f"  gt/mesh.ply      {'present' if inv.gt_mesh is not None else 'absent -> mesh metrics unavailable'}")
    return lines


def track_vote_lines(report: contract.ValidationReport) -> List[str]:
    inv, model = report.inventory, report.model
    if inv is None or model is None or contract.SEMANTICS_DIR not in inv.maps:
        return ["SfM points per class: not computed (needs a readable sparse model and semantics/)"]
    if not report.ok:
        return ["SfM points per class: not computed (fix the problems first)"]
    files = inv.maps[contract.SEMANTICS_DIR]
    votes = vote_point_labels(model, lambda stem: contract.read_semantics(files[stem], inv.image_sizes[stem])[0])
    counts = votes.class_counts()
    # What training uses: the pseudo-labels of semantics/ voted over each point's track. This differs from
    # the ground-truth class that atlasgs-make-scene reports, by the labels' errors and ties (unlabelled).
    return ["SfM points per class (majority of the semantics/ labels over each point's track observations): "
            + ", ".join(f"{name} {n}" for name, n in counts.items())]


def run_check(scene: Path, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    """Validates `scene`, prints the summary to `out` and one line per problem to `err`; returns the exit code."""
    out = out or sys.stdout
    err = err or sys.stderr
    report = contract.validate_scene(Path(scene))
    for line in summary_lines(report) + track_vote_lines(report):
        print(line, file=out)
    inv = report.inventory
    if inv is not None:
        off = [f"{text} ({folder}/ absent)" for folder, text in inv.losses_off.items()]
        print("Losses off: " + ("; ".join(off) if off else "none"), file=out)
    for warning in report.warnings:
        print(f"warning: {warning}", file=out)
    if report.problems:
        for problem in report.problems:
            print(f"error: {problem}", file=err)
        print(f"{len(report.problems)} problem(s) found in {scene}", file=err)
        return 1
    print("OK: the scene follows the contract", file=out)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = tyro.cli(CheckDataArgs, args=list(argv) if argv is not None else None)
    return run_check(args.scene)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
