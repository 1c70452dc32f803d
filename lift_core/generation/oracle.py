"""`oracle` generator (a test double): renders a synthetic scene's true views, with optional LVDM-like distortions.

The distortions imitate what a video diffusion model does to a frame far from its conditioning image: a smooth
geometric displacement, a colour drift and a loss of sharpness, each growing linearly with the frame's stamp distance
from the input view and exactly zero at stamp (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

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


def _peak(field: np.ndarray) -> float:
    return max(float(np.linalg.norm(field, axis=-1).max()), 1e-6)


def axis_fields(settings: DistortionSettings, width: int, height: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The stamp axes' two smooth fields [H, W, 2] (shared by all frames) and the scale at which A alone peaks at
    displacement_px."""
    n = settings.displacement_cells + 1
    axes = np.random.default_rng([settings.seed]).normal(size=(2, n, n, 2)).astype(np.float32)
    a, b = (cv2.resize(axis, (width, height), interpolation=cv2.INTER_CUBIC) for axis in axes)
    return a, b, settings.displacement_px / _peak(a)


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
    if settings.coherence in ("stamp", "scene"):
        # One smooth field per stamp axis, shared by all frames; "stamp" reads it at the frame's pixel, "scene" at the
        # input-view pixel of the surface the frame shows there.
        a, b, scale = axis_fields(settings, width, height)
        if settings.coherence == "scene":
            a, b = (cv2.remap(f, anchor[..., 0], anchor[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                    for f in (a, b))
        return ((stamp[0] * a + stamp[1] * b) * scale).astype(np.float32)
    n = settings.displacement_cells + 1
    field = cv2.resize(rng.normal(size=(n, n, 2)).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    return field * settings.displacement_px * r / _peak(field)


def displacement_margin(stamp: np.ndarray, settings: DistortionSettings, width: int, height: int) -> int:
    """Pixels beyond the frame's border that its displacement can bring into view (a bound): `distort` wants the clean
    frame rendered this much wider on every side."""
    r = float(np.linalg.norm(stamp))
    if settings.displacement_px == 0 or r == 0.0:
        return 0
    if settings.coherence in ("stamp", "scene"):
        a, b, scale = axis_fields(settings, width, height)      # remapping ("scene") cannot exceed the peaks
        bound = scale * (abs(float(stamp[0])) * _peak(a) + abs(float(stamp[1])) * _peak(b))
    else:
        bound = settings.displacement_px * r
    return int(np.ceil(bound)) + 1


def distort(image: np.ndarray, stamp: np.ndarray, settings: DistortionSettings, seed: int,
            anchor: np.ndarray | None = None, margin: int = 0) -> np.ndarray:
    """Return the frame corrupted in proportion to |stamp|; the frame itself when |stamp| = 0. `image` [H + 2 margin,
    W + 2 margin, 3] uint8 is the clean frame rendered `margin` pixels wider on every side (`displacement_margin`), so
    that content the displacement brings in from beyond the border is the scene's (an LVDM shows the scene there, not
    a mirror image); the result is the inner [H, W, 3] frame. `anchor`: as for `displacement`, for the inner frame."""
    H, W = image.shape[0] - 2 * margin, image.shape[1] - 2 * margin
    if H < 1 or W < 1:
        raise ValueError(f"distort: margin {margin} leaves no frame of the {image.shape[1]}x{image.shape[0]} image")
    inner = image[margin:margin + H, margin:margin + W]
    r = float(np.linalg.norm(stamp))
    if r == 0.0:
        return inner
    rng = frame_rng(settings, seed)
    out = inner.astype(np.float32)
    if settings.displacement_px > 0:
        field = displacement(stamp, settings, W, H, rng, anchor)
        xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        # beyond the margin (a too small one) the border is mirrored
        out = cv2.remap(image.astype(np.float32), xs + margin + field[..., 0], ys + margin + field[..., 1],
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if settings.color_shift > 0:
        gain = 1.0 + settings.color_shift * r * rng.normal(size=3)
        offset = 255.0 * 0.5 * settings.color_shift * r * rng.normal(size=3)
        out = out * gain.astype(np.float32) + offset.astype(np.float32)
    if settings.blur_sigma_px * r >= 0.05:
        out = cv2.GaussianBlur(out, (0, 0), settings.blur_sigma_px * r)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


@dataclass
class CorruptedView:
    clean: Render               # the true view
    rgb: np.ndarray             # the frame as the oracle generates it [H, W, 3] uint8
    displacement: np.ndarray    # its displacement d [H, W, 2] (see `displacement`)


def corrupted_view(scene: Scene, c2w: np.ndarray, K: np.ndarray, render_settings: RenderSettings, stamp: np.ndarray,
                   settings: DistortionSettings, seed: int, input_c2w: np.ndarray) -> CorruptedView:
    """Render the view at c2w and corrupt it as the frame at `stamp` (frame seed `seed`; the input view at
    `input_c2w`, with the same K). The view is rendered once, wide enough for the content the displacement brings in
    from beyond the border; the clean view is its centre (the same pixels: the renderer casts through K's pixels)."""
    W, H = render_settings.width, render_settings.height
    m = displacement_margin(stamp, settings, W, H)
    K_wide = np.array(K, np.float64, copy=True)
    K_wide[:2, 2] += m
    wide = render(scene, c2w, K_wide, render_settings.model_copy(update={"width": W + 2 * m, "height": H + 2 * m}))
    clean = Render(*(a[m:m + H, m:m + W] for a in (wide.rgb, wide.depth, wide.mask)))
    anchor = input_view_pixels(clean.depth, c2w, K, input_c2w) if settings.coherence == "scene" else None
    d = displacement(stamp, settings, W, H, frame_rng(settings, seed), anchor)
    return CorruptedView(clean, distort(wide.rgb, stamp, settings, seed, anchor, m), d)


class OracleGenerator:
    """Renders the scene at each requested camera; the input view is the scene's world origin."""

    name = "oracle"
    weight_free = True

    def __init__(self, scene: Scene, render_settings: RenderSettings, distortion: DistortionSettings | None = None):
        self.scene = scene
        self.render_settings = render_settings
        self.distortion = distortion or DistortionSettings()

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
            frames.append(corrupted_view(self.scene, c2w, request.K, self.render_settings, request.stamps[k],
                                         self.distortion, request.seed * 1000 + k, input_c2w).rgb)
        return np.stack(frames)
