"""The monocular-depth protocol: an image in, a map out that says whether it is `depth` or `disparity`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np


class DepthError(ValueError):
    """A depth backend cannot run: missing checkpoint, a model that is not a depth model, a wrong image."""


@dataclass(frozen=True)
class MonoDepth:
    """map: [H, W] float32 at the image's size; kind: what the map holds (relative, up to the backend's ambiguity:
    affine for Depth Anything V2's disparity); backend and weight_free for reports."""

    map: np.ndarray
    kind: Literal["depth", "disparity"]
    backend: str
    weight_free: bool


class DepthEstimator(Protocol):
    name: str
    weight_free: bool

    def estimate(self, image: np.ndarray) -> MonoDepth:
        """Return the map of `image` [H, W, 3] uint8 RGB."""
        ...


def check_image(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise DepthError(f"depth estimation takes an [H, W, 3] uint8 RGB image, got {image.shape} {image.dtype}")
    return image
