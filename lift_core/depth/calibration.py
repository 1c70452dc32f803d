"""Depth calibration: a relative monocular map brought to the coarse metric depth from matching (paper, stage 3).

The paper's median estimator on median-centred maps: Scale = med(d_a_hat / d_r_hat), Shift = med(d_a - Scale * d_r),
with d_a the target, d_r the relative map, x_hat = x - med(x). It is applied in the space where the relative map is
affine to the truth: Depth Anything V2 predicts disparity, so the target is the coarse depth's inverse, and the result is
inverted back to depth. The published code's variant fits the relative disparity linearly to depth; it is kept as
`space="published"` so the difference can be measured (it is only right for narrow depth ranges).
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np


class CalibrationError(ValueError):
    """The relative map cannot be calibrated (no overlap, or it runs opposite to the coarse depth)."""


def median_scale_shift(target: np.ndarray, source: np.ndarray) -> tuple[float, float]:
    """Return the paper's (Scale, Shift) with target ~ Scale * source + Shift, over 1-D samples.

    The ratio is taken over the half of the pixels farthest from the median (|s_hat| above its median): near the
    median both centred values are mostly noise and their ratio carries no scale. Scenes dominated by one surface (a
    wall filling most of the view) otherwise bias the paper's estimator badly.
    """
    t_hat = target - np.median(target)
    s_hat = source - np.median(source)
    # A map constant over most pixels (a weak prior's flat background) has median |s_hat| = 0: those pixels carry no
    # ratio at all and are left out too.
    floor = 1e-6 * float(np.abs(source).max() + 1e-12)
    keep = (np.abs(s_hat) >= np.median(np.abs(s_hat))) & (np.abs(s_hat) > floor)
    if keep.sum() < 10:
        raise CalibrationError("the monocular map is constant over the calibration pixels; nothing to fit")
    scale = float(np.median(t_hat[keep] / s_hat[keep]))
    shift = float(np.median(target - scale * source))
    return scale, shift


def calibrate(mono: np.ndarray, kind: Literal["depth", "disparity"], coarse_depth: np.ndarray,
              weight: np.ndarray | None = None, space: Literal["paper", "published"] = "paper",
              min_weight: float = 0.0) -> tuple[np.ndarray, dict]:
    """Return (calibrated z-depth [H, W] float32, 0 = invalid; fit info) for a relative map `mono` [H, W].

    coarse_depth: [h, w] metric depth (0 = invalid), resized to the map's size (nearest) when smaller.
    weight: [h, w] confidences; pixels at or below `min_weight` are not used for the fit.
    """
    H, W = mono.shape
    if coarse_depth.shape != (H, W):
        coarse_depth = cv2.resize(coarse_depth.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
        if weight is not None:
            weight = cv2.resize(weight.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
    valid = (coarse_depth > 0) & np.isfinite(mono)
    if weight is not None:
        valid &= weight > min_weight
    if valid.sum() < 10:
        raise CalibrationError(f"only {int(valid.sum())} pixels have coarse depth; cannot calibrate")
    if space == "published" or kind == "depth":
        scale, shift = median_scale_shift(coarse_depth[valid], mono[valid])
        fit_space = "depth" if kind == "depth" else "published: disparity fitted linearly to depth"
        depth = scale * mono + shift
    else:
        scale, shift = median_scale_shift(1.0 / coarse_depth[valid], mono[valid])
        fit_space = "disparity"
        disparity = scale * mono + shift
        with np.errstate(divide="ignore"):
            depth = np.where(disparity > 0, 1.0 / disparity, 0.0)
    # The published variant fits disparity to depth, so its scale is negative by construction, as in that code.
    if scale <= 0 and fit_space != "published: disparity fitted linearly to depth":
        raise CalibrationError(f"calibration scale {scale:.3g} is not positive: the monocular map runs opposite to the "
                               f"coarse depth; check that its kind ({kind!r}) is right")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return depth, {"scale": scale, "shift": shift, "space": fit_space, "pixels": int(valid.sum())}


def relative_depth(mono: np.ndarray, kind: Literal["depth", "disparity"], unit: Literal["median", "centre"] = "median",
                   median_depth: float = 1.0) -> np.ndarray:
    """Return a z-depth [H, W] float32 (0 where none) from a relative map, in a unit of its own (no metric depth to
    calibrate against yet: the warp and ViewCrafter generators need a depth before matching has run): `median`
    scales it so its median is `median_depth`; `centre` so the depth at its centre pixel (H // 2, W // 2) is 1, as
    ViewCrafter measures its trajectories. Disparity is inverted; a relative map's shift is unknown and taken as
    zero."""
    m = np.asarray(mono, dtype=np.float64)
    depth = np.where(m > 0, 1.0 / np.maximum(m, 1e-12), 0.0) if kind == "disparity" else np.where(m > 0, m, 0.0)
    valid = depth > 0
    if not valid.any():
        raise CalibrationError("the monocular map has no positive values to turn into depth")
    if unit == "centre":
        centre = depth[depth.shape[0] // 2, depth.shape[1] // 2]
        if centre <= 0:
            raise CalibrationError("the image's centre pixel has no depth (sky or an invalid value) to measure the "
                                   "plan in; set generation.depth_unit: median")
        return (depth / centre).astype(np.float32)
    return (depth * (median_depth / np.median(depth[valid]))).astype(np.float32)
