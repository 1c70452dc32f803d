"""Gaussian rasterization with gsplat's conventions: one entry point, CPU tile rasterizers (`native`: compiled
projection, binning and compositing, lift_core/splatting/native.py; `torch`: pure torch), gsplat on CUDA, and a brute-force dense reference
that the tests hold them against.

Conventions (as gsplat's `rasterization`): means [N, 3] world, quats [N, 4] (w, x, y, z, need not be unit), scales
[N, 3] linear, opacities [N] in (0, 1), colors [N, 3], viewmat [4, 4] world-to-camera with OpenCV axes, K [3, 3], pixel
centres at +0.5, the projection's Jacobian evaluated at x/z, y/z clamped to 1.3 x the field of view, a 0.3-pixel
low-pass added to every 2-D covariance. Compositing front to back in camera z order with
gsplat's alpha rules: alpha = min(0.999, opacity * exp(-0.5 d^T conic d)); a Gaussian with alpha < 1/255 is skipped;
compositing stops before the Gaussian that would bring the transmittance to 1e-4 or below. Depth is the expected
z-depth (sum of z * weight / alpha). Gradients come from autograd.
"""

from __future__ import annotations

import fcntl
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from lift_core.splatting.conventions import ALPHA_MAX, ALPHA_MIN, EPS_2D, NEAR, T_MIN
from lift_core.splatting.gaussians import world_covariances

TORCH_TILE = 8                       # tile sides in pixels (RasterSettings.tile_size)
NATIVE_TILE = 16


@dataclass
class RasterSettings:
    """Settings of the CPU tile rasterizers.

    tile_size: pixels per tile side; None: the backend's own. The `torch` backend evaluates every pixel of a tile
        against its whole list, so 8 wastes fewer pixel-Gaussian pairs (0.15 s instead of 0.32 s for the 10k-Gaussian
        128x128 benchmark); the `native` one visits only the pixels each Gaussian's ellipse reaches, so larger tiles
        cost fewer list entries and it takes gsplat's 16 (NATIVE_TILE; docs/performance.md).
    max_elements: bound on pixels x Gaussians evaluated at once (memory ~ 40 bytes each with autograd).
    saturation_pass_from: when a tile's list is at least this long, a first pass without gradients finds, per tile,
        where every pixel's transmittance has fallen to 1e-4, and the lists are cut there (exact: what follows has zero
        weight); trained, opaque scenes have long lists and saturate early. 0 turns the pass off.
    """

    tile_size: int | None = None
    max_elements: int = 1 << 23
    saturation_pass_from: int = 48


@dataclass
class Projected:
    """Per-Gaussian screen-space quantities; `means2d` keeps its gradient for densification."""

    means2d: torch.Tensor   # [N, 2] pixels
    conics: torch.Tensor    # [N, 3] (a, b, c) of the inverse 2-D covariance [[a, b], [b, c]]
    depths: torch.Tensor    # [N] camera z
    radii: torch.Tensor     # [N] int, 0 = culled
    opacities: torch.Tensor  # [N]


@dataclass
class RenderOutput:
    rgb: torch.Tensor       # [H, W, 3]
    alpha: torch.Tensor     # [H, W]
    depth: torch.Tensor     # [H, W] expected z-depth (0 where alpha = 0)
    info: Projected


def project(means, quats, scales, opacities, viewmat, K, width: int, height: int) -> Projected:
    """Project Gaussians into the camera (EWA splatting with gsplat's 0.3 px low-pass)."""
    R_w2c, t_w2c = viewmat[:3, :3], viewmat[:3, 3]
    cam = means @ R_w2c.T + t_w2c
    x, y, z = cam.unbind(-1)
    valid = z > NEAR
    zs = torch.where(valid, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    cov_world = world_covariances(quats, scales)
    cov_cam = R_w2c @ cov_world @ R_w2c.T
    # gsplat's Jacobian clamp: x/z and y/z limited to the image plus 30 % of the half field of view on each side, so
    # a Gaussian close to the camera plane but far outside the view does not blow up to cover the image.
    lim_x = 0.3 * 0.5 * width / fx
    lim_y = 0.3 * 0.5 * height / fy
    tx = torch.minimum(torch.maximum(x / zs, -(cx / fx + lim_x)), (width - cx) / fx + lim_x)
    ty = torch.minimum(torch.maximum(y / zs, -(cy / fy + lim_y)), (height - cy) / fy + lim_y)
    J = torch.zeros(len(means), 2, 3, dtype=means.dtype)
    J[:, 0, 0] = fx / zs
    J[:, 0, 2] = -fx * tx / zs
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * ty / zs
    cov2d = J @ cov_cam @ J.transpose(1, 2)
    a = cov2d[:, 0, 0] + EPS_2D
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + EPS_2D
    det = a * c - b * b
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], -1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
    radii = torch.ceil(3.0 * torch.sqrt(lam)).detach()
    on_screen = ((means2d[:, 0] + radii > 0) & (means2d[:, 0] - radii < width)
                 & (means2d[:, 1] + radii > 0) & (means2d[:, 1] - radii < height)).detach()
    radii = torch.where(valid & on_screen, radii, torch.zeros_like(radii)).long()
    return Projected(means2d, conics, z, radii, opacities)


def _composite(alpha: torch.Tensor, colors: torch.Tensor, depths: torch.Tensor, background: torch.Tensor):
    """Front-to-back compositing of alpha [..., P, L] (sorted near to far) with colors [..., L, 3], depths [..., L].

    One cumulative product: T after each Gaussian; the transmittance before it is that divided by (1 - alpha), which
    never divides by zero since alpha <= 0.999; the accumulated alpha is the sum of the weights (telescoping).
    """
    alpha = torch.where(alpha >= ALPHA_MIN, alpha.clamp(max=ALPHA_MAX), torch.zeros_like(alpha))
    next_T = torch.cumprod(1.0 - alpha, dim=-1)
    weight = torch.where(next_T > T_MIN, alpha * next_T / (1.0 - alpha), torch.zeros_like(alpha))
    acc = weight.sum(-1)
    rgb = torch.einsum("...pl,...lc->...pc", weight, colors) + (1.0 - acc)[..., None] * background
    depth = torch.einsum("...pl,...l->...p", weight, depths)
    depth = torch.where(acc > 0, depth / acc.clamp_min(1e-10), torch.zeros_like(depth))
    return rgb, acc, depth


def _gaussian_alpha(pix: torch.Tensor, means2d, conics, opacities):
    """alpha [..., P, L] of Gaussians [..., L] at pixels pix [P, 2] (or [..., P, 2])."""
    d = pix[..., :, None, :] - means2d[..., None, :, :]
    power = -0.5 * (conics[..., None, :, 0] * d[..., 0] ** 2 + conics[..., None, :, 2] * d[..., 1] ** 2) \
        - conics[..., None, :, 1] * d[..., 0] * d[..., 1]
    return torch.where(power <= 0, opacities[..., None, :] * torch.exp(power), torch.zeros_like(power))


def _tile_alpha(local_pix: torch.Tensor, means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor):
    """alpha [B, P, L] at a tile's pixels local_pix [P, 2] (tile coordinates) of Gaussians means2d [B, L, 2] (relative to
    each tile's origin), conics [B, L, 3], opacities [B, L].

    The exponent -0.5 d^T conic d is a quadratic in the pixel coordinates, so it is one batched matrix product of the
    pixels' monomials (x^2, xy, y^2, x, y, 1) with per-Gaussian coefficients. Tile-local coordinates keep the
    monomials small (<= 256 for 16-pixel tiles), so float32 loses nothing to cancellation.
    """
    a, b, c = conics.unbind(-1)
    mx, my = means2d.unbind(-1)
    coeffs = torch.stack([-0.5 * a, -b, -0.5 * c, a * mx + b * my, c * my + b * mx,
                          -0.5 * (a * mx * mx + c * my * my) - b * mx * my], dim=1)        # [B, 6, L]
    x, y = local_pix.unbind(-1)
    monomials = torch.stack([x * x, x * y, y * y, x, y, torch.ones_like(x)], -1)          # [P, 6]
    power = torch.matmul(monomials, coeffs)                                                # [B, P, L]
    return torch.where(power <= 0, opacities[:, None, :] * torch.exp(power.clamp(max=0)), torch.zeros_like(power))


def rasterize_dense(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                    background=None) -> RenderOutput:
    """Brute-force reference: every Gaussian at every pixel (O(N H W) memory); for tests and tiny scenes."""
    background = torch.zeros(3, dtype=means.dtype) if background is None else background
    proj = project(means, quats, scales, opacities, viewmat, K, width, height)
    keep = proj.radii > 0
    order = torch.argsort(proj.depths[keep])
    idx = torch.nonzero(keep)[:, 0][order]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=means.dtype), torch.arange(width, dtype=means.dtype),
                            indexing="ij")
    pix = torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5
    alpha = _gaussian_alpha(pix, proj.means2d[idx], proj.conics[idx], proj.opacities[idx])
    rgb, acc, depth = _composite(alpha, colors[idx], proj.depths[idx], background)
    return RenderOutput(rgb.reshape(height, width, 3), acc.reshape(height, width), depth.reshape(height, width), proj)


def _tile_batches(per_tile: torch.Tensor, pixels: int, max_elements: int):
    """Yield batches of tile ids in increasing list length, each under the element budget (its last tile sets the
    padded length)."""
    by_len = torch.argsort(per_tile)
    lengths = per_tile[by_len].tolist()
    i, n = 0, len(lengths)
    while i < n:
        j = i + 1
        while j < n and (j - i + 1) * pixels * max(lengths[j], 1) <= max_elements:
            j += 1
        yield by_len[i:j]
        i = j


def tile_ranges(proj: Projected, width: int, height: int, ts: int):
    """Return (vis [G] the Gaussians that can reach alpha 1/255 on screen, their tile ranges x0, x1, y0, y1 [G]
    (inclusive), tiles_x, tiles_y)."""
    tiles_x, tiles_y = (width + ts - 1) // ts, (height + ts - 1) // ts
    with torch.no_grad():
        # Bin by where alpha can reach 1/255 at all: sqrt(2 ln(255 opacity)) sigmas (< 3 for opacity < 0.35), a
        # conservative bound since radii >= 3 sigma; Gaussians that can never reach 1/255 are dropped.
        reach = torch.sqrt(2.0 * torch.log((255.0 * proj.opacities.detach()).clamp(min=1.0))) / 3.0
        vis = torch.nonzero((proj.radii > 0) & (reach > 0))[:, 0]
        m2d, r = proj.means2d.detach()[vis], proj.radii[vis].to(proj.means2d.dtype) * reach[vis].clamp(max=1.0)
        x0 = ((m2d[:, 0] - r) / ts).floor().clamp(0, tiles_x - 1).long()
        x1 = ((m2d[:, 0] + r) / ts).floor().clamp(0, tiles_x - 1).long()
        y0 = ((m2d[:, 1] - r) / ts).floor().clamp(0, tiles_y - 1).long()
        y1 = ((m2d[:, 1] + r) / ts).floor().clamp(0, tiles_y - 1).long()
    return vis, x0, x1, y0, y1, tiles_x, tiles_y


def bin_tiles(proj: Projected, width: int, height: int, ts: int):
    """Return (gauss [M], offsets [T], per_tile [T], tiles_x, tiles_y): every (tile, Gaussian) pair whose reach touches
    the tile, sorted by tile and then depth; tile t's list is gauss[offsets[t]:offsets[t] + per_tile[t]]."""
    vis, x0, x1, y0, y1, tiles_x, tiles_y = tile_ranges(proj, width, height, ts)
    with torch.no_grad():
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        counts = nx * ny
        gauss = torch.repeat_interleave(vis, counts)
        start = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
        local = torch.arange(len(gauss)) - start
        nx_rep = torch.repeat_interleave(nx, counts)
        tx = torch.repeat_interleave(x0, counts) + local % nx_rep
        ty = torch.repeat_interleave(y0, counts) + local // nx_rep
        tile = ty * tiles_x + tx
        # sort by tile, then depth: depth rank within [0, 1) added to the tile id keeps one sort
        depth_rank = torch.argsort(torch.argsort(proj.depths.detach()[gauss])).to(torch.float64) / max(len(gauss), 1)
        order = torch.argsort(tile.to(torch.float64) + depth_rank)
        tile, gauss = tile[order], gauss[order]
        per_tile = torch.bincount(tile, minlength=tiles_x * tiles_y)
        offsets = torch.cumsum(per_tile, 0) - per_tile
    return gauss, offsets, per_tile, tiles_x, tiles_y


def rasterize_tiles(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                    background=None, settings: RasterSettings | None = None) -> RenderOutput:
    """CPU tile rasterizer: Gaussians binned to the tiles their 1/255 alpha radius touches, sorted by depth per tile,
    tiles evaluated in batches padded to their longest list (memory bounded by `settings.max_elements`)."""
    settings = settings or RasterSettings()
    background = torch.zeros(3, dtype=means.dtype) if background is None else background
    ts = settings.tile_size or TORCH_TILE
    proj = project(means, quats, scales, opacities, viewmat, K, width, height)
    gauss, offsets, per_tile, tiles_x, tiles_y = bin_tiles(proj, width, height, ts)
    py, px = torch.meshgrid(torch.arange(ts, dtype=means.dtype), torch.arange(ts, dtype=means.dtype), indexing="ij")
    local_pix = torch.stack([px, py], -1).reshape(-1, 2) + 0.5
    tile_ids = torch.arange(tiles_x * tiles_y)
    origin = torch.stack([(tile_ids % tiles_x) * ts, (tile_ids // tiles_x) * ts], -1).to(means.dtype)
    def gather(batch):
        """Gaussian ids [B, L] of a batch of tiles (padded) and their opacities, 0 in the padding."""
        slot = torch.arange(int(per_tile[batch].max()))
        take = offsets[batch][:, None] + slot[None]
        present = slot[None] < per_tile[batch][:, None]
        g = gauss[take.clamp(max=max(len(gauss) - 1, 0))]
        return g, torch.where(present, proj.opacities[g], torch.zeros_like(proj.opacities[g]))

    if settings.saturation_pass_from and len(gauss) and int(per_tile.max()) >= settings.saturation_pass_from:
        with torch.no_grad():
            for batch in _tile_batches(per_tile, ts * ts, settings.max_elements):
                if int(per_tile[batch].max()) == 0:
                    continue
                g, op = gather(batch)
                alpha = _tile_alpha(local_pix, proj.means2d[g] - origin[batch][:, None, :], proj.conics[g], op)
                alpha = torch.where(alpha >= ALPHA_MIN, alpha.clamp(max=ALPHA_MAX), torch.zeros_like(alpha))
                done = (torch.cumprod(1.0 - alpha, dim=-1) <= T_MIN).all(dim=1)          # [B, L], monotone in L
                first = torch.where(done.any(-1), done.to(torch.int8).argmax(-1), per_tile[batch])
                per_tile[batch] = torch.minimum(per_tile[batch], first)
    rgb_parts, acc_parts, depth_parts, id_parts = [], [], [], []
    for batch in _tile_batches(per_tile, ts * ts, settings.max_elements):
        B = len(batch)
        if int(per_tile[batch].max()) == 0:
            rgb_b = background.expand(B, ts * ts, 3)
            acc_b = torch.zeros(B, ts * ts, dtype=means.dtype)
            depth_b = torch.zeros(B, ts * ts, dtype=means.dtype)
        else:
            g, op = gather(batch)
            alpha = _tile_alpha(local_pix, proj.means2d[g] - origin[batch][:, None, :], proj.conics[g], op)
            rgb_b, acc_b, depth_b = _composite(alpha, colors[g], proj.depths[g], background)
        rgb_parts.append(rgb_b)
        acc_parts.append(acc_b)
        depth_parts.append(depth_b)
        id_parts.append(batch)
    ids = torch.cat(id_parts)
    inverse = torch.empty_like(ids)
    inverse[ids] = torch.arange(len(ids))
    rgb = torch.cat(rgb_parts)[inverse]
    acc = torch.cat(acc_parts)[inverse]
    depth = torch.cat(depth_parts)[inverse]

    def untile(x):
        x = x.reshape(tiles_y, tiles_x, ts, ts, *x.shape[2:]).transpose(1, 2)
        return x.reshape(tiles_y * ts, tiles_x * ts, *x.shape[4:])[:height, :width]

    return RenderOutput(untile(rgb), untile(acc), untile(depth), proj)


def rasterize_native(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                     background=None, settings: RasterSettings | None = None) -> RenderOutput:
    """The tile rasterizer with compiled projection, binning, compositing and their gradients, the camera pose's too
    (lift_core.splatting.native; needs numba); the projection is torch's when K needs a gradient. The first call of
    a process readies the kernels (`prepare_native`)."""
    if not _PREPARED_DONE:
        prepare_native()
    return _rasterize_native(means, quats, scales, opacities, colors, viewmat, K, width, height, background, settings)


def _rasterize_native(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                      background=None, settings: RasterSettings | None = None) -> RenderOutput:
    from lift_core.splatting import native

    ts = (settings or RasterSettings()).tile_size or NATIVE_TILE
    background = torch.zeros(3, dtype=means.dtype) if background is None else background
    if K.requires_grad:                                   # the compiled projection has no gradient in K
        proj = project(means, quats, scales, opacities, viewmat, K, width, height)
    else:
        proj = Projected(*native.project(means, quats, scales, viewmat, K, width, height), opacities)
    vis, x0, x1, y0, y1, tiles_x, tiles_y = tile_ranges(proj, width, height, ts)
    bins = native.bin_tiles(proj, vis, x0, x1, y0, y1, tiles_x, tiles_y, ts, width, height)
    premult, acc, depth_sum = native.composite(proj, colors, bins, width, height, ts, tiles_x)
    rgb = premult + (1.0 - acc)[..., None] * background
    depth = torch.where(acc > 0, depth_sum / acc.clamp_min(1e-10), torch.zeros_like(depth_sum))
    return RenderOutput(rgb, acc, depth, proj)


def resolve_backend(name: str) -> str:
    """Return the CPU rasterizer `name` ("auto", "native", "torch") stands for: auto is native when numba imports,
    else torch (with one warning); native without numba is an error naming the fix."""
    from lift_core.splatting import native

    if name == "native" and not native.available():
        raise RuntimeError("training.rasterizer is 'native' but numba is not installed: pip install numba, or set "
                           "training.rasterizer to auto or torch")
    if name == "auto":
        if native.available():
            return "native"
        global _WARNED
        if not _WARNED:
            warnings.warn("numba is not installed: the CPU rasterizer falls back to the slower torch backend "
                          "(pip install numba)", stacklevel=2)
            _WARNED = True
        return "torch"
    return name


_WARNED = False
_PREPARED = threading.Lock()        # held while prepare_native runs; _PREPARED_DONE once it has
_PREPARED_DONE = False


def prepare_native() -> float | None:
    """Make the native kernels ready in this process, once, by rendering two Gaussians in float32 and in float64 (the
    compositing kernels compile for each), taking their gradients and finding a few points' nearest neighbours:
    numba loads each kernel from its cache (`native.cache_dir()`) or, where the cache holds none for this numba,
    Python and CPU, compiles it. Processes that share the cache take turns (a lock file there): when several start
    at once on a fresh install, one compiles and the others wait and load what it wrote, instead of each compiling
    the same kernels. Return the seconds that took when a kernel was compiled; None when all came from the cache, on
    every later call (callers meanwhile wait for the first) and without numba."""
    from lift_core.splatting import native
    from lift_core.splatting.gaussians import knn_compiled_here, knn_mean_distance

    global _PREPARED_DONE
    if not native.available():
        return None
    with _PREPARED:
        if _PREPARED_DONE:
            return None
        started = time.perf_counter()
        with _cache_turn(native.cache_dir()), torch.enable_grad():      # a first render may be a no_grad one
            for dtype in (torch.float32, torch.float64):                # compositing compiles once for each
                f = {"dtype": dtype}
                viewmat = torch.eye(4, **f, requires_grad=True)        # the camera's gradient has a kernel of its own
                means = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 3.0]], **f, requires_grad=True)
                K = torch.tensor([[8.0, 0.0, 8.0], [0.0, 8.0, 8.0], [0.0, 0.0, 1.0]], **f)
                out = _rasterize_native(means, torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, **f),
                                        torch.full((2, 3), 0.1, **f), torch.full((2,), 0.9, **f),
                                        torch.full((2, 3), 0.5, **f), viewmat, K, 16, 16)
                (out.rgb.sum() + out.depth.sum()).backward()
            knn_mean_distance(torch.rand(8, 3, generator=torch.Generator().manual_seed(0)))
        _PREPARED_DONE = True
        return time.perf_counter() - started if native.compiled_here() or knn_compiled_here() else None


@contextmanager
def _cache_turn(folder: str | None):
    """Hold an exclusive lock on `<folder>/prepare.lock` (POSIX advisory: other processes wait); nothing where the
    folder cannot hold the file (numba then compiles without a shared cache anyway)."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
        handle = open(Path(folder) / "prepare.lock", "a")
    except (OSError, TypeError):
        yield
        return
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int,
                     background=None) -> RenderOutput:
    """The same rendering by gsplat's CUDA `rasterization` (the `cuda` extra, gsplat 1.5.3; tensors on a CUDA device).

    gsplat renders colour premultiplied by alpha and the expected depth ("RGB+ED"); the background is composited here
    as in the torch backend. Its radii are per axis from 1.5 on: the larger is kept. Held against the torch backend by
    tests/gpu/compare_rasterizers.py on a GPU.
    """
    try:
        import gsplat
    except ImportError as exc:
        raise RuntimeError("the gsplat rasterizer needs pip install -e '.[cuda]' (gsplat 1.5.3) and a CUDA GPU; "
                           "use backend 'torch' on a CPU") from exc
    render, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmat[None], K[None], width, height, near_plane=NEAR,
        eps2d=EPS_2D, packed=False, render_mode="RGB+ED", rasterize_mode="classic")
    alpha = alphas[0, ..., 0]
    rgb = render[0, ..., :3]
    if background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background
    radii = meta["radii"][0]
    if radii.ndim == 2:
        radii = radii.max(dim=-1).values
    proj = Projected(meta["means2d"][0], meta["conics"][0], meta["depths"][0], radii, opacities)
    return RenderOutput(rgb, alpha, render[0, ..., 3], proj)


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width: int, height: int, background=None,
              backend: str = "auto", settings: RasterSettings | None = None) -> RenderOutput:
    """Render Gaussians (see module docstring); backend "native" (compiled CPU tiles), "torch" (CPU tiles), "auto"
    (native when numba imports, else torch), "gsplat" (CUDA) or "dense" (reference)."""
    if backend == "auto":
        backend = "gsplat" if means.is_cuda else resolve_backend(backend)
    if backend == "native":
        return rasterize_native(means, quats, scales, opacities, colors, viewmat, K, width, height, background, settings)
    if backend == "gsplat":
        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, background)
    if backend == "dense":
        return rasterize_dense(means, quats, scales, opacities, colors, viewmat, K, width, height, background)
    if backend == "torch":
        return rasterize_tiles(means, quats, scales, opacities, colors, viewmat, K, width, height, background, settings)
    raise ValueError(f"unknown rasterizer backend {backend!r}; allowed: native, torch, gsplat, dense")
