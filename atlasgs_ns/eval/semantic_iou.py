"""Semantic IoU of rendered labels (and of the input pseudo-labels) against ground-truth labels.

`atlasgs-eval-semantics --load-config RUN/config.yml --scene SCENE` renders the run's semantic
probabilities for every view of the chosen split, takes the argmax and compares it with
SCENE/gt/semantics/<stem>.png; the same is done for the input pseudo-labels SCENE/semantics/ so the
table shows what training added (as in the paper's appendix table). Pixels labelled 255 in the ground
truth are ignored; so are pixels the render did not cover (accumulation < 0.5).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Literal, Optional

import numpy as np

from atlasgs_ns.data import contract
from atlasgs_ns.data.resize import resize_labels
from atlasgs_ns.file_modes import replace_atomically

REPORTED = {"wall": 1, "floor": 2, "ceiling": 3}


class ConfusionMatrix:
    def __init__(self, num_classes: int = contract.NUM_CLASSES):
        self.matrix = np.zeros((num_classes, num_classes), dtype=np.int64)

    def add(self, truth: np.ndarray, predicted: np.ndarray, valid: Optional[np.ndarray] = None) -> None:
        """truth, predicted: integer label maps of equal shape; 255 in truth (or valid=False) is skipped."""
        if truth.shape != predicted.shape:
            raise ValueError(f"label maps differ in shape: {truth.shape} vs {predicted.shape}")
        keep = truth != contract.IGNORE_LABEL
        if valid is not None:
            keep &= valid
        keep &= predicted < self.matrix.shape[0]
        k = self.matrix.shape[0]
        self.matrix += np.bincount(truth[keep].astype(np.int64) * k + predicted[keep].astype(np.int64),
                                   minlength=k * k).reshape(k, k)

    def iou(self) -> Dict[str, float]:
        """Per-class IoU in % (TP / (TP + FP + FN)) for wall, floor, ceiling, and their mean; NaN if absent."""
        out = {}
        for name, c in REPORTED.items():
            tp = self.matrix[c, c]
            union = self.matrix[c, :].sum() + self.matrix[:, c].sum() - tp
            out[name] = float(100.0 * tp / union) if union > 0 else float("nan")
        present = [v for v in out.values() if np.isfinite(v)]
        out["mean"] = float(np.mean(present)) if present else float("nan")
        return out


def _gt_labels(scene: Path, stem: str, hw) -> np.ndarray:
    folder = scene / "gt" / "semantics"
    path = contract.list_map_files(folder).get(stem) if folder.is_dir() else None
    if path is None:
        raise contract.SceneDataError(f"{folder}: no ground-truth labels for image '{stem}'")
    labels, _ = contract.read_semantics(path, contract.peek_map_hw(path))
    return resize_labels(labels, hw)


@dataclass
class EvalSemanticsArgs:
    load_config: Path
    """The run's config.yml (an atlasgs run: it renders semantics)."""
    scene: Path
    """Scene folder with gt/semantics/."""
    split: Literal["train", "eval"] = "eval"
    output: Optional[Path] = None
    """Write the table as JSON here (atomically; never replaces a file unless --overwrite)."""
    overwrite: bool = False


def evaluate_run(args: EvalSemanticsArgs) -> Dict[str, Dict[str, float]]:
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    if not (args.scene / "gt" / "semantics").is_dir():
        raise contract.SceneDataError(f"{args.scene / 'gt' / 'semantics'}: missing (ground-truth labels are needed)")
    _, pipeline, _, _ = eval_setup(args.load_config, test_mode="test")
    dataset = pipeline.datamanager.train_dataset if args.split == "train" else pipeline.datamanager.eval_dataset
    stems = [Path(p).stem for p in dataset.image_filenames]
    rendered, pseudo = ConfusionMatrix(), ConfusionMatrix()
    pipeline.model.eval()
    with torch.no_grad():
        for index in range(len(dataset)):
            camera = dataset.cameras[index : index + 1].to(pipeline.device)
            hw = (int(camera.height), int(camera.width))
            truth = _gt_labels(args.scene, stems[index], hw)
            out = pipeline.model.get_outputs_for_camera(camera)
            if "semantics_probs" not in out:
                raise ValueError(f"{args.load_config}: this model renders no semantics (not an atlasgs run?)")
            predicted = out["semantics_probs"].argmax(-1).cpu().numpy()
            covered = (out["accumulation"][..., 0] >= 0.5).cpu().numpy()
            rendered.add(truth, predicted, covered)
            data = dataset.get_metadata({"image_idx": index, "image": None})
            if "semantics" in data:
                pseudo.add(truth, data["semantics"].numpy().astype(np.int64))
    return {"rendered": rendered.iou(), "pseudo_labels": pseudo.iou()}


def main(argv=None) -> int:
    import tyro

    args = tyro.cli(EvalSemanticsArgs, args=argv)
    if args.output is not None and args.output.exists() and not args.overwrite:
        print(f"error: {args.output}: exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        table = evaluate_run(args)
    except (contract.SceneDataError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print("source         wall   floor  ceiling  mean   (IoU %)")
    for source, row in table.items():
        print(f"{source:<14} {row['wall']:6.2f} {row['floor']:6.2f} {row['ceiling']:7.2f} {row['mean']:6.2f}")
    if args.output is not None:
        replace_atomically(args.output, json.dumps(table, indent=2).encode("utf-8"))
    return 0


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
