"""`oracle` generator (a test double): renders a synthetic scene's true views, with optional LVDM-like distortions.

The distortions imitate what a video diffusion model does to a frame far from its conditioning image: a smooth
geometric displacement, a colour drift and a loss of sharpness, each growing linearly with the frame's stamp distance
from the input view and exactly zero at stamp (0, 0).
"""

from __future__ import annotations

import cv2
import numpy as np

from lift_core.cameras import pixel_rays, project_points
from lift_core.config import DistortionSettings, RenderSettings
from lift_core.generation.base import ClipRequest
from lift_core.synthetic import Render, Scene, render


def frame_rng(settings: DistortionSettings, seed: int) -> np.random.Generator:
    """The random stream of one frame's corruptions (its per-frame displacement, colour drift)."""
    return np.random.default_rng([settings.seed, seed])


def input_view_pixels(depth: np.ndarray, c2w: np.ndarray, K: np.ndarray, input_c2w: np.ndarray) -> np.ndarray:
    """Where the surface each pixel of a frame shows lies in the input view: [H, W, 2] float32 pixel coordinates (pixel
    centres at integers, as cv2.remap reads them). depth: the frame's z-depth [H, W] (0 = no surface: the pixel keeps
    its own coordinates); c2w, input_c2w: the frame's and the input view's cameras; K: both cameras' intrinsics."""
    H, W = depth.shape
    cam = pixel_rays(K, W, H) * depth[..., None]
    world = cam @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]
    uv, z = project_points(world.reshape(-1, 3), input_c2w, K)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    own = np.stack([xs, ys], -1)
    ok = ((depth > 0).reshape(-1) & (z > 1e-6))[:, None]
    return np.where(ok, uv - 0.5, own.reshape(-1, 2)).reshape(H, W, 2).astype(np.float32)


def displacement(stamp: np.ndarray, settings: DistortionSettings, width: int, height: int,
                 rng: np.random.Generator, anchor: np.ndarray | None = None) -> np.ndarray:
    """The geometric part of `distort`: the field d [H, W, 2] in pixels such that the corrupted frame at pixel x shows
    the clean frame at x + d(x) (zero when displacement_px is 0). `rng` is the frame's stream (`frame_rng`); the
    per-frame field draws from it. `anchor` (coherence "scene" only): `input_view_pixels` of the frame."""
    r = float(np.linalg.norm(stamp))
    if settings.coherence == "scene" and anchor is None:
        raise ValueError("displacement: coherence 'scene' attaches the distortion to the surface, so it needs the "
                         "frame's anchor (input_view_pixels of its depth and camera)")
    if settings.displacement_px == 0 or r == 0.0:
        return np.zeros((height, width, 2), np.float32)
    n = settings.displacement_cells + 1

    def peak(f):
        return max(float(np.linalg.norm(f, axis=-1).max()), 1e-6)

    if settings.coherence in ("stamp", "scene"):
        # One smooth field per stamp axis, shared by all frames, scaled so that A alone peaks at displacement_px;
        # "stamp" reads it at the frame's pixel, "scene" at the input-view pixel of the surface the frame shows there.
        axes = np.random.default_rng([settings.seed]).normal(size=(2, n, n, 2)).astype(np.float32)
        a, b = (cv2.resize(axis, (width, height), interpolation=cv2.INTER_CUBIC) for axis in axes)
        scale = settings.displacement_px / peak(a)
        if settings.coherence == "scene":
            a, b = (cv2.remap(f, anchor[..., 0], anchor[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                    for f in (a, b))
        return ((stamp[0] * a + stamp[1] * b) * scale).astype(np.float32)
    field = cv2.resize(rng.normal(size=(n, n, 2)).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    return field * settings.displacement_px * r / peak(field)


def distort(image: np.ndarray, stamp: np.ndarray, settings: DistortionSettings, seed: int,
            anchor: np.ndarray | None = None) -> np.ndarray:
    """Return `image` [H, W, 3] uint8 corrupted in proportion to |stamp|; the image itself when |stamp| = 0. `anchor`:
    as for `displacement`."""
    r = float(np.linalg.norm(stamp))
    if r == 0.0:
        return image
    H, W = image.shape[:2]
    rng = frame_rng(settings, seed)
    out = image.astype(np.float32)
    if settings.displacement_px > 0:
        field = displacement(stamp, settings, W, H, rng, anchor)
        xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        out = cv2.remap(out, xs + field[..., 0], ys + field[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if settings.color_shift > 0:
        gain = 1.0 + settings.color_shift * r * rng.normal(size=3)
        offset = 255.0 * 0.5 * settings.color_shift * r * rng.normal(size=3)
        out = out * gain.astype(np.float32) + offset.astype(np.float32)
    if settings.blur_sigma_px * r >= 0.05:
        out = cv2.GaussianBlur(out, (0, 0), settings.blur_sigma_px * r)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


class OracleGenerator:
    """Renders the scene at each requested camera; the input view is the scene's world origin."""

    name = "oracle"
    weight_free = True

    def __init__(self, scene: Scene, render_settings: RenderSettings, distortion: DistortionSettings | None = None):
        self.scene = scene
        self.render_settings = render_settings
        self.distortion = distortion or DistortionSettings()

    def render_view(self, c2w: np.ndarray, K: np.ndarray) -> Render:
        """Return the clean ground-truth render (rgb, depth, mask) at c2w relative to the input view."""
        return render(self.scene, np.asarray(c2w, dtype=np.float64), K, self.render_settings)

    def generate(self, request: ClipRequest) -> np.ndarray:
        H, W = request.anchor.shape[:2]
        if (W, H) != (self.render_settings.width, self.render_settings.height):
            raise ValueError(
                f"oracle renders {self.render_settings.width}x{self.render_settings.height} but the anchor is {W}x{H}; "
                "set render.width/height to the anchor's size"
            )
        frames = [request.anchor]
        input_c2w = np.eye(4)                                   # the input view is the world origin
        for k in range(1, len(request.c2w)):
            c2w = request.anchor_c2w @ request.c2w[k]
            view = self.render_view(c2w, request.K)
            anchor = (input_view_pixels(view.depth, c2w, request.K, input_c2w)
                      if self.distortion.coherence == "scene" else None)
            frames.append(distort(view.rgb, request.stamps[k], self.distortion, seed=request.seed * 1000 + k,
                                  anchor=anchor))
        return np.stack(frames)
