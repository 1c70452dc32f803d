"""`native` CPU rasterizer: projection, tile binning and compositing with their gradients as compiled kernels
(numba), threads over Gaussians and tiles. The tile ranges come from `rasterize.tile_ranges` (shared with the `torch`
backend); `bin_tiles` fills each tile's list near to far and leaves out the tiles of a Gaussian's range where its
alpha stays below 1/255 at every pixel centre (the least of d^T conic d over the tile's rectangle, found on its
edges), which is exact: compositing would skip the Gaussian at each of those pixels. The projection's backward gives
the camera pose its gradient too (test-pose refinement); only a gradient in K sends projection to torch
(`rasterize.project`).

Rules are the torch backend's (module docstring of `rasterize`): alpha = min(0.999, opacity exp(power)) where
power = -0.5 d^T conic d <= 0, Gaussians with alpha < 1/255 skipped, compositing stopped before the Gaussian that would
bring the transmittance to 1e-4 or below.

Compositing takes a tile at a time per thread, longest lists first, and walks its list Gaussian by Gaussian; each
Gaussian visits only the rows of the tile its 1/255 ellipse reaches and, in each row, the chord the ellipse cuts
(`_ellipse`, `_rows`, `_chord`: float64 bounds widened by a hundredth of a pixel, so no pixel where alpha reaches
1/255 is left out; the per-pixel test still decides). A tile stops when all its pixels have saturated. The arithmetic
is the inputs' float32 (float64 for float64 inputs), read in place without copies. The forward keeps per pixel only
the final transmittance and where its walk stopped.

The backward walks each pixel's list back to front from its final transmittance (T_k = T_{k+1} / (1 - alpha_k)), as
gsplat's CUDA kernel does: with g_k = dL/dC . c_k + dL/dA + dL/dD z_k and S_k = sum_{j > k} w_j g_j,
dL/dalpha_k = T_k g_k - S_k / (1 - alpha_k). Its memory is bounded independently of the scene: tiles go in blocks
(`gradient_blocks`, GRADIENT_BUDGET_BYTES of gradient rows each, 64 MiB); the block's tiles write one row of ten
gradients per list entry in parallel (a row belongs to one tile, so no thread shares one), then the rows are added to
their Gaussians in list order on one thread. A Gaussian's gradient is therefore the same sum in the same order for
any thread count and any budget: bit-identical results. The projection's backward is written out in
`_project_backward` (float64 arithmetic, results in the inputs' dtype).

The kernels compile on a process's first use (`rasterize.prepare_native`) and numba caches them: next to this file when its
folder is writable, else in the user's cache, or in NUMBA_CACHE_DIR when set (docs/performance.md, "One CPU budget");
processes sharing the cache take turns at it, so several starting at once compile the kernels once.
A kernel runs on as many threads as the launching thread's numba setting allows (`set_threads`: per thread, so each
scene of a benchmark runs on its own share of the cores). Kernels from several threads run at once on numba's
thread-safe threading layers (TBB, or OpenMP, which numba's wheels use where the system has libgomp); on its
`workqueue` layer, the one left where neither loads, two launches at once abort the process, so there they take
turns (`_LAUNCH`, held by `launching`).
Without numba, `available()` is False and `training.rasterizer: auto` uses the torch backend.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager, contextmanager, nullcontext

import numpy as np
import torch

try:
    import numba
    from numba import njit, prange
except ImportError:                 # the torch backend is used instead (rasterize.resolve_backend warns once)
    njit = None

from lift_core.splatting.conventions import ALPHA_MAX, ALPHA_MIN, EPS_2D, NEAR, T_MIN

_LAUNCH = threading.Lock()          # kernels take turns under numba's workqueue layer (module docstring)
_THREADSAFE: bool | None = None     # whether numba's threading layer is thread-safe; None until its first launch
GRADIENT_BUDGET_BYTES = 64 << 20     # the compositing backward's gradient rows per block of tiles (gradient_blocks)


def available() -> bool:
    return njit is not None


def launching() -> AbstractContextManager:
    """What every launch of a parallel compiled kernel in lift_core holds (this module's and the point
    initialisation's kNN, `gaussians.knn_mean_distance`): nothing on a thread-safe threading layer, `_LAUNCH` on
    workqueue and before numba's first parallel launch in the process (which chooses the layer)."""
    global _THREADSAFE
    if _THREADSAFE is None:
        try:
            _THREADSAFE = numba.threading_layer() != "workqueue"
        except ValueError:          # no parallel kernel has run yet
            return _LAUNCH
    return nullcontext() if _THREADSAFE else _LAUNCH


@contextmanager
def _one_tile_at_a_time():
    """Threads of the launches inside take the iterations of a parallel loop one at a time (numba's chunk size,
    a setting of the launching thread), so tiles of uneven cost spread over them."""
    previous = numba.set_parallel_chunksize(1)
    try:
        yield
    finally:
        numba.set_parallel_chunksize(previous)


def threading_layer() -> str | None:
    """numba's threading layer in this process ("tbb", "omp" or "workqueue"), None before its first parallel launch
    or without numba."""
    if njit is None:
        return None
    try:
        return numba.threading_layer()
    except ValueError:
        return None


def threads() -> int | None:
    """The threads a kernel launched from this thread runs on; None without numba."""
    return numba.get_num_threads() if njit is not None else None


def set_threads(n: int) -> None:
    """Run the kernels this thread launches on `n` threads (at most numba's pool, NUMBA_NUM_THREADS, which is the
    machine's cores unless set before numba is imported); other threads keep their own setting."""
    if njit is not None:
        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))


def cache_dir() -> str | None:
    """Where numba keeps the compiled kernels; None without numba."""
    return _forward.stats.cache_path if njit is not None else None


def compiled_here() -> bool:
    """Whether this process compiled some kernel instead of loading it from numba's cache."""
    kernels = (_forward, _backward, _fill, _project_forward, _project_backward) if njit else ()
    return any(k.stats.cache_misses for k in kernels)


if njit is not None:
    @njit(inline="always")
    def _ellipse(conics, opacities, n, out):
        """Gaussian n's bounds on the pixels where its alpha can reach 1/255, in float64 (alpha = opacity
        exp(-0.5 d^T conic d) >= 1/255 where d^T conic d <= limit = 2 ln(255 opacity), taken a hair over): out[n] =
        (B, det, limit, 1 / A, sqrt(limit A / det)) of its conic (A, B, C), limit -1 where the conic is not positive
        definite, so no ellipse bounds it (the whole tile is then walked). Returns limit."""
        A, B, C = conics[n, 0], conics[n, 1], conics[n, 2]
        det = A * C - B * B
        limit = 2.0 * np.log(max(255.0 * opacities[n], 1.0)) * (1.0 + 1e-6) + 1e-6
        if A > 0.0 and C > 0.0 and det > 0.0:
            out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4] = B, det, limit, 1.0 / A, np.sqrt(limit * A / det)
        else:
            out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4] = 0.0, 1.0, -1.0, 0.0, 0.0
        return limit

    @njit(inline="always")
    def _rows(my, half, limit, y0, h):
        """The tile rows [first, end) whose pixel centres (py + 0.5) can lie inside the 1/255 ellipse of a Gaussian
        centred at row coordinate my, |dy| <= half (`_ellipse`), widened by a hundredth of a pixel."""
        if limit < 0.0:
            return y0, y0 + h
        first = int(np.ceil(min(max(my - half - 0.51, y0), y0 + h)))        # clamped before the int: no overflow
        end = int(np.floor(min(max(my + half - 0.49, y0 - 1), y0 + h - 1))) + 1
        return first, max(first, end)

    @njit(inline="always")
    def _chord(mx, dy, B, det, limit, inv_a, x0, w):
        """The tile columns [first, end) of row offset dy inside the 1/255 ellipse (A dx^2 + 2 B dx dy + C dy^2 <=
        limit: dx = (-B dy +- sqrt(A limit - det dy^2)) / A), widened by a hundredth of a pixel; empty when the row
        misses it."""
        if limit < 0.0:
            return x0, x0 + w
        disc = limit - det * dy * dy * inv_a
        if disc < 0.0:
            return x0, x0
        s = np.sqrt(disc * inv_a)
        centre = mx - B * dy * inv_a - 0.5
        first = int(np.ceil(min(max(centre - s - 0.01, x0), x0 + w)))
        end = int(np.floor(min(max(centre + s + 0.01, x0 - 1), x0 + w - 1))) + 1
        return first, max(first, end)

    @njit(inline="always")
    def _row_start(dx, dy, a, b, c, half):
        """exp(power) at a row's first pixel (offset dx, dy from the mean) and its ratio to the next pixel's:
        power = -1/2 (a dx^2 + c dy^2) - b dx dy is quadratic along the row, so each further pixel's exponential is
        the last one times the ratio, and the ratio shrinks by exp(-a) a pixel."""
        G = np.exp(-half * (a * dx * dx + c * dy * dy) - b * dx * dy)
        return G, np.exp(-a * dx - half * a - b * dy)

    @njit(inline="always")
    def _next_exponential(G_next, ratio, shrink, limit, dx, dy, a, b, c, half):
        """(exp(power) at this pixel, the next pixel's, the next ratio) along a row (`_row_start`); without an
        ellipse (limit < 0) the exponent itself, and -1 where it is > 0 (the pixel is skipped)."""
        G = G_next
        if limit < 0.0:
            power = -half * (a * dx * dx + c * dy * dy) - b * dx * dy
            G = np.exp(power) if power <= 0.0 else -half - half
        return G, G_next * ratio, ratio * shrink

    @njit(parallel=True, cache=True, fastmath=False)
    def _forward(means2d, conics, opacities, colors, depths, gauss, offsets, counts, order, width, height, tile,
                 tiles_x, xs, ys, k, ell, rgb, acc, depth, final_t, last):
        """Front-to-back compositing, one tile per task (tiles in `order`, longest list first), Gaussian by Gaussian
        over the rows and columns of the tile its 1/255 ellipse reaches. Arithmetic in the inputs' dtype (the
        constants k = 1, 1/2, ALPHA_MAX, ALPHA_MIN, T_MIN and the pixel centres xs, ys come in it); the ellipse's rows
        and chords in float64. Per pixel it leaves the final transmittance and `last`, the list position where the
        pixel stopped (its count when it never saturated)."""
        one, half, a_max, a_min, t_min = k[0], k[1], k[2], k[3], k[4]
        for q in prange(len(order)):
            t = order[q]
            x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
            w, h = min(tile, width - x0), min(tile, height - y0)
            start, count = offsets[t], counts[t]
            last[y0:y0 + h, x0:x0 + w] = count
            active = w * h
            for j in range(count):
                if active == 0:
                    break
                n = gauss[start + j]
                B, det, limit, inv_a, half_h = ell[n, 0], ell[n, 1], ell[n, 2], ell[n, 3], ell[n, 4]
                mx, my = means2d[n, 0], means2d[n, 1]
                a, b, c = conics[n, 0], conics[n, 1], conics[n, 2]
                op, z = opacities[n], depths[n]
                cr, cg, cb = colors[n, 0], colors[n, 1], colors[n, 2]
                r0, r1 = _rows(np.float64(my), half_h, limit, y0, h)
                shrink = np.exp(-a)
                for py in range(r0, r1):
                    c0, c1 = _chord(np.float64(mx), np.float64(ys[py]) - np.float64(my), B, det, limit, inv_a, x0, w)
                    if c0 == c1:
                        continue
                    dy = ys[py] - my
                    G_next, ratio = _row_start(xs[c0] - mx, dy, a, b, c, half)
                    for px in range(c0, c1):
                        G, G_next, ratio = _next_exponential(G_next, ratio, shrink, limit, xs[px] - mx, dy, a, b, c,
                                                             half)
                        if last[py, px] < count or G < 0.0:  # saturated at an earlier entry, or power > 0
                            continue
                        alpha = min(a_max, op * G)
                        if alpha < a_min:
                            continue
                        T = final_t[py, px]
                        next_t = T * (one - alpha)
                        if next_t <= t_min:
                            last[py, px] = j
                            active -= 1
                            continue
                        wt = alpha * T
                        rgb[py, px, 0] += wt * cr
                        rgb[py, px, 1] += wt * cg
                        rgb[py, px, 2] += wt * cb
                        acc[py, px] += wt
                        depth[py, px] += wt * z
                        final_t[py, px] = next_t

    @njit(parallel=True, cache=True, fastmath=False)
    def _backward(means2d, conics, opacities, colors, depths, gauss, offsets, counts, order, blocks, width, height,
                  tile, tiles_x, xs, ys, k, ell, final_t, last, g_rgb, g_acc, g_depth, buffer, total):
        """Gradients into total [N, 10] (means2d 2, conics 3, opacity, colour 3, depth), block of tiles by block
        (`blocks`: tile indices where each starts, tiles in list order): the block's tiles in parallel, each
        walking its pixels back to front from their final transmittance (T_k = T_{k+1} / (1 - alpha_k)) and writing
        one row of `buffer` per list entry; then the block's rows added to their Gaussians in list order, on one
        thread. What a Gaussian gets is a sum in list order whatever the thread count and the block sizes."""
        one, half, a_max, a_min = k[0], k[1], k[2], k[3]
        for bk in range(len(blocks) - 1):
            t_first, t_end = blocks[bk], blocks[bk + 1]
            base = offsets[t_first]
            for q in prange(t_first, t_end):
                t = order[q]
                x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
                w, h = min(tile, width - x0), min(tile, height - y0)
                start = offsets[t]
                T = final_t[y0:y0 + h, x0:x0 + w].copy()
                after = np.zeros_like(T)                    # per pixel: sum over later Gaussians of w_j g_j
                reached = 0
                for py in range(h):
                    for px in range(w):
                        reached = max(reached, last[y0 + py, x0 + px])
                buffer[start - base:start - base + counts[t]] = 0.0
                for j in range(reached - 1, -1, -1):
                    n = gauss[start + j]
                    B, det, limit, inv_a, half_h = ell[n, 0], ell[n, 1], ell[n, 2], ell[n, 3], ell[n, 4]
                    mx, my = means2d[n, 0], means2d[n, 1]
                    a, b, c = conics[n, 0], conics[n, 1], conics[n, 2]
                    op, z = opacities[n], depths[n]
                    cr, cg, cb = colors[n, 0], colors[n, 1], colors[n, 2]
                    d_m0 = d_m1 = d_a = d_b = d_c = d_op = d_r = d_g = d_b_ = d_z = half - half
                    r0, r1 = _rows(np.float64(my), half_h, limit, y0, h)
                    shrink = np.exp(-a)
                    for py in range(r0, r1):
                        c0, c1 = _chord(np.float64(mx), np.float64(ys[py]) - np.float64(my), B, det, limit, inv_a,
                                        x0, w)
                        if c0 == c1:
                            continue
                        dy = ys[py] - my
                        G_next, ratio = _row_start(xs[c0] - mx, dy, a, b, c, half)
                        for px in range(c0, c1):
                            dx = xs[px] - mx
                            G, G_next, ratio = _next_exponential(G_next, ratio, shrink, limit, dx, dy, a, b, c, half)
                            if j >= last[py, px] or G < 0.0:
                                continue
                            raw = op * G
                            alpha = min(a_max, raw)
                            if alpha < a_min:
                                continue
                            ly, lx = py - y0, px - x0
                            Tk = T[ly, lx] / (one - alpha)
                            T[ly, lx] = Tk
                            wt = alpha * Tk
                            gr, gg, gb = g_rgb[py, px, 0], g_rgb[py, px, 1], g_rgb[py, px, 2]
                            gd = g_depth[py, px]
                            d_r += wt * gr
                            d_g += wt * gg
                            d_b_ += wt * gb
                            d_z += wt * gd
                            g_k = gr * cr + gg * cg + gb * cb + g_acc[py, px] + gd * z
                            d_alpha = Tk * g_k - after[ly, lx] / (one - alpha)
                            after[ly, lx] += wt * g_k
                            if raw > a_max:                  # clamped: no gradient to opacity or shape
                                continue
                            d_op += d_alpha * G
                            d_power = d_alpha * alpha
                            d_a += -half * dx * dx * d_power
                            d_b += -dx * dy * d_power
                            d_c += -half * dy * dy * d_power
                            d_m0 += (a * dx + b * dy) * d_power
                            d_m1 += (c * dy + b * dx) * d_power
                    e = start + j - base
                    buffer[e, 0], buffer[e, 1] = d_m0, d_m1
                    buffer[e, 2], buffer[e, 3], buffer[e, 4] = d_a, d_b, d_c
                    buffer[e, 5] = d_op
                    buffer[e, 6], buffer[e, 7], buffer[e, 8] = d_r, d_g, d_b_
                    buffer[e, 9] = d_z
            end = offsets[t_end - 1] + counts[t_end - 1]
            for e in range(base, end):
                n = gauss[e]
                for col in range(10):
                    total[n, col] += buffer[e - base, col]


if njit is not None:
    @njit(inline="always")
    def _edge(d_fixed, lo, hi, q_fixed, q_cross, q_free):
        """Least d^T Q d on a rectangle's edge: one offset fixed at d_fixed, the other in [lo, hi] (Q's diagonal
        entries q_fixed, q_free for them, q_cross off the diagonal)."""
        d = min(max(-q_cross * d_fixed / q_free, lo), hi)
        return q_fixed * d_fixed * d_fixed + 2.0 * q_cross * d_fixed * d + q_free * d * d

    @njit(inline="always")
    def _reaches(m2d, conics, i, limit, x0, x1, y0, y1):
        """Whether Gaussian i's d^T conic d falls to `limit` (alpha 1/255) anywhere in the pixel-centre rectangle
        [x0, x1] x [y0, y1]: 0 when its centre lies inside, else the least over the four edges."""
        mx, my = m2d[i, 0], m2d[i, 1]
        if x0 <= mx <= x1 and y0 <= my <= y1:
            return True
        A, B, C = conics[i, 0], conics[i, 1], conics[i, 2]
        q = min(_edge(x0 - mx, y0 - my, y1 - my, A, B, C), _edge(x1 - mx, y0 - my, y1 - my, A, B, C),
                _edge(y0 - my, x0 - mx, x1 - mx, C, B, A), _edge(y1 - my, x0 - mx, x1 - mx, C, B, A))
        return q <= limit

    @njit(parallel=True, cache=True)
    def _fill(vis, order, x0, x1, y0, y1, tiles_x, n_tiles, m2d, conics, opacities, tile, width, height, ell):
        """Tile lists of the Gaussians `vis` over their tile ranges, each list near to far (`order`), a tile left out
        of a Gaussian's list where its alpha stays below 1/255 at every pixel centre of the tile (exact: the
        compositing would skip it at each of them); each listed Gaussian's ellipse into `ell` (`_ellipse`)."""
        size = (x1 - x0 + 1) * (y1 - y0 + 1)
        start = np.cumsum(size) - size
        keep = np.empty(size.sum(), np.bool_)
        for k in prange(len(vis)):
            i = vis[k]
            limit = _ellipse(conics, opacities, i, ell)
            pos = start[k]
            for ty in range(y0[k], y1[k] + 1):
                py0, py1 = ty * tile + 0.5, min((ty + 1) * tile, height) - 0.5
                for tx in range(x0[k], x1[k] + 1):
                    px0, px1 = tx * tile + 0.5, min((tx + 1) * tile, width) - 0.5
                    keep[pos] = _reaches(m2d, conics, i, limit, px0, px1, py0, py1)
                    pos += 1
        counts = np.zeros(n_tiles, np.int64)
        for k in range(len(vis)):
            pos = start[k]
            for ty in range(y0[k], y1[k] + 1):
                for tx in range(x0[k], x1[k] + 1):
                    if keep[pos]:
                        counts[ty * tiles_x + tx] += 1
                    pos += 1
        offsets = np.cumsum(counts) - counts
        cursor = offsets.copy()
        gauss = np.empty(counts.sum(), np.int32)
        for k in order:                                  # near to far: every tile's list comes out sorted
            pos = start[k]
            for ty in range(y0[k], y1[k] + 1):
                for tx in range(x0[k], x1[k] + 1):
                    if keep[pos]:
                        t = ty * tiles_x + tx
                        gauss[cursor[t]] = vis[k]
                        cursor[t] += 1
                    pos += 1
        return gauss, offsets, counts


if njit is not None:
    # Projection, one Gaussian at a time in chunks of CHUNK per thread; the 3 x 3 products are written out into
    # scratch rows allocated once per chunk (numba's `@` on small arrays allocates and calls BLAS each time).
    CHUNK = 512

    @njit(inline="always")
    def _mul(A, B, out, transpose_a, transpose_b):
        """out = op(A) @ op(B) for 3 x 3 arrays, op transposing when asked."""
        for j in range(3):
            for k in range(3):
                v = 0.0
                for m in range(3):
                    a = A[m, j] if transpose_a else A[j, m]
                    b = B[k, m] if transpose_b else B[m, k]
                    v += a * b
                out[j, k] = v

    @njit(inline="always")
    def _gaussian(means, quats, scales, i, W, t, R, M, WM, S):
        """Camera point (x, y, z) of Gaussian i and its unit quaternion with the norm before clamping (as
        cameras.quat_wxyz_to_rotmat: clamped at 1e-12); fills R (rotation), M = R diag(s), WM = W M and the camera
        covariance S = WM WM^T."""
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        x = W[0, 0] * mx + W[0, 1] * my + W[0, 2] * mz + t[0]
        y = W[1, 0] * mx + W[1, 1] * my + W[1, 2] * mz + t[1]
        z = W[2, 0] * mx + W[2, 1] * my + W[2, 2] * mz + t[2]
        qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
        norm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        n = max(norm, 1e-12)
        w, a, b, c = qw / n, qx / n, qy / n, qz / n
        R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (b * b + c * c), 2 * (a * b - w * c), 2 * (a * c + w * b)
        R[1, 0], R[1, 1], R[1, 2] = 2 * (a * b + w * c), 1 - 2 * (a * a + c * c), 2 * (b * c - w * a)
        R[2, 0], R[2, 1], R[2, 2] = 2 * (a * c - w * b), 2 * (b * c + w * a), 1 - 2 * (a * a + b * b)
        for j in range(3):
            for k in range(3):
                M[j, k] = R[j, k] * scales[i, k]
        _mul(W, M, WM, False, False)
        _mul(WM, WM, S, False, True)
        return x, y, z, w, a, b, c, norm

    @njit(inline="always")
    def _cov2d(S, j00, j02, j11, j12):
        """(a, b, c) of the 2-D covariance J S J^T + 0.3 I, J = [[j00, 0, j02], [0, j11, j12]]."""
        a = j00 * j00 * S[0, 0] + 2 * j00 * j02 * S[0, 2] + j02 * j02 * S[2, 2] + EPS_2D
        b = j00 * j11 * S[0, 1] + j00 * j12 * S[0, 2] + j02 * j11 * S[2, 1] + j02 * j12 * S[2, 2]
        c = j11 * j11 * S[1, 1] + 2 * j11 * j12 * S[1, 2] + j12 * j12 * S[2, 2] + EPS_2D
        return a, b, c

    @njit(parallel=True, cache=True, fastmath=False)
    def _project_forward(means, quats, scales, W, t, fx, fy, cx, cy, width, height, means2d, conics, depths, radii):
        lo_x, hi_x = -(cx / fx + 0.15 * width / fx), (width - cx) / fx + 0.15 * width / fx
        lo_y, hi_y = -(cy / fy + 0.15 * height / fy), (height - cy) / fy + 0.15 * height / fy
        n = len(means)
        for chunk in prange((n + CHUNK - 1) // CHUNK):
            R, M, WM, S = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
            for i in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
                x, y, z = _gaussian(means, quats, scales, i, W, t, R, M, WM, S)[:3]
                depths[i] = z
                valid = z > NEAR
                zs = z if valid else 1.0
                u, v = fx * x / zs + cx, fy * y / zs + cy
                means2d[i, 0], means2d[i, 1] = u, v
                tx, ty = min(max(x / zs, lo_x), hi_x), min(max(y / zs, lo_y), hi_y)
                a, b, c = _cov2d(S, fx / zs, -fx * tx / zs, fy / zs, -fy * ty / zs)
                det = a * c - b * b
                valid = valid and det > 0.0
                if not valid:
                    det = 1.0
                conics[i, 0], conics[i, 1], conics[i, 2] = c / det, -b / det, a / det
                mid = 0.5 * (a + c)
                r = np.ceil(3.0 * np.sqrt(mid + np.sqrt(max(mid * mid - det, 0.1))))
                on_screen = u + r > 0 and u - r < width and v + r > 0 and v - r < height
                radii[i] = int(r) if valid and on_screen else 0

    @njit(parallel=True, cache=True, fastmath=False)
    def _project_backward(means, quats, scales, W, t, fx, fy, cx, cy, width, height, g_means2d, g_conics, g_depths,
                          d_means, d_quats, d_scales, want_view, d_view):
        lo_x, hi_x = -(cx / fx + 0.15 * width / fx), (width - cx) / fx + 0.15 * width / fx
        lo_y, hi_y = -(cy / fy + 0.15 * height / fy), (height - cy) / fy + 0.15 * height / fy
        n = len(means)
        for chunk in prange((n + CHUNK - 1) // CHUNK):
            R, M, WM, S = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
            dS, B, dSw, C, D = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
            for i in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
                x, y, z, w, qx, qy, qz, norm = _gaussian(means, quats, scales, i, W, t, R, M, WM, S)
                z_valid = z > NEAR
                zs = z if z_valid else 1.0
                rx, ry = x / zs, y / zs
                tx, ty = min(max(rx, lo_x), hi_x), min(max(ry, lo_y), hi_y)
                j00, j02, j11, j12 = fx / zs, -fx * tx / zs, fy / zs, -fy * ty / zs
                a, b, c = _cov2d(S, j00, j02, j11, j12)
                det = a * c - b * b
                g0, g1, g2 = g_conics[i, 0], g_conics[i, 1], g_conics[i, 2]
                if z_valid and det > 0.0:      # conic = (c, -b, a) / det
                    d2 = det * det
                    ga = (-c * c * g0 + b * c * g1 - b * b * g2) / d2
                    gb = (2 * b * c * g0 - (det + 2 * b * b) * g1 + 2 * a * b * g2) / d2
                    gc = (-b * b * g0 + a * b * g1 - a * a * g2) / d2
                else:                           # det replaced by 1
                    ga, gb, gc = g2, -g1, g0
                h = 0.5 * gb                    # G = [[ga, h], [h, gc]]: gradient of the symmetric 2-D covariance
                # camera covariance: dS = J^T G J; Jacobian: dJ = 2 G J S
                dS[0, 0], dS[1, 1] = j00 * j00 * ga, j11 * j11 * gc
                dS[0, 1] = dS[1, 0] = j00 * h * j11
                dS[0, 2] = dS[2, 0] = j00 * (ga * j02 + h * j12)
                dS[1, 2] = dS[2, 1] = j11 * (h * j02 + gc * j12)
                dS[2, 2] = ga * j02 * j02 + 2 * h * j02 * j12 + gc * j12 * j12
                r0, r2 = ga * j00, ga * j02 + h * j12        # row 0 of G J: (r0, h j11, r2)
                s0, s2 = h * j00, h * j02 + gc * j12         # row 1: (s0, gc j11, s2)
                dj00 = 2 * (r0 * S[0, 0] + h * j11 * S[1, 0] + r2 * S[2, 0])
                dj02 = 2 * (r0 * S[0, 2] + h * j11 * S[1, 2] + r2 * S[2, 2])
                dj11 = 2 * (s0 * S[0, 1] + gc * j11 * S[1, 1] + s2 * S[2, 1])
                dj12 = 2 * (s0 * S[0, 2] + gc * j11 * S[1, 2] + s2 * S[2, 2])
                # world covariance W^T dS W; M = R diag(s) gets 2 dSw M
                _mul(dS, W, B, False, False)
                _mul(W, B, dSw, True, False)
                _mul(dSw, M, B, False, False)               # B = dSw M (dM = 2 B)
                dR00, dR01, dR02 = 2 * B[0, 0] * scales[i, 0], 2 * B[0, 1] * scales[i, 1], 2 * B[0, 2] * scales[i, 2]
                dR10, dR11, dR12 = 2 * B[1, 0] * scales[i, 0], 2 * B[1, 1] * scales[i, 1], 2 * B[1, 2] * scales[i, 2]
                dR20, dR21, dR22 = 2 * B[2, 0] * scales[i, 0], 2 * B[2, 1] * scales[i, 1], 2 * B[2, 2] * scales[i, 2]
                for k in range(3):
                    d_scales[i, k] = 2 * (R[0, k] * B[0, k] + R[1, k] * B[1, k] + R[2, k] * B[2, k])
                dw = 2 * (-qz * dR01 + qy * dR02 + qz * dR10 - qx * dR12 - qy * dR20 + qx * dR21)
                dx = 2 * (qy * dR01 + qz * dR02 + qy * dR10 - 2 * qx * dR11 - w * dR12 + qz * dR20 + w * dR21
                          - 2 * qx * dR22)
                dy = 2 * (-2 * qy * dR00 + qx * dR01 + w * dR02 + qx * dR10 + qz * dR12 - w * dR20 + qz * dR21
                          - 2 * qy * dR22)
                dz = 2 * (-2 * qz * dR00 - w * dR01 + qx * dR02 + w * dR10 - 2 * qz * dR11 + qy * dR12 + qx * dR20
                          + qy * dR21)
                if norm > 1e-12:                # through q / |q|
                    dot = w * dw + qx * dx + qy * dy + qz * dz
                    d_quats[i, 0], d_quats[i, 1] = (dw - w * dot) / norm, (dx - qx * dot) / norm
                    d_quats[i, 2], d_quats[i, 3] = (dy - qy * dot) / norm, (dz - qz * dot) / norm
                else:
                    d_quats[i, 0], d_quats[i, 1], d_quats[i, 2], d_quats[i, 3] = (dw / 1e-12, dx / 1e-12,
                                                                                 dy / 1e-12, dz / 1e-12)
                # the Jacobian's entries, the clamped x/z and y/z, and the pixel position, back to the camera point
                gu, gv = g_means2d[i, 0], g_means2d[i, 1]
                d_tx = -fx / zs * dj02 if lo_x < rx < hi_x else 0.0
                d_ty = -fy / zs * dj12 if lo_y < ry < hi_y else 0.0
                d_cx = (fx * gu + d_tx) / zs
                d_cy = (fy * gv + d_ty) / zs
                d_zs = (-fx * dj00 + fx * tx * dj02 - fy * dj11 + fy * ty * dj12
                        - (fx * gu + d_tx) * x - (fy * gv + d_ty) * y) / (zs * zs)
                d_cz = g_depths[i] + (d_zs if z_valid else 0.0)
                for k in range(3):
                    d_means[i, k] = W[0, k] * d_cx + W[1, k] * d_cy + W[2, k] * d_cz
                if want_view:       # the camera: point W m + t (d_c m^T, d_c) and covariance W Sw W^T (2 dS W Sw)
                    _mul(dS, WM, C, False, False)
                    _mul(C, M, D, False, True)               # dS W M M^T = dS W Sw
                    for j in range(3):
                        d_c = d_cx if j == 0 else d_cy if j == 1 else d_cz
                        for k in range(3):
                            d_view[chunk, j, k] += d_c * means[i, k] + 2.0 * D[j, k]
                        d_view[chunk, j, 3] += d_c

def bin_tiles(proj, vis, x0, x1, y0, y1, tiles_x: int, tiles_y: int, tile: int, width: int, height: int):
    """Return the tile lists (gauss [M], offsets [T], counts [T]) of the Gaussians `vis` of `proj`
    (rasterize.Projected) with inclusive tile ranges x0..x1, y0..y1 (rasterize.tile_ranges), each tile's list sorted
    near to far, without the tiles of its range where a Gaussian's alpha stays below 1/255; and the listed Gaussians'
    ellipses [N, 5] (`_ellipse`), which bound the pixels compositing visits."""
    order = torch.argsort(proj.depths.detach()[vis], stable=True).numpy()
    arrays = [t.contiguous().numpy() for t in (vis, x0, x1, y0, y1)]
    ell = np.zeros((len(proj.means2d), 5))
    with launching():
        gauss, offsets, counts = _fill(arrays[0], order, *arrays[1:], tiles_x, tiles_x * tiles_y, _np(proj.means2d),
                                       _np(proj.conics), _np(proj.opacities), tile, width, height, ell)
    return torch.from_numpy(gauss), torch.from_numpy(offsets), torch.from_numpy(counts), torch.from_numpy(ell)


def _np(x: torch.Tensor, dtype: torch.dtype = torch.float64) -> np.ndarray:
    """x as a contiguous numpy array of `dtype`: a view, no copy, where it already is one."""
    return x.detach().to(dtype).contiguous().numpy()


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The compositing's arithmetic: float64 for float64 inputs, float32 for every other dtype."""
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def gradient_blocks(counts: np.ndarray, itemsize: int, budget: int | None = None) -> tuple[np.ndarray, int]:
    """(blocks, rows): where each block of consecutive tiles starts (and the tile count at the end), and the most
    list entries one block holds. A block is the tiles whose lists start within one window of `budget` bytes of
    gradient rows (10 values of `itemsize` bytes per entry), so its rows take at most the budget plus the longest
    list's; the blocks depend on the lists alone."""
    budget = GRADIENT_BUDGET_BYTES if budget is None else budget
    window = max(1, budget // (10 * itemsize))
    offsets = np.cumsum(counts) - counts
    starts = np.flatnonzero(np.diff(offsets // window, prepend=-1))
    blocks = np.append(starts, len(counts)).astype(np.int64)
    rows = int(np.add.reduceat(counts, starts).max()) if len(starts) else 0
    return blocks, rows


def tile_order(counts: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """The tiles block by block, each block's longest lists first (threads take tiles one at a time in this order,
    so the long ones do not come last)."""
    block_of = np.repeat(np.arange(len(blocks) - 1), np.diff(blocks))
    return np.lexsort((np.arange(len(counts)), -counts, block_of)).astype(np.int64)


class _Composite(torch.autograd.Function):
    """(means2d, conics, opacities, colors, depths) -> (colour premultiplied by alpha [H, W, 3], alpha [H, W],
    alpha-weighted depth sum [H, W]) over the binned lists `bins` (`bin_tiles`: gauss, offsets, counts, ellipses), in
    float32 (float64 for float64 means2d). The backward's memory past the per-pixel state is one block's gradient rows
    (`gradient_blocks`, GRADIENT_BUDGET_BYTES) and the per-Gaussian sums."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bins, width, height, tile, tiles_x):
        dtype = _compute_dtype(means2d)
        gauss, offsets, counts, ell = (b.contiguous().numpy() for b in bins)
        arrays = [_np(x, dtype) for x in (means2d, conics, opacities, colors, depths)]
        itemsize = arrays[0].itemsize
        blocks, rows = gradient_blocks(counts, itemsize)
        order = tile_order(counts, blocks)
        f = arrays[0].dtype
        k = np.array([1.0, 0.5, ALPHA_MAX, ALPHA_MIN, T_MIN], f)
        xs, ys = np.arange(width, dtype=f) + f.type(0.5), np.arange(height, dtype=f) + f.type(0.5)
        rgb, acc, depth = np.zeros((height, width, 3), f), np.zeros((height, width), f), np.zeros((height, width), f)
        final_t, last = np.ones((height, width), f), np.zeros((height, width), np.int32)
        with launching(), _one_tile_at_a_time():
            _forward(*arrays, gauss, offsets, counts, order, width, height, tile, tiles_x, xs, ys, k, ell, rgb, acc,
                     depth, final_t, last)
        ctx.save_for_backward(means2d, conics, opacities, colors, depths)
        ctx.lists = (gauss, offsets, counts, order, blocks, rows, width, height, tile, tiles_x, xs, ys, k, ell, final_t,
                     last)
        return tuple(torch.from_numpy(x).to(means2d.dtype) for x in (rgb, acc, depth))

    @staticmethod
    def backward(ctx, g_rgb, g_acc, g_depth):
        (gauss, offsets, counts, order, blocks, rows, width, height, tile, tiles_x, xs, ys, k, ell, final_t,
         last) = ctx.lists
        saved = ctx.saved_tensors
        dtype = _compute_dtype(saved[0])
        arrays = [_np(x, dtype) for x in saved]
        gradients = [_np(g, dtype) for g in (g_rgb, g_acc, g_depth)]
        buffer = np.empty((rows, 10), arrays[0].dtype)
        total = np.zeros((len(arrays[0]), 10), arrays[0].dtype)
        with launching(), _one_tile_at_a_time():
            _backward(*arrays, gauss, offsets, counts, order, blocks, width, height, tile, tiles_x, xs, ys, k, ell,
                      final_t, last, *gradients, buffer, total)
        total = torch.from_numpy(total).to(g_rgb.dtype)
        return (total[:, 0:2], total[:, 2:5], total[:, 5], total[:, 6:9], total[:, 9], None, None, None, None, None)


def composite(proj, colors, bins, width: int, height: int, tile: int, tiles_x: int):
    """Return (rgb premultiplied [H, W, 3], alpha [H, W], weighted depth sum [H, W]) of the projected Gaussians `proj`
    (rasterize.Projected) over the tile lists `bins`, differentiable in means2d, conics, opacities, colors, depths."""
    return _Composite.apply(proj.means2d, proj.conics, proj.opacities, colors, proj.depths, bins, width, height,
                            tile, tiles_x)


class _Project(torch.autograd.Function):
    """(means, quats, scales, viewmat) -> (means2d, conics, depths, radii) for intrinsics K: the projection of
    rasterize.project, its gradient written out (d conic -> d 2-D covariance -> Jacobian and camera covariance ->
    world covariance -> R diag(s) -> scales and the normalised quaternion; pixel position and depth -> camera point;
    when viewmat needs one, camera point and camera covariance -> its rotation and translation, summed per chunk)."""

    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, width, height):
        arrays = [_np(x) for x in (means, quats, scales)]
        vm, k = _np(viewmat), _np(K)
        camera = (vm[:3, :3].copy(), vm[:3, 3].copy(), k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)
        n = len(arrays[0])
        means2d, conics, depths, radii = np.zeros((n, 2)), np.zeros((n, 3)), np.zeros(n), np.zeros(n, np.int64)
        with launching():
            _project_forward(*arrays, *camera, means2d, conics, depths, radii)
        ctx.saved = (arrays, camera)
        ctx.mark_non_differentiable(radii_t := torch.from_numpy(radii))
        dtype = means.dtype
        return (*(torch.from_numpy(x).to(dtype) for x in (means2d, conics, depths)), radii_t)

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii):
        arrays, camera = ctx.saved
        n = len(arrays[0])
        d_means, d_quats, d_scales = np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, 3))
        want_view = bool(ctx.needs_input_grad[3])
        d_view = np.zeros(((n + CHUNK - 1) // CHUNK if want_view else 0, 3, 4))
        gradients = _np(g_means2d), _np(g_conics), _np(g_depths)
        with launching():
            _project_backward(*arrays, *camera, *gradients, d_means, d_quats, d_scales, want_view, d_view)
        dtype = g_means2d.dtype
        view = None
        if want_view:
            view = torch.zeros(4, 4, dtype=dtype)
            view[:3] = torch.from_numpy(d_view.sum(0)).to(dtype)
        return (*(torch.from_numpy(x).to(dtype) for x in (d_means, d_quats, d_scales)), view, None, None, None)


def project(means, quats, scales, viewmat, K, width: int, height: int):
    """Return (means2d, conics, depths, radii) as rasterize.project computes them, differentiable in means, quats,
    scales and viewmat (not in K: rasterize_native projects in torch when K needs a gradient)."""
    return _Project.apply(means, quats, scales, viewmat, K, width, height)
