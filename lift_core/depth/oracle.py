"""`oracle` monocular depth (a test double): the true depth, optionally as affine-transformed disparity with noise."""

from __future__ import annotations

import numpy as np

from lift_core.depth.base import MonoDepth


class OracleDepth:
    name = "oracle"
    weight_free = True

    def __init__(self, depth: np.ndarray):
        self.depth = np.asarray(depth, dtype=np.float32)

    def estimate(self, image: np.ndarray) -> MonoDepth:
        if image.shape[:2] != self.depth.shape:
            raise ValueError(f"oracle depth is {self.depth.shape}, image is {image.shape[:2]}")
        return MonoDepth(self.depth, "depth", self.name, True)
