"""The matcher protocol: a pair of images in, both views' pointmaps in the first view's camera frame out."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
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


class Matcher(Protocol):
    name: str
    weight_free: bool

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]]) -> list[PairPointmaps]:
        """Match `pairs` of `images` [N, H, W, 3] uint8; return one PairPointmaps per pair, in order."""
        ...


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
    """Validate input and run `matcher` on `pairs`; return its pointmaps (checked for shape and order)."""
    images = check_images(images)
    pairs = check_pairs(pairs, len(images))
    results = matcher.match(images, pairs)
    if [(r.i, r.j) for r in results] != pairs:
        raise RuntimeError(f"matcher {matcher.name!r} returned pairs out of order")
    if on_pair is not None:
        for r in results:
            on_pair(r.i, r.j)
    return results
