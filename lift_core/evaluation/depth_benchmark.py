"""Calibration benchmark: a synthetic true depth, a coarse noisy metric depth and a disparity-type relative map
(true disparity under a random affine map, times 1 + 1 % Gaussian noise), calibrated by the paper's estimator and by the published
code's variant; AbsRel = mean |d - d_true| / d_true."""

from __future__ import annotations

import cv2
import numpy as np

from lift_core.config import RenderSettings, SceneSettings
from lift_core.depth.calibration import calibrate


def synthetic_depth(seed: int, near: float, far: float, size: int = 256) -> np.ndarray:
    """Return a [size, size] z-depth of synthetic scene `seed`, mapped affinely onto [near, far]."""
    from lift_core.synthetic import default_intrinsics, make_scene, render

    settings = RenderSettings(width=size, height=size, supersample=1)
    d = render(make_scene(SceneSettings(seed=seed)), np.eye(4), default_intrinsics(settings), settings).depth
    return (near + (far - near) * (d - d.min()) / (d.max() - d.min())).astype(np.float32)


def absrel(pred: np.ndarray, truth: np.ndarray) -> float:
    ok = (pred > 0) & (truth > 0)
    return float(np.mean(np.abs(pred[ok] - truth[ok]) / truth[ok]))


def calibration_benchmark(seed: int, near: float, far: float, coarse_noise: float = 0.02,
                          mono_noise: float = 0.01, coarse_size: int = 64) -> dict:
    """Return AbsRel of both calibrations (and of the coarse depth itself) on one synthetic depth range."""
    rng = np.random.default_rng(seed)
    truth = synthetic_depth(seed, near, far)
    H, W = truth.shape
    coarse = cv2.resize(truth, (coarse_size, coarse_size), interpolation=cv2.INTER_NEAREST)
    coarse = coarse * (1.0 + coarse_noise * rng.normal(size=coarse.shape)).astype(np.float32)
    disparity = 1.0 / truth
    a, b = rng.uniform(0.5, 2.0), rng.uniform(-0.2, 0.5) / far
    mono = a * disparity + b
    # Relative (multiplicative) noise: a monocular model's error grows with the value it predicts.
    mono = (mono * (1.0 + mono_noise * rng.normal(size=mono.shape))).astype(np.float32)
    paper, info_paper = calibrate(mono, "disparity", coarse, space="paper")
    published, info_published = calibrate(mono, "disparity", coarse, space="published")
    coarse_up = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_NEAREST)
    return {
        "absrel_paper_space": absrel(paper, truth),
        "absrel_published_variant": absrel(published, truth),
        "absrel_coarse": absrel(coarse_up, truth),
        "depth_range": [near, far],
        "scale_paper": info_paper["scale"],
        "shift_paper": info_paper["shift"],
    }
