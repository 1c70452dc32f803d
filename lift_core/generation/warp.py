"""`warp` generator (weight-free default): forward splatting of the anchor with its depth into each camera of the clip,
holes filled by OpenCV inpainting. Deterministic.

It shows what the anchor's pixels look like from the new cameras and nothing more: disoccluded regions are inpainted
smears, not generated content. It is the stand-in for a video diffusion model, not one.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from lift_core.cameras import c2w_to_w2c, pixel_rays
from lift_core.generation.base import ClipRequest


def _seen_from(depth: np.ndarray, K: np.ndarray, src_to_dst: np.ndarray, K_dst: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the flat indices [M] of the pixels of z-depth `depth` [H, W] (0 = invalid; intrinsics K) whose points lie in
    front of a camera `src_to_dst` [4, 4] away (intrinsics K_dst, default K); those points' z there [M]; their
    continuous pixel index there [M, 2], centres at integers)."""
    H, W = depth.shape
    index = np.flatnonzero(depth.reshape(-1) > 0)
    cam = (pixel_rays(K, W, H).reshape(-1, 3)[index] * depth.reshape(-1, 1)[index]) @ src_to_dst[:3, :3].T \
        + src_to_dst[:3, 3]
    front = cam[:, 2] > 1e-6
    index, cam = index[front], cam[front]
    return index, cam[:, 2], (cam @ (K if K_dst is None else K_dst).T)[:, :2] / cam[:, 2:3] - 0.5


def forward_splat(image: np.ndarray, depth: np.ndarray, K: np.ndarray, src_to_dst: np.ndarray,
                  depth_tolerance: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Splat `image` [H, W, 3] uint8 with z-depth [H, W] (0 = invalid) into a camera `src_to_dst` [4, 4] away.

    Each source pixel lands bilinearly on the 4 target pixels around its projection; a z-buffer keeps, per target pixel,
    the splats within `depth_tolerance` (relative) of the nearest one. Returns (rgb [H, W, 3] float32 in [0, 255],
    coverage [H, W] float32: the bilinear weight that landed; 0 = hole).
    """
    H, W = depth.shape
    index, z, uv = _seen_from(depth, K, src_to_dst)
    colours = image.reshape(-1, 3)[index].astype(np.float32)
    base = np.floor(uv).astype(np.int64)
    frac = uv - base
    targets, weights, zs, cols = [], [], [], []
    for dx in (0, 1):
        for dy in (0, 1):
            x, y = base[:, 0] + dx, base[:, 1] + dy
            w = (frac[:, 0] if dx else 1 - frac[:, 0]) * (frac[:, 1] if dy else 1 - frac[:, 1])
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H) & (w > 1e-4)
            targets.append(y[inside] * W + x[inside])
            weights.append(w[inside])
            zs.append(z[inside])
            cols.append(colours[inside])
    target, weight, zz, col = (np.concatenate(a) for a in (targets, weights, zs, cols))
    zmin = np.full(H * W, np.inf)
    np.minimum.at(zmin, target, zz)
    keep = zz <= zmin[target] * (1.0 + depth_tolerance)
    target, weight, col = target[keep], weight[keep], col[keep]
    acc = np.zeros((H * W, 3), np.float64)
    cover = np.zeros(H * W, np.float64)
    np.add.at(acc, target, col * weight[:, None])
    np.add.at(cover, target, weight)
    rgb = np.where(cover[:, None] > 0, acc / np.maximum(cover, 1e-12)[:, None], 0.0)
    return rgb.reshape(H, W, 3).astype(np.float32), cover.reshape(H, W).astype(np.float32)


MIN_SEEN = 0.01        # the share of a later anchor's pixels the input view's points must cover to place its depth


def seen_depth(depth: np.ndarray, K: np.ndarray, src_to_dst: np.ndarray, K_dst: np.ndarray | None = None,
               size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """The z-depth [h, w] float32, in a camera `src_to_dst` [4, 4] away (intrinsics K_dst, default K; size `size_hw`,
    default depth's), of the points of z-depth `depth` [H, W] (0 = invalid; intrinsics K): the nearest point landing
    on each pixel, 0 where none does."""
    H, W = depth.shape if size_hw is None else size_hw
    _, z, uv = _seen_from(depth, K, src_to_dst, K_dst)
    pixel = np.round(uv).astype(np.int64)
    inside = (pixel[:, 0] >= 0) & (pixel[:, 0] < W) & (pixel[:, 1] >= 0) & (pixel[:, 1] < H)
    nearest = np.full(H * W, np.inf)
    np.minimum.at(nearest, pixel[inside, 1] * W + pixel[inside, 0], z[inside])
    return np.where(np.isfinite(nearest), nearest, 0.0).reshape(H, W).astype(np.float32)


def placement(depth: np.ndarray, seen: np.ndarray) -> float:
    """The factor that puts a later anchor's z-depth [H, W] in the input view's scale: the median ratio, over the
    pixels both cover, to `seen` [H, W], the input view's points seen from the anchor's camera (`seen_depth`). Raise
    ValueError when those points cover under MIN_SEEN of the anchor."""
    both = (seen > 0) & (depth > 0)
    if both.mean() < MIN_SEEN:
        raise ValueError(f"the input view's points cover {both.mean():.1%} of a later anchor (under "
                         f"{MIN_SEEN:.0%}): its depth cannot be placed in the input's scale; set "
                         "generation.anchor_depth: median")
    return float(np.median(seen[both] / depth[both]))


def anchor_depth(depth_of: Callable[[np.ndarray], np.ndarray], anchor: np.ndarray, K: np.ndarray,
                 reference: np.ndarray | None, anchor_c2w: np.ndarray, place: bool) -> np.ndarray:
    """The anchor's z-depth [H, W] float32 in the plan's units. `depth_of(image)` gives an image's depth at some
    scale of its own (the depth stage's, in the preset's `generation.depth_unit`), and that is the input view's
    (and every anchor's without `place`). With `place`, a later anchor (`anchor_c2w`, its pose relative to the input
    view, not the identity) keeps the input's scale (`placement`: the input view's points, `reference` the input at
    the anchor's size, camera K, seen from its camera), so that every clip renders in the scale the plan's poses are
    in."""
    depth = np.asarray(depth_of(anchor), dtype=np.float32)
    if not place or reference is None or np.allclose(anchor_c2w, np.eye(4)):
        return depth
    seen = seen_depth(np.asarray(depth_of(reference), dtype=np.float32), K, c2w_to_w2c(anchor_c2w))
    return (depth * placement(depth, seen)).astype(np.float32)


class WarpGenerator:
    """Warps the anchor into each frame's camera; `depth_of(anchor) -> z-depth [H, W]` supplies the anchor's depth
    (the depth stage's protocol, calibrated to scene units, or ground truth in tests), placed in the input view's
    scale for a later anchor with `place` (`anchor_depth`)."""

    name = "warp"
    weight_free = True

    def __init__(self, depth_of: Callable[[np.ndarray], np.ndarray], min_coverage: float = 0.3,
                 inpaint_radius: int = 5, place: bool = True):
        self.depth_of = depth_of
        self.min_coverage = min_coverage
        self.inpaint_radius = inpaint_radius
        self.place = place
        self.last_holes: list[np.ndarray] = []   # per frame of the last clip: the pixels that were inpainted

    def generate(self, request: ClipRequest) -> np.ndarray:
        depth = anchor_depth(self.depth_of, request.anchor, request.K, request.reference, request.anchor_c2w,
                             self.place)
        if depth.shape != request.anchor.shape[:2]:
            raise ValueError(f"anchor depth is {depth.shape}, anchor is {request.anchor.shape[:2]}; they must match")
        frames = [request.anchor]
        self.last_holes = [np.zeros(depth.shape, bool)]
        for k in range(1, len(request.c2w)):
            src_to_dst = c2w_to_w2c(request.c2w[k])         # anchor camera -> frame k camera
            rgb, cover = forward_splat(request.anchor, depth, request.K, src_to_dst)
            holes = cover < self.min_coverage
            out = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
            if holes.any():
                out = cv2.inpaint(out, holes.astype(np.uint8), self.inpaint_radius, cv2.INPAINT_TELEA)
            frames.append(out)
            self.last_holes.append(holes)
        return np.stack(frames)
