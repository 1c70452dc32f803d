"""Pair graphs named by a short string, parsed here and nowhere else (as in DUSt3R's scene graphs), and the
overlapping frame chunks a multi-view matcher is run on.

- `chain`: each view with its predecessor on its trajectory (the paper): views - 1 pairs.
- `star`: every view with the input view 0 (what the published LiftImage3D code does).
- `window-K`: each view with its K nearest ancestors on its trajectory (for a single chain: |i - j| <= K).
- `complete`: every pair of views.

A graph is built from `predecessor` [V] (the plan's tree, -1 at the input view); a dataset read as one chain in file
order has predecessor[i] = i - 1. Pairs are (i, j) with i the earlier view (its frame is the pair's frame); a
symmetrized graph adds each pair reversed.
"""

from __future__ import annotations

import re

import numpy as np

from lift_core.config import PAIR_GRAPH_PATTERN


def chain_predecessor(num_views: int) -> np.ndarray:
    """Return the predecessor array of views taken in order as one chain."""
    return np.arange(num_views) - 1


def pair_graph(name: str, predecessor: np.ndarray, symmetrize: bool = False) -> list[tuple[int, int]]:
    """Return the pairs (i, j), i before j on the trajectory or in index order, of the graph `name`; with
    `symmetrize`, followed by every pair reversed (j, i), as DUSt3R's make_pairs(symmetrize=True) orders them."""
    pairs = _graph(name, predecessor)
    return pairs + [(j, i) for i, j in pairs] if symmetrize else pairs


def _graph(name: str, predecessor: np.ndarray) -> list[tuple[int, int]]:
    if not re.match(PAIR_GRAPH_PATTERN, name):
        raise ValueError(f"unknown pair graph {name!r}; allowed: chain, star, window-K (K >= 1), complete")
    predecessor = np.asarray(predecessor)
    V = len(predecessor)
    if name == "chain":
        return [(int(p), v) for v, p in enumerate(predecessor) if p >= 0]
    if name == "star":
        return [(0, v) for v in range(1, V)]
    if name == "complete":
        return [(i, j) for i in range(V) for j in range(i + 1, V)]
    k = int(name.split("-")[1])
    pairs = []
    for v in range(V):
        ancestor, hops = int(predecessor[v]), 0
        while ancestor >= 0 and hops < k:
            pairs.append((ancestor, v))
            ancestor, hops = int(predecessor[ancestor]), hops + 1
    return sorted(pairs)


def frame_chunks(num_views: int, size: int, overlap: int) -> list[list[int]]:
    """Return overlapping chunks of view indices for a multi-view matcher: runs of `size` consecutive views, each
    starting `overlap` views before the previous one ends (its first `overlap` views are the previous chunk's last),
    the last chunk shortened to end at the last view. One chunk when all views fit."""
    if size < 2 or not 1 <= overlap < size:
        raise ValueError(f"chunks of {size} views overlapping by {overlap}: need size >= 2 and 1 <= overlap < size")
    chunks, start = [], 0
    while True:
        end = min(start + size, num_views)
        chunks.append(list(range(start, end)))
        if end == num_views:
            return chunks
        start = end - overlap
