"""Plots of benchmarks/compare_methods.py results: F1 and CD per method, per-point error histograms.

    python benchmarks/plot_results.py --results DIR/results.json [DIR2/results.json ...] --out PREFIX

Writes PREFIX_scores.png (F1 % and CD cm bars per method) and PREFIX_errors.png (fraction of sampled
points per distance bin, accuracy = predicted -> GT and completeness = GT -> predicted). Methods found in
several results files are taken from the last one.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(paths) -> dict:
    results = {}
    for path in paths:
        for name, r in json.loads(Path(path).read_text()).items():
            if "error" not in r and "F1" in r:
                results[name] = r
    if not results:
        raise SystemExit(f"plot_results: no scored method in {', '.join(map(str, paths))}")
    return results


def save(fig, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)


def plot_scores(results: dict, path: Path) -> None:
    names = list(results)
    fig, (ax_f1, ax_cd) = plt.subplots(1, 2, figsize=(2.0 + 1.4 * len(names), 3.2))
    for ax, key, label in ((ax_f1, "F1", "F1 at 5 cm (%) - higher is better"), (ax_cd, "CD", "Chamfer (cm) - lower is better")):
        values = [results[n][key] for n in names]
        bars = ax.bar(names, values, color="tab:blue" if key == "F1" else "tab:orange")
        ax.bar_label(bars, fmt="%.1f" if key == "F1" else "%.2f", fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    save(fig, path)


def plot_errors(results: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True)
    for ax, key, title in ((axes[0], "accuracy_histogram", "accuracy: predicted -> GT"),
                           (axes[1], "completeness_histogram", "completeness: GT -> predicted")):
        for name, r in results.items():
            if key not in r:
                continue
            edges = r[key]["edges_cm"]
            labels = [f"{edges[i]:g}-{edges[i + 1]:g}" if edges[i + 1] is not None else f">{edges[i]:g}"
                      for i in range(len(edges) - 1)]
            ax.plot(labels, r[key]["fraction"], marker="o", label=name)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("distance (cm)", fontsize=8)
        ax.tick_params(axis="x", labelrotation=45, labelsize=7)
    axes[0].set_ylabel("fraction of points")
    axes[1].legend(fontsize=8)
    save(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, required=True, help="prefix of the PNG files")
    args = ap.parse_args()
    results = load(args.results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_scores(results, args.out.with_name(args.out.name + "_scores.png"))
    plot_errors(results, args.out.with_name(args.out.name + "_errors.png"))
    print("wrote", args.out.with_name(args.out.name + "_scores.png"), args.out.with_name(args.out.name + "_errors.png"))


if __name__ == "__main__":
    main()
