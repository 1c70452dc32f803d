"""The matcher protocols: a pair of images in, both views' pointmaps in the first view's camera frame out
(`Matcher`); or a chunk of frames in, every frame's camera and pointmap in the chunk's frame out
(`MultiViewMatcher`). Also the helpers the learned matchers share: their confidence mapping and the sampling of a
network's (possibly cropped) output onto a pointmap grid over the whole image."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np


class MatchingError(ValueError):
    """Input to matching is wrong (missing frames, mixed sizes, ...); the message says what and how to fix it."""


@dataclass(frozen=True)
class PairPointmaps:
    """One matched pair (i, j), at the matcher's pointmap resolution h x w.

    pts_i: [h, w, 3] float32, view i's pixels as 3-D points in view i's camera frame (OpenCV axes).
    pts_j_in_i: [h, w, 3] float32, view j's pixels as 3-D points in view i's camera frame.
    conf_i, conf_j: [h, w] float32 >= 0, confidence of each point (0 = unusable).
    The pair's scale is arbitrary: alignment estimates one scale per pair.
    """

    i: int
    j: int
    pts_i: np.ndarray
    pts_j_in_i: np.ndarray
    conf_i: np.ndarray
    conf_j: np.ndarray


@dataclass(frozen=True)
class ViewChunk:
    """One forward pass of a multi-view matcher over the views `frames`, at the pointmap resolution h x w.

    frames: [n] int view indices, in the order the network saw them.
    c2w: [n, 4, 4] float64 OpenCV camera-to-chunk poses; the chunk's frame and scale are the network's own (VGGT's is
      its first frame's camera).
    pts: [n, h, w, 3] float32, each view's pixels as 3-D points in its own camera frame, at the chunk's scale.
    conf: [n, h, w] float32 >= 0 (0 = unusable).
    """

    frames: np.ndarray
    c2w: np.ndarray
    pts: np.ndarray
    conf: np.ndarray


class Matcher(Protocol):
    name: str
    weight_free: bool

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]],
              on_pair: Callable[[int, int], None] | None = None) -> list[PairPointmaps]:
        """Match `pairs` of `images` [N, H, W, 3] uint8; return one PairPointmaps per pair, in order. `on_pair(i, j)`
        follows the network (or flow) work of each pair (progress; it may raise to stop)."""
        ...


class MultiViewMatcher(Protocol):
    name: str
    weight_free: bool

    def match_chunks(self, images: np.ndarray, chunks: Sequence[Sequence[int]],
                     on_chunk: Callable[[int, int], None] | None = None) -> list[ViewChunk]:
        """Run one forward pass per chunk of view indices of `images` [N, H, W, 3] uint8; return one ViewChunk per
        chunk, in order. `on_chunk(done, total)` is called after each pass."""
        ...


# --- learned matchers' confidence and output grids ------------------------------------------------------------------

MIN_CONF_RAW = 3.0   # upstream's min_conf_thr on the raw confidence (dust3r / mast3r demos, LiftImage3D)


def default_min_conf() -> float:
    """Return the confidence threshold in the learned matchers' space (log of the raw value) equal to upstream's 3."""
    return math.log(MIN_CONF_RAW)


def log_confidence(raw: np.ndarray, min_conf: float) -> np.ndarray:
    """Return a raw confidence `1 + exp(x)` (MASt3R's and VGGT's `expp1` activation, >= 1) as log(raw), 0 where that
    is at or below `min_conf`: the log space is the one dust3r's global optimiser weights points in."""
    conf = np.log(np.maximum(raw, 1.0)).astype(np.float32)
    return np.where(conf > min_conf, conf, 0.0).astype(np.float32)


def sample_on_grid(values: np.ndarray, scale: tuple[float, float], corner: tuple[int, int], image_hw: tuple[int, int],
                   grid_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Return (the network's map `values` [h, w, ...] sampled (nearest) at the centres of a grid_wh pointmap grid over
    the whole image, [gh, gw, ...]; inside [gh, gw] bool: the grid pixels that fall in the network's crop).

    The network saw the image resized by `scale` (W' / W, H' / H) and cropped at `corner` (x0, y0) of the resized
    image; pixel centres sit at integer + 0.5 in both."""
    H, W = image_hw
    gw, gh = grid_wh
    h, w = values.shape[:2]
    x = (np.arange(gw) + 0.5) * W / gw * scale[0] - 0.5 - corner[0]      # network pixel coordinates
    y = (np.arange(gh) + 0.5) * H / gh * scale[1] - 0.5 - corner[1]
    col, row = np.floor(x + 0.5).astype(int), np.floor(y + 0.5).astype(int)
    inside = ((row >= 0) & (row < h))[:, None] & ((col >= 0) & (col < w))[None, :]
    sampled = values[np.clip(row, 0, h - 1)][:, np.clip(col, 0, w - 1)]
    return sampled, inside


def checkpoint_path(settings, model: str, install_hint: str) -> Path:
    """Return `settings.checkpoint` as a path that exists; raise MatchingError naming `model` and the fix otherwise."""
    if not settings.checkpoint:
        raise MatchingError("matching.checkpoint is not set; " + install_hint)
    path = Path(settings.checkpoint).expanduser()
    if not path.exists():
        raise MatchingError(f"{model} checkpoint {path} does not exist; put the checkpoint there or change "
                            "matching.checkpoint")
    return path


def pointmap_grid(image_hw: tuple[int, int], pointmap_size: int) -> tuple[int, int]:
    """Return the (w, h) pointmap grid whose long side is `pointmap_size` for images of size `image_hw` (H, W)."""
    H, W = image_hw
    s = pointmap_size / max(H, W)
    return max(1, round(W * s)), max(1, round(H * s))


# --- input checks and running -----------------------------------------------------------------------------------------

def check_images(images) -> np.ndarray:
    """Return images as one [N, H, W, 3] uint8 array; raise MatchingError for mixed sizes or wrong types."""
    if isinstance(images, np.ndarray):
        arr = images
    else:
        shapes = {np.asarray(im).shape for im in images}
        if len(shapes) > 1:
            raise MatchingError(f"images have different sizes {sorted(shapes)}; resize them to one size before matching")
        arr = np.stack([np.asarray(im) for im in images])
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise MatchingError(f"images must be [N, H, W, 3] uint8 RGB, got {arr.shape} {arr.dtype}")
    return arr


def check_pairs(pairs: Sequence[tuple[int, int]], num_images: int) -> list[tuple[int, int]]:
    """Return pairs as int tuples; raise MatchingError if one names a frame that does not exist or pairs a frame with itself."""
    out = []
    for i, j in pairs:
        i, j = int(i), int(j)
        if not (0 <= i < num_images and 0 <= j < num_images):
            raise MatchingError(f"pair ({i}, {j}) names a frame outside 0..{num_images - 1}; there are {num_images} frames")
        if i == j:
            raise MatchingError(f"pair ({i}, {j}) pairs a frame with itself")
        out.append((i, j))
    return out


def run_matcher(matcher: Matcher, images, pairs, on_pair: Callable[[int, int], None] | None = None) -> list[PairPointmaps]:
    """Validate input and run `matcher` on `pairs` (`on_pair(i, j)` after each); return its pointmaps (checked for
    shape and order)."""
    images = check_images(images)
    pairs = check_pairs(pairs, len(images))
    results = matcher.match(images, pairs, on_pair=on_pair)
    if [(r.i, r.j) for r in results] != pairs:
        raise RuntimeError(f"matcher {matcher.name!r} returned pairs out of order")
    return results


def check_chunks(chunks: Sequence[Sequence[int]], num_images: int) -> list[list[int]]:
    """Return chunks as lists of ints; raise MatchingError if one is empty, repeats a view or names a missing one, or
    if together they leave a view out."""
    out = [[int(v) for v in chunk] for chunk in chunks]
    for k, chunk in enumerate(out):
        if not chunk or len(set(chunk)) != len(chunk):
            raise MatchingError(f"chunk {k} {chunk[:8]} is empty or names a view twice")
        bad = [v for v in chunk if not 0 <= v < num_images]
        if bad:
            raise MatchingError(f"chunk {k} names view {bad[0]} outside 0..{num_images - 1}")
    missing = sorted(set(range(num_images)) - {v for chunk in out for v in chunk})
    if missing:
        raise MatchingError(f"views {missing[:8]} are in no chunk; every view must be registered")
    return out


def run_multiview_matcher(matcher: MultiViewMatcher, images, chunks,
                          on_chunk: Callable[[int, int], None] | None = None) -> list[ViewChunk]:
    """Validate input and run `matcher` on `chunks`; return its ViewChunks (checked for order and shape)."""
    images = check_images(images)
    chunks = check_chunks(chunks, len(images))
    results = matcher.match_chunks(images, chunks, on_chunk)
    if [list(r.frames) for r in results] != chunks:
        raise RuntimeError(f"matcher {matcher.name!r} returned chunks out of order")
    for r in results:
        n = len(r.frames)
        if r.c2w.shape != (n, 4, 4) or r.pts.shape[:1] != (n,) or r.pts.shape[:3] != r.conf.shape:
            raise RuntimeError(f"matcher {matcher.name!r} returned a chunk of {n} views with c2w {r.c2w.shape}, "
                               f"pts {r.pts.shape}, conf {r.conf.shape}")
    return results
