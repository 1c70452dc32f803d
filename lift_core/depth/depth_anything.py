"""Depth Anything V2 adapters: an exported .onnx graph through onnxruntime, and a local transformers model folder.

Both feed the image resized to the model's input (a multiple of 14 on the short side `input_size`, or the graph's fixed
size), normalised with ImageNet statistics, and resize the relative output (disparity, affine-ambiguous) back.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lift_core.depth.base import DepthError, MonoDepth, check_image

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def _checkpoint(path: str | None, what: str) -> Path:
    if not path:
        raise DepthError(f"depth.checkpoint is not set; point it at a Depth Anything V2 {what}")
    p = Path(path).expanduser()
    if not p.exists():
        raise DepthError(f"depth checkpoint {p} does not exist; download the {what} there or change depth.checkpoint")
    return p


def _input_size(H: int, W: int, short_side: int) -> tuple[int, int]:
    """(w, h) multiples of 14 with the short side near `short_side`, keeping the aspect ratio."""
    s = short_side / min(H, W)
    return max(14, round(W * s / 14) * 14), max(14, round(H * s / 14) * 14)


def preprocess(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Return [1, 3, h, w] float32 normalised input for an RGB uint8 image resized (bicubic) to size (w, h)."""
    x = cv2.resize(image, size, interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
    return ((x - MEAN) / STD).transpose(2, 0, 1)[None]


def _postprocess(out: np.ndarray, H: int, W: int, source: str) -> np.ndarray:
    out = np.asarray(out)
    if out.ndim == 4 and out.shape[1] == 1:
        out = out[:, 0]
    if out.ndim != 3 or out.shape[0] != 1:
        raise DepthError(f"{source}: output has shape {out.shape}; a depth model returns [1, h, w] or [1, 1, h, w]")
    return cv2.resize(out[0].astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)


class DepthAnythingOnnx:
    name = "depth-anything-v2-onnx"
    weight_free = False

    def __init__(self, checkpoint: str | None, input_size: int = 518):
        import onnxruntime as ort

        path = _checkpoint(checkpoint, ".onnx file")
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable graphs
            raise DepthError(f"{path}: not a loadable ONNX model ({exc.__class__.__name__}: {str(exc)[:200]})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4 or inputs[0].shape[1] not in (3, "3"):
            raise DepthError(f"{path}: input is {[(i.name, i.shape) for i in inputs]}; a depth model takes one "
                             "[1, 3, H, W] image")
        if len(outputs) < 1 or len(outputs[0].shape) not in (3, 4):
            raise DepthError(f"{path}: output is {[(o.name, o.shape) for o in outputs]}; a depth model returns [1, H, W]")
        self.input_name = inputs[0].name
        h, w = inputs[0].shape[2:]
        self.fixed = (w, h) if isinstance(h, int) and isinstance(w, int) else None
        self.input_size = input_size
        self.path = path

    def estimate(self, image: np.ndarray) -> MonoDepth:
        H, W = check_image(image).shape[:2]
        size = self.fixed or _input_size(H, W, self.input_size)
        out = self.session.run(None, {self.input_name: preprocess(image, size)})[0]
        return MonoDepth(_postprocess(out, H, W, str(self.path)), "disparity", self.name, False)


class DepthAnythingTransformers:
    name = "depth-anything-v2-transformers"
    weight_free = False

    def __init__(self, checkpoint: str | None, input_size: int = 518, device: str = "cpu"):
        try:
            from transformers import AutoModelForDepthEstimation
        except ImportError:
            raise DepthError("depth.backend transformers needs the `models` extra: pip install -e '.[models]'") from None
        path = _checkpoint(checkpoint, "transformers model folder (config.json + model.safetensors)")
        try:
            self.model = AutoModelForDepthEstimation.from_pretrained(str(path), local_files_only=True).to(device).eval()
        except (OSError, ValueError) as exc:
            raise DepthError(f"{path}: not a transformers depth model folder ({str(exc)[:200]})") from None
        self.input_size = input_size
        self.device = device

    def estimate(self, image: np.ndarray) -> MonoDepth:
        import torch

        H, W = check_image(image).shape[:2]
        x = torch.from_numpy(preprocess(image, _input_size(H, W, self.input_size))).to(self.device)
        with torch.no_grad():
            out = self.model(pixel_values=x).predicted_depth.cpu().numpy()
        return MonoDepth(_postprocess(out, H, W, self.name), "disparity", self.name, False)
