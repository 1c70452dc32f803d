"""Image metrics of a render against its ground truth: PSNR, SSIM, L1 and LPIPS per view (`image_scores`), the LPIPS
models by backbone, and PSNR pooled over masked pixels. The measures themselves are lift_core.splatting.losses'.
"""

from __future__ import annotations

import numpy as np
import torch

from lift_core.splatting.losses import LPIPS, psnr, ssim


def lpips_models(nets) -> dict[str, LPIPS | None]:
    """LPIPS models by net name ("alex", "vgg"); None where the weights are not installed."""
    return {net: LPIPS(net) if LPIPS.available(net) else None for net in nets}


def image_scores(pred: torch.Tensor, target: torch.Tensor, lpips: dict[str, LPIPS | None]) -> dict:
    """PSNR, SSIM, mean L1 and LPIPS per net (`lpips` for AlexNet, `lpips_<net>` otherwise; None when the net's weights
    are not installed) of one image [H, W, 3] in [0, 1] against its target."""
    with torch.no_grad():
        row = {"psnr": psnr(pred, target), "ssim": float(ssim(pred, target)), "l1": float((pred - target).abs().mean())}
        for net, model in lpips.items():
            row["lpips" if net == "alex" else f"lpips_{net}"] = None if model is None else float(model(pred, target))
    return row


def masked_psnr(preds: list[torch.Tensor], targets: list[torch.Tensor], masks: list[torch.Tensor]) -> float | None:
    """PSNR (images in [0, 1]) of the squared error pooled over the pixels of masks [H, W] in all the images (inf
    without error, as `metrics.psnr`); None when no pixel is masked."""
    total = sum(float(((p - t) ** 2).mean(-1)[m].sum()) for p, t, m in zip(preds, targets, masks, strict=True))
    count = sum(int(m.sum()) for m in masks)
    if count == 0:
        return None
    return float("inf") if total == 0 else float(10 * np.log10(count / total))
