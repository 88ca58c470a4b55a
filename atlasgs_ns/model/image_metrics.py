"""PSNR / SSIM / LPIPS computed exactly as nerfstudio's splatfacto does, with LPIPS built lazily.

splatfacto builds torchmetrics' LPIPS in `populate_modules`, which downloads AlexNet weights; offline
that kills training at start-up. Here LPIPS is built on first use, and if its weights cannot be
loaded it is reported as unavailable (one warning) instead of crashing.
"""

from __future__ import annotations

import warnings
from typing import Dict, Optional

import torch
from jaxtyping import Float
from torch import Tensor


class ImageMetrics:
    def __init__(self) -> None:
        from pytorch_msssim import SSIM
        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3)
        self._lpips: Optional[torch.nn.Module] = None
        self._lpips_unavailable = False

    def _get_lpips(self, device) -> Optional[torch.nn.Module]:
        if self._lpips is None and not self._lpips_unavailable:
            try:
                from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

                self._lpips = LearnedPerceptualImagePatchSimilarity(normalize=True)
            except Exception as err:  # no network, no cached weights
                self._lpips_unavailable = True
                warnings.warn(f"LPIPS is unavailable and will not be reported ({type(err).__name__}: {err})")
        return self._lpips.to(device) if self._lpips is not None else None

    @torch.no_grad()
    def __call__(self, gt: Float[Tensor, "H W 3"], pred: Float[Tensor, "H W 3"]) -> Dict[str, float]:
        gt_b = torch.moveaxis(gt, -1, 0)[None]
        pred_b = torch.moveaxis(pred, -1, 0)[None]
        self.psnr = self.psnr.to(gt.device)
        metrics = {"psnr": float(self.psnr(gt_b, pred_b).item()), "ssim": float(self.ssim(gt_b, pred_b))}
        lpips = self._get_lpips(gt.device)
        if lpips is not None:
            metrics["lpips"] = float(lpips(gt_b, pred_b))
        return metrics
