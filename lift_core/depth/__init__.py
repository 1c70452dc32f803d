"""Monocular depth behind one protocol (`DepthEstimator`), and calibration of relative maps to coarse metric depth."""

from lift_core.depth.base import DepthError, DepthEstimator, MonoDepth, make_depth_estimator
from lift_core.depth.calibration import CalibrationError, calibrate

__all__ = ["CalibrationError", "DepthError", "DepthEstimator", "MonoDepth", "calibrate", "make_depth_estimator"]
