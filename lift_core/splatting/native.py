"""`native` CPU rasterizer: the tile rasterizer's compositing and its gradients as compiled kernels (numba), one
thread per tile, with early termination at saturated transmittance. Projection and the tile ranges stay in torch
(shared with the `torch` backend: `rasterize.project`, `rasterize.tile_ranges`); a compiled pass (`bin_tiles`) fills
each tile's Gaussian list near to far, and the kernels composite those lists.

Rules are the torch backend's (module docstring of `rasterize`): alpha = min(0.999, opacity exp(power)) where
power = -0.5 d^T conic d <= 0, Gaussians with alpha < 1/255 skipped, compositing stopped before the Gaussian that would
bring the transmittance to 1e-4 or below. Arithmetic is float64 inside the kernels whatever the input's dtype.

Backward walks each pixel's list back to front from its final transmittance (T_k = T_{k+1} / (1 - alpha_k)), as
gsplat's CUDA kernel does: with g_k = dL/dC . c_k + dL/dA + dL/dD z_k and S_k = sum_{j > k} w_j g_j,
dL/dalpha_k = T_k g_k - S_k / (1 - alpha_k). Gradients are written per list entry (an entry belongs to one tile, so
threads never share one) and summed per Gaussian in torch.

The kernels compile on first use (a few seconds) and are cached by numba next to this file or in the user's cache.
Without numba, `available()` is False and `training.rasterizer: auto` uses the torch backend.
"""

from __future__ import annotations

import numpy as np
import torch

try:
    from numba import njit, prange
except ImportError:                 # the torch backend is used instead (rasterize.resolve_backend warns once)
    njit = None

ALPHA_MAX = 0.999
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
# exp(power) < 1/255 below this, so alpha = opacity * exp(power) < 1/255 whatever the opacity (<= 1): such a
# Gaussian is skipped without computing the exponential (ln(1/255) = -5.5413).
POWER_MIN = -5.5414


def available() -> bool:
    return njit is not None


if njit is not None:
    @njit(parallel=True, cache=True, fastmath=False)
    def _forward(means2d, conics, opacities, colors, depths, gauss, offsets, counts, width, height, tile, tiles_x,
                 rgb, acc, depth, final_t, last):
        for t in prange(len(offsets)):
            x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
            start, end = offsets[t], offsets[t] + counts[t]
            for py in range(y0, min(y0 + tile, height)):
                for px in range(x0, min(x0 + tile, width)):
                    fx, fy = px + 0.5, py + 0.5
                    T = 1.0
                    r = 0.0
                    g_ = 0.0
                    b_ = 0.0
                    a_sum = 0.0
                    d_sum = 0.0
                    stop = start
                    for k in range(start, end):
                        n = gauss[k]
                        dx, dy = fx - means2d[n, 0], fy - means2d[n, 1]
                        power = -0.5 * (conics[n, 0] * dx * dx + conics[n, 2] * dy * dy) - conics[n, 1] * dx * dy
                        if power > 0.0 or power < POWER_MIN:
                            stop = k + 1
                            continue
                        alpha = min(ALPHA_MAX, opacities[n] * np.exp(power))
                        if alpha < ALPHA_MIN:
                            stop = k + 1
                            continue
                        next_t = T * (1.0 - alpha)
                        if next_t <= T_MIN:
                            break
                        w = alpha * T
                        r += w * colors[n, 0]
                        g_ += w * colors[n, 1]
                        b_ += w * colors[n, 2]
                        a_sum += w
                        d_sum += w * depths[n]
                        T = next_t
                        stop = k + 1
                    rgb[py, px, 0], rgb[py, px, 1], rgb[py, px, 2] = r, g_, b_
                    acc[py, px] = a_sum
                    depth[py, px] = d_sum
                    final_t[py, px] = T
                    last[py, px] = stop

    @njit(parallel=True, cache=True, fastmath=False)
    def _backward(means2d, conics, opacities, colors, depths, gauss, offsets, width, height, tile, tiles_x,
                  final_t, last, g_rgb, g_acc, g_depth, d_means2d, d_conics, d_opacities, d_colors, d_depths):
        for t in prange(len(offsets)):
            x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
            start = offsets[t]
            for py in range(y0, min(y0 + tile, height)):
                for px in range(x0, min(x0 + tile, width)):
                    fx, fy = px + 0.5, py + 0.5
                    gr, gg, gb = g_rgb[py, px, 0], g_rgb[py, px, 1], g_rgb[py, px, 2]
                    ga, gd = g_acc[py, px], g_depth[py, px]
                    T = final_t[py, px]
                    after = 0.0                                  # sum over later Gaussians of w_j g_j
                    for k in range(last[py, px] - 1, start - 1, -1):
                        n = gauss[k]
                        dx, dy = fx - means2d[n, 0], fy - means2d[n, 1]
                        power = -0.5 * (conics[n, 0] * dx * dx + conics[n, 2] * dy * dy) - conics[n, 1] * dx * dy
                        if power > 0.0 or power < POWER_MIN:
                            continue
                        G = np.exp(power)
                        raw = opacities[n] * G
                        alpha = min(ALPHA_MAX, raw)
                        if alpha < ALPHA_MIN:
                            continue
                        T = T / (1.0 - alpha)
                        w = alpha * T
                        d_colors[k, 0] += w * gr
                        d_colors[k, 1] += w * gg
                        d_colors[k, 2] += w * gb
                        d_depths[k] += w * gd
                        g_k = gr * colors[n, 0] + gg * colors[n, 1] + gb * colors[n, 2] + ga + gd * depths[n]
                        d_alpha = T * g_k - after / (1.0 - alpha)
                        after += w * g_k
                        if raw > ALPHA_MAX:                      # clamped: no gradient to opacity or shape
                            continue
                        d_opacities[k] += d_alpha * G
                        d_power = d_alpha * alpha
                        d_conics[k, 0] += -0.5 * dx * dx * d_power
                        d_conics[k, 1] += -dx * dy * d_power
                        d_conics[k, 2] += -0.5 * dy * dy * d_power
                        d_means2d[k, 0] += (conics[n, 0] * dx + conics[n, 1] * dy) * d_power
                        d_means2d[k, 1] += (conics[n, 2] * dy + conics[n, 1] * dx) * d_power


if njit is not None:
    @njit(cache=True)
    def _fill(vis, order, x0, x1, y0, y1, tiles_x, n_tiles):
        counts = np.zeros(n_tiles, np.int64)
        for i in range(len(vis)):
            for ty in range(y0[i], y1[i] + 1):
                for tx in range(x0[i], x1[i] + 1):
                    counts[ty * tiles_x + tx] += 1
        offsets = np.cumsum(counts) - counts
        cursor = offsets.copy()
        gauss = np.empty(counts.sum(), np.int64)
        for i in order:                                  # near to far: every tile's list comes out sorted
            for ty in range(y0[i], y1[i] + 1):
                for tx in range(x0[i], x1[i] + 1):
                    t = ty * tiles_x + tx
                    gauss[cursor[t]] = vis[i]
                    cursor[t] += 1
        return gauss, offsets, counts


    @njit(cache=True)
    def _sum_entries(gauss, entries, total):
        """total[gauss[k]] += entries[k] for every list entry k (rows of a 2-D array)."""
        for k in range(len(gauss)):
            for c in range(entries.shape[1]):
                total[gauss[k], c] += entries[k, c]


def bin_tiles(vis, x0, x1, y0, y1, depths, tiles_x: int, tiles_y: int):
    """Return the tile lists (gauss [M], offsets [T], counts [T]) of Gaussians `vis` with inclusive tile ranges
    x0..x1, y0..y1 and camera depths `depths` (rasterize.tile_ranges): each tile's list sorted near to far."""
    order = torch.argsort(depths, stable=True).numpy()
    arrays = [t.contiguous().numpy() for t in (vis, x0, x1, y0, y1)]
    gauss, offsets, counts = _fill(arrays[0], order, *arrays[1:], tiles_x, tiles_x * tiles_y)
    return torch.from_numpy(gauss), torch.from_numpy(offsets), torch.from_numpy(counts)


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to(torch.float64).contiguous().numpy()


class _Composite(torch.autograd.Function):
    """(means2d, conics, opacities, colors, depths) -> (colour premultiplied by alpha [H, W, 3], alpha [H, W],
    alpha-weighted depth sum [H, W]) over the binned lists `bins` (gauss [M], offsets [T], counts [T])."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bins, width, height, tile, tiles_x):
        gauss, offsets, counts = (b.contiguous().numpy() for b in bins)
        arrays = [_np(x) for x in (means2d, conics, opacities, colors, depths)]
        rgb = np.zeros((height, width, 3))
        acc = np.zeros((height, width))
        depth = np.zeros((height, width))
        final_t = np.ones((height, width))
        last = np.zeros((height, width), np.int64)
        _forward(*arrays, gauss, offsets, counts, width, height, tile, tiles_x, rgb, acc, depth, final_t, last)
        ctx.saved = (arrays, gauss, offsets, width, height, tile, tiles_x, final_t, last)
        dtype = means2d.dtype
        return tuple(torch.from_numpy(x).to(dtype) for x in (rgb, acc, depth))

    @staticmethod
    def backward(ctx, g_rgb, g_acc, g_depth):
        arrays, gauss, offsets, width, height, tile, tiles_x, final_t, last = ctx.saved
        M, N = len(gauss), len(arrays[0])
        entries = np.zeros((M, 10))        # per list entry: means2d (2), conics (3), opacity, colour (3), depth
        d = [entries[:, 0:2], entries[:, 2:5], entries[:, 5], entries[:, 6:9], entries[:, 9]]
        _backward(*arrays, gauss, offsets, width, height, tile, tiles_x, final_t, last, _np(g_rgb), _np(g_acc),
                  _np(g_depth), *d)
        total = np.zeros((N, 10))
        _sum_entries(gauss, entries, total)
        total = torch.from_numpy(total).to(g_rgb.dtype)
        return (total[:, 0:2], total[:, 2:5], total[:, 5], total[:, 6:9], total[:, 9], None, None, None, None, None)


def composite(proj, colors, bins, width: int, height: int, tile: int, tiles_x: int):
    """Return (rgb premultiplied [H, W, 3], alpha [H, W], weighted depth sum [H, W]) of the projected Gaussians `proj`
    (rasterize.Projected) over the tile lists `bins`, differentiable in means2d, conics, opacities, colors, depths."""
    return _Composite.apply(proj.means2d, proj.conics, proj.opacities, colors, proj.depths, bins, width, height,
                            tile, tiles_x)
