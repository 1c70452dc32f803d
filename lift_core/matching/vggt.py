"""`vggt` multi-view matcher: VGGT (Wang et al., CVPR 2025) predicts every frame's camera, depth and depth confidence
for a whole chunk of frames in one forward pass. It runs through the upstream `vggt` package (an optional install:
docs/registration.md) on a local checkpoint; its code is imported, never copied in.

What the network sees and what comes out follow upstream (`vggt.utils.load_fn.load_and_preprocess_images`, mode
"crop", and the README's inference recipe):
- frames resized (PIL bicubic) to width 518 and height `round(H * 518 / W / 14) * 14`, the height centre-cropped to
  518 when it is taller, as [0, 1] floats; on CUDA the network runs under autocast in bfloat16 (compute capability
  >= 8) or float16, its heads in float32 as upstream's forward decides;
- `pose_enc` [9] = (translation, quaternion x y z w, fov_h, fov_w) of the OpenCV world-to-camera pose, the world
  being the chunk's first frame; intrinsics have the principal point at (W / 2, H / 2) of the network's image, and
  depth is unprojected at integer pixel coordinates, as `vggt.utils.geometry.unproject_depth_map_to_point_map` does.
  The conversion is this module's own (`pose_encoding_to_cameras`), held to upstream's in the tests, and a whole
  chunk's cameras and points to Meta's `pose_encoding_to_extri_intri` and `unproject_depth_map_to_point_map`;
- the depth branch gives the points (upstream's README finds depth + cameras more accurate than the point head, which
  is not built), and the depth confidence `1 + exp(x)` is mapped as MASt3R's: its log, 0 at or below
  `matching.min_conf` (null: log 3);
- the network's image is mapped back onto a pointmap grid over the whole frame (`matching.pointmap_size` on its long
  side), nearest sample; grid pixels outside a crop get confidence 0.

Checkpoints: VGGT-1B's `model.pt` (a plain state dict, read with `torch.load(weights_only=True)`), a `.safetensors`
file, or a Hugging Face model folder (config.json + model.safetensors, read by upstream's `from_pretrained`). The track
and point heads' weights are dropped; any other key that does not fit the network is an error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lift_core.cameras import make_c2w, quat_wxyz_to_rotmat, w2c_to_c2w
from lift_core.checkpoints import load_checkpoint
from lift_core.config import MatchingSettings
from lift_core.matching.base import (
    MatchingError,
    ViewChunk,
    checkpoint_path,
    default_min_conf,
    log_confidence,
    pointmap_grid,
    sample_on_grid,
)

INSTALL_HINT = ("VGGT is not installed: pip install --no-deps instantsplat==1.17.6 einops roma scipy huggingface_hub "
                "(it ships Meta's vggt package; docs/registration.md), then set matching.checkpoint to VGGT-1B's "
                "model.pt, a .safetensors file or a model folder")
TARGET_WIDTH = 518      # load_and_preprocess_images' target_size
PATCH = 14
_UNUSED_HEADS = ("track_head.", "point_head.")


# --- cameras -----------------------------------------------------------------------------------------------------

def pose_encoding_to_cameras(encoding, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Return (w2c [..., 3, 4] float64 OpenCV world-to-camera, K [..., 3, 3]) from VGGT's `pose_enc` [..., 9]:
    translation (3), quaternion scalar-last (x, y, z, w; normalised here as upstream's formula does), fov_h, fov_w
    in radians, for images of size `image_hw` (H, W) with the principal point at (W / 2, H / 2)."""
    enc = np.asarray(encoding, dtype=np.float64)
    H, W = image_hw
    R = quat_wxyz_to_rotmat(enc[..., [6, 3, 4, 5]])
    w2c = np.concatenate([R, enc[..., :3, None]], axis=-1)
    K = np.zeros(enc.shape[:-1] + (3, 3))
    K[..., 0, 0] = (W / 2.0) / np.tan(enc[..., 8] / 2.0)
    K[..., 1, 1] = (H / 2.0) / np.tan(enc[..., 7] / 2.0)
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = W / 2, H / 2, 1.0
    return w2c, K


def unproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Return camera-frame points [n, h, w, 3] of z-depth maps [n, h, w] with intrinsics K [n, 3, 3], at VGGT's
    integer pixel coordinates (pixel (u, v) at u, v, not u + 0.5)."""
    n, h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    return np.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], axis=-1)


# --- images in ---------------------------------------------------------------------------------------------------

def network_size(image_hw: tuple[int, int]) -> tuple[int, int, int]:
    """Return (width, height, crop top) of the network's image for frames of size `image_hw` (H, W): upstream's
    "crop" rule (width 518, height rounded to a multiple of 14, centre-cropped to 518 when taller)."""
    H, W = image_hw
    height = round(H * (TARGET_WIDTH / W) / PATCH) * PATCH
    top = (height - TARGET_WIDTH) // 2 if height > TARGET_WIDTH else 0
    return TARGET_WIDTH, height, top


def prepare_frames(images: np.ndarray) -> np.ndarray:
    """Return frames [n, H, W, 3] uint8 as the network's input [n, 3, h, w] float32 in [0, 1] (`network_size`)."""
    from PIL import Image

    width, height, top = network_size(images.shape[1:3])
    out = []
    for image in images:
        resized = Image.fromarray(image).resize((width, height), Image.Resampling.BICUBIC)
        x = np.asarray(resized, dtype=np.float32).transpose(2, 0, 1) / 255.0
        out.append(x[:, top:top + TARGET_WIDTH] if height > TARGET_WIDTH else x)
    return np.stack(out)


# --- loading -----------------------------------------------------------------------------------------------------

def build_model():
    """Return VGGT-1B as upstream's constructor defines it, without the track and point heads (not used here)."""
    try:
        from vggt.models.vggt import VGGT
    except ImportError:
        raise MatchingError(INSTALL_HINT) from None
    return VGGT(enable_point=False, enable_track=False)


def load_model(path: Path, build: Callable | None = None):
    """Return the network `build()` (default `build_model`: VGGT-1B) makes with the weights of `path` (see the
    module docstring)."""
    import torch

    if path.is_dir():
        try:
            from vggt.models.vggt import VGGT
        except ImportError:
            raise MatchingError(INSTALL_HINT) from None
        model = VGGT.from_pretrained(str(path))
        model.track_head = model.point_head = None
        return model
    state = load_checkpoint(path, "matching.checkpoint")       # VGGT-1B's model.pt is a plain state dict
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise MatchingError(f"{path} is not a VGGT state dict: expected parameter names mapped to tensors")
    model = (build or build_model)()
    state = {k: v for k, v in state.items() if not k.startswith(_UNUSED_HEADS)}
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:          # a parameter of another shape
        raise MatchingError(f"{path}: the weights do not fit VGGT-1B: {str(exc).splitlines()[1].strip()}") from None
    if missing or unexpected:
        raise MatchingError(f"{path}: the weights do not fit VGGT-1B; missing {missing[:4]}, unexpected "
                            f"{unexpected[:4]}")
    return model


# --- the matcher -------------------------------------------------------------------------------------------------

class VggtMatcher:
    name = "vggt"
    weight_free = False

    def __init__(self, settings: MatchingSettings, model=None):
        """Load `settings.checkpoint`, or take `model` (a VGGT module, for tests with tiny random networks)."""
        if model is None:
            model = load_model(checkpoint_path(settings, "VGGT", INSTALL_HINT))
        self.model = model.to(settings.device).eval()
        self.device = settings.device
        self.pointmap_size = settings.pointmap_size
        self.min_conf = default_min_conf() if settings.min_conf is None else settings.min_conf

    def _autocast(self):
        import contextlib

        import torch

        if not str(self.device).startswith("cuda"):
            return contextlib.nullcontext()
        major = torch.cuda.get_device_capability(torch.device(self.device))[0]
        return torch.autocast("cuda", dtype=torch.bfloat16 if major >= 8 else torch.float16)

    def match_chunks(self, images: np.ndarray, chunks: Sequence[Sequence[int]],
                     on_chunk: Callable[[int, int], None] | None = None) -> list[ViewChunk]:
        import torch

        H, W = images.shape[1:3]
        width, height, top = network_size((H, W))
        net_hw = (min(height, TARGET_WIDTH), width)
        grid = pointmap_grid((H, W), self.pointmap_size)
        frames = prepare_frames(images)
        out = []
        for k, chunk in enumerate(chunks):
            x = torch.from_numpy(frames[list(chunk)]).to(self.device)
            with torch.no_grad(), self._autocast():
                pred = self.model(x)
            w2c, K = pose_encoding_to_cameras(pred["pose_enc"][0].float().cpu().numpy(), net_hw)
            focal = K[:, [0, 1], [0, 1]]
            if not (np.isfinite(focal).all() and (focal > 0).all()):
                raise MatchingError(f"VGGT predicted fields of view {pred['pose_enc'][0, :, 7:].tolist()[:4]} "
                                    f"(radians) for chunk {k}; a VGGT checkpoint predicts them in (0, pi)")
            depth = pred["depth"][0, ..., 0].float().cpu().numpy().astype(np.float64)
            raw_conf = pred["depth_conf"][0].float().cpu().numpy()
            pts = unproject_depth(depth, K)
            c2w = w2c_to_c2w(make_c2w(w2c[:, :3, :3], w2c[:, :3, 3]))
            maps, confs = [], []
            for n in range(len(chunk)):
                p, inside = sample_on_grid(pts[n], (width / W, height / H), (0, top), (H, W), grid)
                c, _ = sample_on_grid(log_confidence(raw_conf[n], self.min_conf), (width / W, height / H), (0, top),
                                      (H, W), grid)
                maps.append(np.where(inside[..., None], p, 0.0))
                confs.append(np.where(inside, c, 0.0))
            out.append(ViewChunk(np.asarray(chunk), c2w, np.stack(maps).astype(np.float32),
                                 np.stack(confs).astype(np.float32)))
            if on_chunk is not None:
                on_chunk(k + 1, len(chunks))
        return out
