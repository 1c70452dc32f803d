"""`prior` monocular depth (weight-free, WEAK): a geometric guess, not a measurement.

It assumes a ground plane below the horizon (disparity growing linearly towards the bottom of the image) in front of a
far background, and knows nothing about the image's content. It exists so the pipeline runs without weights; reports
label it as a weak prior.
"""

from __future__ import annotations

import numpy as np

from lift_core.depth.base import MonoDepth, check_image


class PriorDepth:
    name = "prior"
    weight_free = True

    def __init__(self, horizon: float = 0.45, background: float = 0.2):
        self.horizon = horizon
        self.background = background

    def estimate(self, image: np.ndarray) -> MonoDepth:
        H, W = check_image(image).shape[:2]
        rows = (np.arange(H) + 0.5) / H
        disparity = self.background + np.clip(rows - self.horizon, 0.0, None) / (1.0 - self.horizon)
        return MonoDepth(np.repeat(disparity[:, None], W, axis=1).astype(np.float32), "disparity", self.name, True)
