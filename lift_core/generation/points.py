"""ViewCrafter's point renderer: its conditioning frames drawn with PyTorch3D's point rule, without PyTorch3D.

ViewCrafter (`utils/pvd_utils.py`: `setup_renderer`, `ViewCrafter.render_pcd`) renders its point cloud with PyTorch3D's
`PointsRasterizer` and `AlphaCompositor`: every point a disc of radius 0.01 in PyTorch3D's NDC (the shorter image side
spans [-1, 1], so 0.01 x 144 = 1.44 pixels at 288 x 512), the 10 nearest points (smallest view z) whose disc holds a
pixel's centre kept for it in z order, each weighted alpha = 1 - d^2 / r^2 (d the distance from the disc's centre) and
composited front to back over black. ViewCrafter then resizes the render bilinearly to the model's size.

The functions follow PyTorch3D's CPU code (`rasterize_points_cpu.cpp`: `RasterizePointsNaiveCpu`, whose result the
binned and CUDA paths reproduce; `alpha_composite_cpu.cpp`) step for step in float32: the pixel centres in NDC as its
`PixToNonSquareNdc` computes them, ties in z kept by the lower point index as its priority queue keeps them.
tests/test_viewcrafter_points.py holds them to a loop-for-loop transcription of that C++ code.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

RADIUS_NDC = 0.01        # ViewCrafter's `setup_renderer`: PointsRasterizationSettings(radius=0.01, ...)
POINTS_PER_PIXEL = 10    # ... points_per_pixel=10


def _ndc_range(s1: int, s2: int) -> np.float32:
    """PyTorch3D's `NonSquareNdcRange`: the NDC extent of an image side of s1 pixels beside one of s2."""
    return np.float32(2.0) if s1 <= s2 else np.float32(s1) * np.float32(2.0) / np.float32(s2)


def pixel_ndc(s1: int, s2: int) -> np.ndarray:
    """The NDC coordinate [s1] float32 of each pixel centre along an image side of s1 pixels (the other side s2),
    in image order, as PyTorch3D's rasteriser reads it (`PixToNonSquareNdc` of the reversed index: +X is left and +Y
    up in NDC)."""
    extent = _ndc_range(s1, s2)
    offset = extent / np.float32(2.0)
    i = np.arange(s1 - 1, -1, -1, dtype=np.float32)
    return (-offset + (extent * i + offset) / np.float32(s1)).astype(np.float32)


def points_to_ndc(points: np.ndarray, K: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """PyTorch3D NDC [N, 3] float32 (x left, y up, z the view depth) of camera-frame points [N, 3] (OpenCV axes,
    intrinsics K with pixel centres at +0.5, at `size_hw`), as a screen-space `PerspectiveCameras` (focal and
    principal point in pixels, `in_ndc=False`) with the RDF-to-LUF axis flip ViewCrafter applies puts them."""
    H, W = size_hw
    p = np.asarray(points, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 1] * p[:, 1] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    s = min(H, W) / 2.0
    return np.stack([-(u - W / 2.0) / s, -(v - H / 2.0) / s, z], axis=-1).astype(np.float32)


def rasterize_points(ndc: np.ndarray, size_hw: tuple[int, int], radius: float = RADIUS_NDC,
                     per_pixel: int = POINTS_PER_PIXEL) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D's point rasterisation of points in NDC [N, 3] float32: (idx [H, W, K] int64, the points whose disc
    of `radius` (NDC) holds the pixel's centre, nearest z first, -1 past the last; dist2 [H, W, K] float32, their
    squared NDC distance to the centre, -1 past the last). Points with z < 0 are skipped."""
    H, W = size_hw
    ndc = np.asarray(ndc, dtype=np.float32)
    xs, ys = pixel_ndc(W, H), pixel_ndc(H, W)
    r = np.float32(radius)
    r2 = r * r
    keep = np.flatnonzero((ndc[:, 2] >= 0) & np.isfinite(ndc).all(axis=1))
    px, py, pz = ndc[keep, 0], ndc[keep, 1], ndc[keep, 2]
    # Pixel x's centre is at NDC xs[x] ~ (W - 1 - 2x) / min(H, W): the columns and rows a disc may reach, one more each
    # side than the exact reach so that float32 rounding cannot leave one out; the exact test follows.
    s = np.float32(min(H, W)) / np.float32(2.0)
    reach = int(np.ceil(float(r) * float(s))) + 1
    cx = np.floor((W - 1) / 2.0 - px.astype(np.float64) * float(s)).astype(np.int64)
    cy = np.floor((H - 1) / 2.0 - py.astype(np.float64) * float(s)).astype(np.int64)
    offsets = np.arange(-reach, reach + 2)
    gx = cx[:, None, None] + offsets[None, None, :]
    gy = cy[:, None, None] + offsets[None, :, None]
    gx, gy = np.broadcast_arrays(gx, gy)
    owner = np.broadcast_to(np.arange(len(keep))[:, None, None], gx.shape)
    inside = (gx >= 0) & (gx < W) & (gy >= 0) & (gy < H)
    gx, gy, owner = gx[inside], gy[inside], owner[inside]
    dx = px[owner] - xs[gx]
    dy = py[owner] - ys[gy]
    dist2 = dx * dx + dy * dy
    hit = dist2 < r2
    pixel, owner, dist2 = gy[hit] * W + gx[hit], owner[hit], dist2[hit]
    index, z = keep[owner], pz[owner]
    order = np.lexsort((index, z, pixel))          # per pixel: nearest first, a tie in z to the lower index
    pixel, index, dist2 = pixel[order], index[order], dist2[order]
    starts = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]])
    rank = np.arange(len(pixel)) - np.repeat(starts, np.diff(np.r_[starts, len(pixel)]))
    first = rank < per_pixel
    idx = np.full((H * W, per_pixel), -1, np.int64)
    d2 = np.full((H * W, per_pixel), -1, np.float32)
    idx[pixel[first], rank[first]] = index[first]
    d2[pixel[first], rank[first]] = dist2[first]
    return idx.reshape(H, W, per_pixel), d2.reshape(H, W, per_pixel)


def alpha_composite(idx: np.ndarray, dist2: np.ndarray, features: np.ndarray,
                    radius: float = RADIUS_NDC) -> np.ndarray:
    """PyTorch3D's `PointsRenderer` with an `AlphaCompositor` and no background: the image [H, W, C] float32 of
    `features` [N, C] composited front to back over the rasteriser's points (`rasterize_points`), each of weight
    1 - dist2 / radius^2."""
    r = np.float32(radius)
    alphas = (np.float32(1.0) - dist2 / (r * r)).astype(np.float32)
    features = np.asarray(features, dtype=np.float32)
    image = np.zeros((*idx.shape[:2], features.shape[1]), np.float32)
    carried = np.ones(idx.shape[:2], np.float32)
    for k in range(idx.shape[2]):
        there = idx[..., k] >= 0
        alpha = np.where(there, alphas[..., k], np.float32(0.0))
        image += (carried * alpha)[..., None] * features[np.maximum(idx[..., k], 0)]
        carried = carried * (np.float32(1.0) - alpha)
    return image


def render_points(points: np.ndarray, colours: np.ndarray, K: np.ndarray, size_hw: tuple[int, int],
                  out_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render camera-frame points [N, 3] with colours [N, 3] in [0, 1] by ViewCrafter's rule at `size_hw` (intrinsics
    K at that size), resized bilinearly to `out_hw` as ViewCrafter resizes its renders (`F.interpolate`, bilinear,
    align_corners False). Returns (image [h, w, 3] float32 in [0, 1], hit [H, W] bool: the render-size pixels at
    least one point reaches)."""
    idx, dist2 = rasterize_points(points_to_ndc(points, K, size_hw), size_hw)
    image = alpha_composite(idx, dist2, colours)
    if out_hw is not None and tuple(out_hw) != tuple(size_hw):
        resized = F.interpolate(torch.from_numpy(image).permute(2, 0, 1)[None], size=tuple(out_hw), mode="bilinear",
                                align_corners=False)
        image = resized[0].permute(1, 2, 0).numpy()
    return image, idx[..., 0] >= 0
