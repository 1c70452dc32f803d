"""`oracle` matcher (a test double): exact pointmaps from known depth and poses, with optional noise and a random scale
per pair or per chunk."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

from lift_core.cameras import c2w_to_w2c, pixel_rays, scale_intrinsics
from lift_core.matching.base import PairPointmaps, ViewChunk


class OracleMatcher:
    """Pointmaps of views with true `depth` [N, H, W], `c2w` [N, 4, 4] and `K` [3, 3], at `size` (w, h).

    Each pair is divided by a random scale (as learned matchers return pairs at their own scale) and each point gets
    isotropic 3-D Gaussian noise of std `noise` times its depth. As a multi-view matcher (`match_chunks`) it returns
    each chunk in its first view's camera frame at a random scale, as VGGT does.
    """

    name = "oracle"
    weight_free = True

    def __init__(self, depth, c2w, K, size: tuple[int, int], noise: float = 0.0, seed: int = 0):
        self.depth = np.asarray(depth, dtype=np.float32)
        self.c2w = np.asarray(c2w, dtype=np.float64)
        H, W = self.depth.shape[1:]
        self.size = size
        self.K = scale_intrinsics(K, (W, H), size)
        self.noise = noise
        self.seed = seed

    def _points_cam(self, v: int, rng) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        d = cv2.resize(self.depth[v], (w, h), interpolation=cv2.INTER_NEAREST)
        pts = pixel_rays(self.K, w, h) * d[..., None]
        if self.noise > 0:
            pts = pts + self.noise * d[..., None] * rng.normal(size=pts.shape)
        return pts, (d > 0).astype(np.float32)

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]],
              on_pair: Callable[[int, int], None] | None = None) -> list[PairPointmaps]:
        out = []
        for i, j in pairs:
            rng = np.random.default_rng([self.seed, i, j])
            scale = float(np.exp(rng.uniform(-1.0, 1.0)))
            pi, ci = self._points_cam(i, rng)
            pj, cj = self._points_cam(j, rng)
            j_to_i = c2w_to_w2c(self.c2w[i]) @ self.c2w[j]
            pj_in_i = pj @ j_to_i[:3, :3].T + j_to_i[:3, 3]
            out.append(PairPointmaps(i, j, (pi / scale).astype(np.float32), (pj_in_i / scale).astype(np.float32), ci, cj))
            if on_pair is not None:
                on_pair(i, j)
        return out

    def match_chunks(self, images: np.ndarray, chunks: Sequence[Sequence[int]],
                     on_chunk: Callable[[int, int], None] | None = None) -> list[ViewChunk]:
        out = []
        for k, frames in enumerate(chunks):
            rng = np.random.default_rng([self.seed, k, len(frames)])
            scale = float(np.exp(rng.uniform(-1.0, 1.0)))
            to_chunk = c2w_to_w2c(self.c2w[frames[0]])
            c2w = np.einsum("ij,njk->nik", to_chunk, self.c2w[list(frames)])
            c2w[:, :3, 3] /= scale
            maps = [self._points_cam(v, rng) for v in frames]
            pts = np.stack([m[0] for m in maps]) / scale
            out.append(ViewChunk(np.asarray(frames), c2w, pts.astype(np.float32),
                                 np.stack([m[1] for m in maps]).astype(np.float32)))
            if on_chunk is not None:
                on_chunk(k + 1, len(chunks))
        return out
