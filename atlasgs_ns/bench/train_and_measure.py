"""Train any nerfstudio method in-process and measure it: wall time, time per 1k steps, peak GPU memory,
final Gaussian/anchor count, test-view PSNR/SSIM computed identically for every method and the rendering speed
of whole training views (`--fps-frames`, as a viewer renders them).

    python -m atlasgs_ns.bench.train_and_measure --out RESULT.json -- splatfacto --data SCENE ... atlasgs-data

Everything after `--` is an ordinary `ns-train` command line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import torch


def _count_primitives(model) -> Dict[str, int]:
    if hasattr(model, "num_anchors"):
        return {"anchors": int(model.num_anchors), "surfels_max": int(model.num_anchors * model.config.offsets_per_anchor)}
    if hasattr(model, "num_points"):
        return {"gaussians": int(model.num_points)}
    return {}


def _plane_status(model) -> Dict[str, Dict]:
    """{"planes": which plane indicators the run ended with, "missing" naming any the scene kind has} for atlasgs."""
    structure = getattr(model, "structure", None)
    return {"planes": structure.status()} if structure is not None and hasattr(structure, "status") else {}


@torch.no_grad()
def evaluate_views(pipeline, split: str = "test", max_views: int = 0, render_dir: Path | None = None) -> Dict[str, float]:
    """Mean PSNR/SSIM over the split's views on a black background, plus coverage (fraction of pixels with
    accumulation > 0.5): low coverage means holes, high coverage with low PSNR means wrong surfaces.
    `render_dir` receives up to three side-by-side PNGs (ground truth | render | accumulation)."""
    from atlasgs_ns.model.image_metrics import ImageMetrics

    metrics = ImageMetrics()
    metrics._lpips_unavailable = True  # LPIPS weights cannot be fetched on the benchmark machines
    pipeline.eval()
    manager = pipeline.datamanager
    dataset = manager.eval_dataset if split == "test" else manager.train_dataset
    count = len(dataset) if max_views <= 0 else min(max_views, len(dataset))
    values: Dict[str, List[float]] = {}
    for index in range(count):
        camera = dataset.cameras[index : index + 1].to(pipeline.device)
        gt = dataset.get_image_float32(index).to(pipeline.device)[..., :3]
        if hasattr(pipeline.model, "set_background"):
            pipeline.model.set_background(torch.zeros(3, device=pipeline.device))
        outputs = pipeline.model.get_outputs_for_camera(camera)
        rgb = outputs["rgb"].clamp(0, 1)
        for key, value in metrics(gt, rgb).items():
            values.setdefault(key, []).append(value)
        accumulation = outputs.get("accumulation")
        if accumulation is not None:
            values.setdefault("coverage", []).append(float((accumulation > 0.5).float().mean()))
        if render_dir is not None and index < 3:
            _save_side_by_side(render_dir / f"{split}_{index:03d}.png", gt, rgb, accumulation)
    return {f"{split}_{k}": float(sum(v) / len(v)) for k, v in values.items()}


def _save_side_by_side(path: Path, gt, rgb, accumulation) -> None:
    import numpy as np
    from PIL import Image

    panels = [gt, rgb] + ([accumulation.clamp(0, 1).expand_as(rgb)] if accumulation is not None else [])
    image = torch.cat([p.detach().float().cpu() for p in panels], dim=1).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((image * 255).round().astype(np.uint8)).save(path)


def setup_trainer(ns_train_args: List[str], save_config: bool):
    """(config, set-up Trainer) from an ordinary `ns-train` command line, as ns-train builds them for one
    process, with LPIPS made lazy (nothing here can download its weights)."""
    from atlasgs_ns.engine.splatfacto_offline import make_lpips_lazy

    make_lpips_lazy()
    import tyro
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
    from nerfstudio.scripts.train import _set_random_seed

    config = tyro.cli(AnnotatedBaseConfigUnion, args=ns_train_args)
    if config.data:
        config.pipeline.datamanager.data = config.data
    config.set_timestamp()
    if save_config:
        config.save_config()
    _set_random_seed(config.machine.seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return config, trainer


def split_ns_train_args(argv: List[str] | None, usage: str) -> Tuple[List[str], List[str]]:
    """(the script's own arguments, the ns-train command line) of `OWN ARGS -- NS-TRAIN-ARGS` (sys.argv by
    default); exits with `usage` when there is no `--`."""
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        raise SystemExit(usage)
    split = argv.index("--")
    return argv[:split], argv[split + 1 :]


def main(argv: List[str] | None = None) -> Dict:
    own, ns_train = split_ns_train_args(
        argv, "usage: python -m atlasgs_ns.bench.train_and_measure --out RESULT.json -- NS-TRAIN-ARGS")
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--train-views", type=int, default=8, help="training views scored after training (0 = none)")
    parser.add_argument("--fps-frames", type=int, default=30, help="frames timed for the render FPS (0 = none)")
    parser.add_argument("--render-dir", type=Path, default=None, help="save a few test/train renders here")
    args = parser.parse_args(own)

    config, trainer = setup_trainer(ns_train, save_config=True)
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    trainer.train()
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    steps = int(config.max_num_iterations)
    result = {
        "method": config.method_name,
        "steps": steps,
        "train_seconds": round(seconds, 2),
        "seconds_per_1k_steps": round(1000.0 * seconds / max(steps, 1), 2),
        "peak_gpu_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3) if cuda else None,
        "device": torch.cuda.get_device_name() if cuda else "cpu",
        "output_dir": str(config.get_base_dir()),
        **_count_primitives(trainer.pipeline.model),
        **_plane_status(trainer.pipeline.model),
        **evaluate_views(trainer.pipeline, "test", render_dir=args.render_dir),
    }
    if args.fps_frames > 0:
        from atlasgs_ns.bench.render_speed import measure_fps

        result.update({f"render_{k}": v for k, v in measure_fps(trainer.pipeline, args.fps_frames).items()})
    if args.train_views > 0:
        result.update(evaluate_views(trainer.pipeline, "train", args.train_views, render_dir=args.render_dir))
    from atlasgs_ns.eval.eval_mesh import write_json_atomic

    write_json_atomic(args.out, result, overwrite=True)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
