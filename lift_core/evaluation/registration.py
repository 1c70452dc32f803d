"""Registration benchmark: scene sources with ground-truth cameras, matching + alignment, and errors against truth.

Errors are measured after aligning the estimate to the truth: rotations by the chordal mean rotation (SVD of
sum R_gt R_est^T), camera centres by a similarity (Umeyama). center_err_rel is the median centre error divided by the
extent of the true camera centres (the diagonal of their bounding box).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lift_core.alignment import procrustes, register, register_chunks
from lift_core.cameras import rotation_angle_deg, scale_intrinsics
from lift_core.config import AlignmentSettings, MatchingSettings, RenderSettings, SceneSettings, TrajectorySettings
from lift_core.matching import frame_chunks, make_matcher, pair_graph, run_matcher, run_multiview_matcher
from lift_core.matching.pairs import chain_predecessor


@dataclass
class GroundTruthScene:
    """Images [N, H, W, 3] uint8 with true c2w [N, 4, 4], K [3, 3] for (W, H), predecessor [N] and, if known, depth."""

    name: str
    images: np.ndarray
    c2w: np.ndarray
    K: np.ndarray
    predecessor: np.ndarray
    depth: np.ndarray | None = None


def synthetic_source(seed: int, trajectory: TrajectorySettings, size: int) -> GroundTruthScene:
    """Render synthetic scene `seed` along the plan of `trajectory` at size x size (clean frames)."""
    from lift_core.synthetic import default_intrinsics, make_scene, render
    from lift_core.trajectory import plan_trajectory

    plan = plan_trajectory(trajectory)
    settings = RenderSettings(width=size, height=size, supersample=2)
    scene = make_scene(SceneSettings(seed=seed))
    K = default_intrinsics(settings)
    views = [render(scene, plan.c2w[v], K, settings) for v in range(plan.num_views)]
    return GroundTruthScene(f"synthetic-{seed}", np.stack([v.rgb for v in views]), plan.c2w, K, plan.predecessor,
                            np.stack([v.depth for v in views]))


def _dataset_source(kind: str, root: str | Path, size: int | None) -> GroundTruthScene:
    from lift_core.evaluation.datasets import read_scene

    scene = read_scene(kind, root, min_width=size)
    if np.abs(scene.K - scene.K[0]).max() > 1e-9:
        raise ValueError(f"{root}: images use different intrinsics; the benchmark assumes one camera")
    images = np.stack([scene.image(i) for i in range(len(scene))])
    return _resized(GroundTruthScene(scene.name, images, scene.c2w, scene.K[0], chain_predecessor(len(images))), size)


def colmap_source(root: str | Path, size: int | None = None) -> GroundTruthScene:
    """Read a scene folder with images/ and sparse/0 (COLMAP text or binary); frames in file order form one chain.
    All images must share one camera; `size` resizes so the longest side is `size` pixels."""
    return _dataset_source("colmap", root, size)


def llff_source(root: str | Path, size: int | None = None) -> GroundTruthScene:
    """Read an LLFF scene (poses_bounds.npy + images/ in sorted name order); frames in file order form one chain."""
    return _dataset_source("llff", root, size)


def _resized(scene: GroundTruthScene, size: int | None) -> GroundTruthScene:
    H, W = scene.images.shape[1:3]
    if size is None or max(H, W) == size:
        return scene
    s = size / max(H, W)
    new = (round(W * s), round(H * s))
    images = np.stack([cv2.resize(im, new, interpolation=cv2.INTER_AREA) for im in scene.images])
    return GroundTruthScene(scene.name, images, scene.c2w, scale_intrinsics(scene.K, (W, H), new), scene.predecessor)


def _matcher(settings: MatchingSettings, scene: GroundTruthScene):
    """The configured matcher; the oracle is built here from the scene's true depth and cameras."""
    if settings.backend != "oracle":
        return make_matcher(settings)
    from lift_core.matching.oracle import OracleMatcher

    if scene.depth is None:
        raise ValueError("the oracle matcher needs ground-truth depth: use it with a synthetic scene")
    H, W = scene.images.shape[1:3]
    s = settings.pointmap_size / max(H, W)
    return OracleMatcher(scene.depth, scene.c2w, scene.K, (round(W * s), round(H * s)))


def registration_errors(c2w_est: np.ndarray, c2w_gt: np.ndarray) -> dict:
    """Return rotation errors (degrees) and the relative centre error after aligning the estimate to the truth."""
    R_est, R_gt = c2w_est[:, :3, :3], c2w_gt[:, :3, :3]
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", R_gt, R_est))
    R_align = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    rot = rotation_angle_deg(np.einsum("ij,njk->nik", R_align, R_est), R_gt)
    c_est, c_gt = c2w_est[:, :3, 3], c2w_gt[:, :3, 3]
    s, R, t = procrustes(c_est, c_gt)
    err = np.linalg.norm(s * c_est @ R.T + t - c_gt, axis=1)
    extent = float(np.linalg.norm(c_gt.max(0) - c_gt.min(0)))
    return {
        "rot_err_deg_median": float(np.median(rot)),
        "rot_err_deg_max": float(rot.max()),
        "center_err_rel": float(np.median(err) / extent),
        "center_err_rel_max": float(err.max() / extent),
    }


def run_registration_benchmark(scene: GroundTruthScene, matching: MatchingSettings, alignment: AlignmentSettings) -> dict:
    """Match and align `scene`'s frames; return the benchmark row (counts, errors, focal error, seconds).
    `matcher_calls` counts the network's forward passes: pairs for pair matchers, chunks for vggt."""
    matcher = _matcher(matching, scene)
    calls = []
    start = time.perf_counter()
    if matching.backend == "vggt":       # one forward pass per chunk, no pairs
        chunks = frame_chunks(len(scene.images), matching.vggt_chunk, matching.vggt_overlap)
        matched = run_multiview_matcher(matcher, scene.images, chunks, on_chunk=lambda done, total: calls.append(done))
        t_match = time.perf_counter() - start
        reg = register_chunks(scene.images, matched, alignment)
        graph = {"pairs": 0, "pair_graph": f"chunks of {matching.vggt_chunk}, overlap {matching.vggt_overlap}",
                 "chunks": len(chunks)}
    else:
        pairs = pair_graph(matching.pairs, scene.predecessor, matching.symmetrize)
        pointmaps = run_matcher(matcher, scene.images, pairs, on_pair=lambda i, j: calls.append((i, j)))
        t_match = time.perf_counter() - start
        reg = register(scene.images, pointmaps, alignment)
        graph = {"pairs": len(pairs), "pair_graph": matching.pairs}
    seconds = time.perf_counter() - start
    H, W = scene.images.shape[1:3]
    h, w = reg.depth.shape[1:]
    focal_est = reg.K[0, 0] * W / w
    row = {
        "scene": scene.name,
        "frames": len(scene.images),
        **graph,
        "matcher": matcher.name,
        "weight_free": matcher.weight_free,
        "matcher_calls": len(calls),
        **registration_errors(reg.c2w, scene.c2w),
        "focal_err_rel": float(abs(focal_est - scene.K[0, 0]) / scene.K[0, 0]),
        "focal_px": float(focal_est),
        "focal_source": getattr(matcher, "log", {}).get("focal_source", "pointmaps"),
        "iterations": alignment.iterations,
        "size": [int(W), int(H)],
        "seconds_matching": round(t_match, 3),
        "seconds": round(seconds, 3),
    }
    return row
