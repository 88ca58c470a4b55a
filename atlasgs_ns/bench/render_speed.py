"""Rendering speed as a viewer sees it: one whole camera per call (decode + rasterize for atlasgs), synchronised."""

from __future__ import annotations

import time
from typing import Dict

import torch


@torch.no_grad()
def measure_fps(pipeline, frames: int) -> Dict[str, float]:
    """Mean frames per second of `pipeline.model.get_outputs_for_camera` over `frames` training views (cycled)
    after one warm-up frame, each frame synchronised on CUDA. Works for any nerfstudio model that renders a
    camera (atlasgs, splatfacto). Leaves the pipeline in training mode."""
    if frames < 1:
        raise ValueError(f"measure_fps: frames must be >= 1, got {frames}")
    pipeline.eval()
    dataset = pipeline.datamanager.train_dataset
    cuda = torch.cuda.is_available()
    times = []
    for index in range(frames + 1):
        view = index % len(dataset)
        camera = dataset.cameras[view : view + 1].to(pipeline.device)
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        pipeline.model.get_outputs_for_camera(camera)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    times = times[1:]  # the first frame warms up
    pipeline.train()
    width, height = int(dataset.cameras.width[0]), int(dataset.cameras.height[0])
    mean = sum(times) / len(times)
    return {"fps": round(1.0 / mean, 1), "ms_per_frame": round(1e3 * mean, 2), "frames": len(times),
            "resolution": f"{width}x{height}"}
