"""Running nerfstudio's splatfacto where nothing can be downloaded.

splatfacto builds torchmetrics' LPIPS in `populate_modules`, which fetches AlexNet weights and dies
offline. `make_lpips_lazy()` swaps in a module that builds the real LPIPS on first use and, when that
fails, raises a clear error at that point instead of at start-up. Our benchmark never calls splatfacto's
LPIPS: it scores every method with `atlasgs_ns.model.image_metrics.ImageMetrics`.
"""

from __future__ import annotations

import torch


class LazyLPIPS(torch.nn.Module):
    def __init__(self, *args, **kwargs):
        super().__init__()
        self._args, self._kwargs, self._impl = args, kwargs, None

    def forward(self, *inputs):
        if self._impl is None:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity as RealLPIPS

            try:
                self._impl = RealLPIPS(*self._args, **self._kwargs).to(inputs[0].device)
            except Exception as err:
                raise RuntimeError(f"LPIPS weights are unavailable offline ({type(err).__name__}: {err})") from err
        return self._impl(*inputs)


def make_lpips_lazy() -> None:
    import torchmetrics.image.lpip as lpip_module

    lpip_module.LearnedPerceptualImagePatchSimilarity = LazyLPIPS  # type: ignore[misc]
    import sys

    for name in ("nerfstudio.models.splatfacto",):  # modules that bound the name at import time
        module = sys.modules.get(name)
        if module is not None and hasattr(module, "LearnedPerceptualImagePatchSimilarity"):
            module.LearnedPerceptualImagePatchSimilarity = LazyLPIPS
