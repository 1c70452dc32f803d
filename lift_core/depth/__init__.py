"""Monocular depth behind one protocol (`DepthEstimator`): Depth Anything V2 via transformers or ONNX, the weight-free
`prior`, the `oracle` test double; and the calibration of a relative map to the coarse depth from matching."""

from lift_core.config import DepthSettings
from lift_core.depth.base import DepthError, DepthEstimator, MonoDepth
from lift_core.depth.calibration import CalibrationError, calibrate

__all__ = ["CalibrationError", "DepthError", "DepthEstimator", "MonoDepth", "calibrate", "make_depth_estimator"]


def make_depth_estimator(settings: DepthSettings) -> DepthEstimator:
    """Return the backend named by `settings.backend` (the oracle is built by tests with its true depth)."""
    if settings.backend == "prior":
        from lift_core.depth.prior import PriorDepth

        return PriorDepth()
    if settings.backend == "onnx":
        from lift_core.depth.depth_anything import DepthAnythingOnnx

        return DepthAnythingOnnx(settings.checkpoint, settings.input_size, settings.metric_max_depth)
    if settings.backend == "transformers":
        from lift_core.depth.depth_anything import DepthAnythingTransformers

        return DepthAnythingTransformers(settings.checkpoint, settings.input_size, settings.device,
                                         settings.metric_max_depth)
    raise DepthError(f"depth.backend {settings.backend!r} is built from ground truth, not from settings")
