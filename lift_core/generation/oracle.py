"""`oracle` generator (a test double): renders a synthetic scene's true views, with optional LVDM-like distortions.

The distortions imitate what a video diffusion model does to a frame far from its conditioning image: a smooth
geometric displacement, a colour drift and a loss of sharpness, each growing linearly with the frame's stamp distance
from the input view and exactly zero at stamp (0, 0).
"""

from __future__ import annotations

import cv2
import numpy as np

from lift_core.config import DistortionSettings, RenderSettings
from lift_core.generation.base import ClipRequest
from lift_core.synthetic import Render, Scene, render


def frame_rng(settings: DistortionSettings, seed: int) -> np.random.Generator:
    """The random stream of one frame's corruptions (its per-frame displacement, colour drift)."""
    return np.random.default_rng([settings.seed, seed])


def displacement(stamp: np.ndarray, settings: DistortionSettings, width: int, height: int,
                 rng: np.random.Generator) -> np.ndarray:
    """The geometric part of `distort`: the field d [H, W, 2] in pixels such that the corrupted frame at pixel x shows
    the clean frame at x + d(x) (zero when displacement_px is 0). `rng` is the frame's stream (`frame_rng`); the
    per-frame field draws from it."""
    r = float(np.linalg.norm(stamp))
    if settings.displacement_px == 0 or r == 0.0:
        return np.zeros((height, width, 2), np.float32)
    n = settings.displacement_cells + 1

    def peak(f):
        return max(float(np.linalg.norm(f, axis=-1).max()), 1e-6)

    if settings.coherence == "stamp":
        # One smooth field per stamp axis, shared by all frames, scaled so that A alone peaks at displacement_px.
        axes = np.random.default_rng([settings.seed]).normal(size=(2, n, n, 2)).astype(np.float32)
        field = cv2.resize((stamp[0] * axes[0] + stamp[1] * axes[1]).astype(np.float32), (width, height),
                           interpolation=cv2.INTER_CUBIC)
        return field * settings.displacement_px / peak(cv2.resize(axes[0], (width, height),
                                                                   interpolation=cv2.INTER_CUBIC))
    field = cv2.resize(rng.normal(size=(n, n, 2)).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    return field * settings.displacement_px * r / peak(field)


def distort(image: np.ndarray, stamp: np.ndarray, settings: DistortionSettings, seed: int) -> np.ndarray:
    """Return `image` [H, W, 3] uint8 corrupted in proportion to |stamp|; the image itself when |stamp| = 0."""
    r = float(np.linalg.norm(stamp))
    if r == 0.0:
        return image
    H, W = image.shape[:2]
    rng = frame_rng(settings, seed)
    out = image.astype(np.float32)
    if settings.displacement_px > 0:
        field = displacement(stamp, settings, W, H, rng)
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
        for k in range(1, len(request.c2w)):
            view = self.render_view(request.anchor_c2w @ request.c2w[k], request.K)
            frames.append(distort(view.rgb, request.stamps[k], self.distortion, seed=request.seed * 1000 + k))
        return np.stack(frames)
