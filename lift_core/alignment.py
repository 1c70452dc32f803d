"""Registration from pair pointmaps: shared focal (Weiszfeld), weighted Procrustes with scale, chaining along a spanning
tree, global alignment in torch, and the merged point cloud (docs/registration.md). Also registration from a
multi-view matcher's overlapping chunks (`register_chunks`): the chunks are placed one after another by the same
Procrustes on the views they share, then the same focal step and point cloud.

Conventions: a pair's pointmaps live in its first view's camera frame at the pair's own scale; the world is view 0's
camera frame (view 0 = identity) at the scale of view 0's first pair. Depth is z-depth at the pointmap resolution.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from lift_core.cameras import c2w_to_w2c, intrinsics, make_c2w, pixel_rays, quat_wxyz_to_rotmat, rotmat_to_quat_wxyz
from lift_core.config import AlignmentSettings
from lift_core.matching.base import PairPointmaps, ViewChunk


class AlignmentError(RuntimeError):
    """Registration could not proceed (disconnected pair graph, too few confident points); says which views."""


@dataclass
class Registration:
    """Registered cameras and geometry at the pointmap resolution (h, w).

    c2w: [N, 4, 4] float64 OpenCV camera-to-world, view 0 = identity.
    K: [3, 3] shared intrinsics for (w, h).
    depth: [N, h, w] float32 z-depth (0 = invalid); conf: [N, h, w] float32.
    points: [M, 3] float32 world points (confidence-filtered, voxel-downsampled), colours: [M, 3] uint8.
    """

    c2w: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    points: np.ndarray
    colours: np.ndarray
    log: dict = field(default_factory=dict)


# --- focal -------------------------------------------------------------------------------------------------------

def estimate_focal(pts: np.ndarray, conf: np.ndarray, iterations: int = 20) -> float:
    """Return one focal length (pixels) shared by pointmaps pts [N, h, w, 3] in their own camera frames.

    Minimises sum conf * |p - f * (x/z, y/z)| over pixels p centred on the image centre (Weiszfeld iterations from
    the least-squares start): robust to outlying points, and independent of each map's scale.
    """
    N, h, w, _ = pts.shape
    rays = pixel_rays(intrinsics(1.0, 1.0, w / 2, h / 2), w, h)[..., :2]    # centred pixel coordinates
    p = np.broadcast_to(rays, (N, h, w, 2)).reshape(-1, 2)
    z = pts[..., 2].reshape(-1)
    c = conf.reshape(-1)
    ok = (z > 1e-8) & (c > 0)
    if ok.sum() < 10:
        raise AlignmentError("fewer than 10 confident points in front of the cameras: cannot estimate the focal length")
    q = pts.reshape(-1, 3)[ok, :2] / z[ok, None]
    p, c = p[ok], c[ok]
    f = float((c * (p * q).sum(1)).sum() / (c * (q * q).sum(1)).sum())
    for _ in range(iterations):
        weight = c / np.maximum(np.linalg.norm(p - f * q, axis=1), 1e-8)
        f = float((weight * (p * q).sum(1)).sum() / (weight * (q * q).sum(1)).sum())
    return f


# --- Procrustes and PnP -----------------------------------------------------------------------------------------

def procrustes(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Return (s, R [3, 3], t [3]) minimising sum w |s R a + t - b|^2 (weighted Umeyama, closed form).

    a, b: [M, 3] corresponding points; weights: [M] >= 0 (None = uniform).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    if len(a) < 3 or w.sum() <= 0:
        raise AlignmentError("Procrustes needs at least 3 weighted correspondences")
    w = w / w.sum()
    mu_a, mu_b = w @ a, w @ b
    da, db = a - mu_a, b - mu_b
    cov = (db * w[:, None]).T @ da
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    var_a = (w * (da * da).sum(1)).sum()
    s = float(np.trace(np.diag(S) @ D) / var_a)
    return s, R, mu_b - s * R @ mu_a


def pose_from_pointmap(pts: np.ndarray, conf: np.ndarray, K: np.ndarray, min_conf: float, seed: int = 0) -> np.ndarray:
    """Return the c2w [4, 4] (in the pointmap's frame) of the camera that sees `pts` [h, w, 3] at its pixel centres.

    PnP with RANSAC on the confident points (K for (w, h)); a pair's relative pose for its second view.
    """
    h, w = conf.shape
    uv = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2)
    X = pts.reshape(-1, 3)
    ok = conf.reshape(-1) > min_conf
    if ok.sum() < 6:
        raise AlignmentError("fewer than 6 confident points for PnP")
    idx = np.flatnonzero(ok)
    if len(idx) > 4000:
        idx = np.random.default_rng(seed).choice(idx, 4000, replace=False)
    scale = float(np.median(np.linalg.norm(X[idx], axis=1)))
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        (X[idx] / scale).astype(np.float64), uv[idx].astype(np.float64), K, None,
        iterationsCount=200, reprojectionError=max(1.0, 0.01 * max(w, h)), flags=cv2.SOLVEPNP_SQPNP,
    )
    if not found or inliers is None or len(inliers) < 6:
        raise AlignmentError("PnP found no consistent pose for a pointmap")
    inl = idx[inliers[:, 0]]
    rvec, tvec = cv2.solvePnPRefineLM((X[inl] / scale).astype(np.float64), uv[inl].astype(np.float64), K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return c2w_to_w2c(make_c2w(R, tvec[:, 0] * scale))


# --- chaining ------------------------------------------------------------------------------------------------------

def spanning_tree(pairs: list[PairPointmaps], num_views: int, root: int = 0) -> list[tuple[int, int]]:
    """Return (pair index, new view) in the order a maximum-confidence spanning tree from `root` reaches the views."""
    by_view: dict[int, list[tuple[float, int, int]]] = {v: [] for v in range(num_views)}
    for e, p in enumerate(pairs):
        score = float(np.mean(p.conf_i) + np.mean(p.conf_j))
        by_view[p.i].append((score, e, p.j))
        by_view[p.j].append((score, e, p.i))
    reached = {root}
    heap = [(-s, e, other) for s, e, other in by_view[root]]
    heapq.heapify(heap)
    order = []
    while heap:
        _, e, v = heapq.heappop(heap)
        if v in reached:
            continue
        reached.add(v)
        order.append((e, v))
        for s, e2, other in by_view[v]:
            if other not in reached:
                heapq.heappush(heap, (-s, e2, other))
    if len(reached) < num_views:
        missing = sorted(set(range(num_views)) - reached)
        raise AlignmentError(f"views {missing[:10]} are not connected to view {root} by any pair; add pairs that reach them")
    return order


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def _similarity_apply(S: tuple[float, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    s, R, t = S
    return s * x @ R.T + t


def chain(pairs: list[PairPointmaps], num_views: int, K: np.ndarray, min_conf: float):
    """Initialise poses by chaining pairs along the spanning tree.

    Returns (c2w [N, 4, 4], world points [N, h, w, 3], pair similarities [(s, R, t)] mapping each pair's frame to the
    world, weak links: pairs placed on a fallback because they barely overlapped the registered part or had almost no
    confident points). Each pair is placed by Procrustes with scale on the view it shares with the registered part;
    its other view's pose comes from that similarity (first view: the pair frame is its camera) or PnP (second view).
    A pair with fewer confident points than these fits need (a generated frame the matcher could barely follow) is
    placed from every point it has any confidence in, and recorded as a weak link; only a pair without any is an
    error.
    """
    c2w = np.zeros((num_views, 4, 4))
    c2w[0] = np.eye(4)
    world: dict[int, np.ndarray] = {}       # view -> its pixels' world points
    world_conf: dict[int, np.ndarray] = {}  # view -> confidence of those points (from the pair that placed them)
    sims: list[tuple[float, np.ndarray, np.ndarray] | None] = [None] * len(pairs)
    first = next((p for p in pairs if p.i == 0), None)
    if first is None:
        raise AlignmentError("view 0 must be the first view of one of its pairs (pairs are (earlier, later))")
    world[0], world_conf[0] = first.pts_i, first.conf_i
    placed = {0}                            # views whose pose is set

    weak_links: list[tuple[int, int]] = []

    def overlap(p: PairPointmaps, view: int, conf: np.ndarray) -> np.ndarray:
        """Weights of the pixels of `view` usable to place pair p: confident in the pair and in the world. Where
        almost none are (a pair that barely matched), fall back to any triangulated world point, and record it."""
        weight = np.minimum(conf, world_conf[view]).reshape(-1)
        if (weight > min_conf).sum() >= 50:
            return weight
        weak_links.append((p.i, p.j))
        return conf.reshape(-1) * (world_conf[view].reshape(-1) > 0)

    def usable(p: PairPointmaps, view: int, weight: np.ndarray, valid: np.ndarray, needed: int) -> np.ndarray:
        """The pixels of `view` to fit pair p with: confident ones, or where fewer than `needed` are, every valid
        pixel with any confidence (recorded as a weak link); an error where not even those are enough."""
        ok = (weight > min_conf) & valid
        if ok.sum() >= needed:
            return ok
        ok = (weight > 0) & valid
        if ok.sum() < needed:
            raise AlignmentError(f"pair ({p.i}, {p.j}) has fewer than {needed} points with any confidence on view "
                                 f"{view}; the frames may not overlap or the focal length may be wrong")
        if (p.i, p.j) not in weak_links:
            weak_links.append((p.i, p.j))
        return ok

    def place(e: int) -> tuple[float, np.ndarray, np.ndarray]:
        p = pairs[e]
        if p.i in world and p.i in placed:
            # The pair's frame is camera i, whose pose is known: only the pair's scale is unknown. A weighted median
            # of depth ratios is more robust than a full Procrustes fit to two noisy depth maps of the same pixels.
            weight = overlap(p, p.i, p.conf_i)
            z_pair = p.pts_i[..., 2].reshape(-1)
            z_world = _depth_in_camera(world[p.i][None], c2w[p.i][None])[0].reshape(-1)
            ok = usable(p, p.i, weight, (z_pair > 0) & (z_world > 0), 3)
            s = _weighted_median(z_world[ok] / z_pair[ok], weight[ok])
            return s, c2w[p.i][:3, :3], c2w[p.i][:3, 3]
        known, pts, conf = (p.i, p.pts_i, p.conf_i) if p.i in world else (p.j, p.pts_j_in_i, p.conf_j)
        weight = overlap(p, known, conf)
        ok = usable(p, known, weight, np.ones_like(weight, bool), 3)
        return procrustes(pts.reshape(-1, 3)[ok], world[known].reshape(-1, 3)[ok], weight[ok])

    for e, v in spanning_tree(pairs, num_views):
        p = pairs[e]
        S = place(e)
        sims[e] = S
        s, R, t = S
        if v == p.i:                                   # the pair's frame is v's camera frame
            c2w[v] = make_c2w(R, t)
            world[v], world_conf[v] = _similarity_apply(S, p.pts_i), p.conf_i
        else:
            confident = (p.conf_j > min_conf).sum() >= 6
            if not confident and (p.i, p.j) not in weak_links:
                weak_links.append((p.i, p.j))
            rel = pose_from_pointmap(p.pts_j_in_i, p.conf_j, K, min_conf if confident else 0.0)
            c2w[v] = make_c2w(R @ rel[:3, :3], s * R @ rel[:3, 3] + t)
            world[v], world_conf[v] = _similarity_apply(S, p.pts_j_in_i), p.conf_j
        placed.add(v)
    for e in range(len(pairs)):                        # pairs off the tree
        if sims[e] is None:
            sims[e] = place(e)
    return c2w, np.stack([world[v] for v in range(num_views)]), sims, weak_links


def _depth_in_camera(world_pts: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    w2c = c2w_to_w2c(c2w)
    return np.einsum("nij,nhwj->nhwi", w2c[:, :3, :3], world_pts)[..., 2] + w2c[:, None, None, 2, 3]


# --- global alignment --------------------------------------------------------------------------------------------

def alignment_weights(conf: np.ndarray, min_conf: float) -> np.ndarray:
    """The weight of each point in the global alignment's loss: its confidence (the matcher's: for MASt3R, DUSt3R and
    VGGT the log of the raw confidence, the space dust3r's PointCloudOptimizer weights in), 0 at or below
    `min_conf`. With `alignment.min_conf: 0` and `matching.min_conf: 0` every point keeps its log confidence, which
    is dust3r's own weighting (its `conf_trf` 'log', no threshold in its loss)."""
    return (conf * (conf > min_conf)).astype(conf.dtype)


def global_alignment(pairs: list[PairPointmaps], c2w0: np.ndarray, depth0: np.ndarray, sims0, K: np.ndarray,
                     settings: AlignmentSettings, on_iteration: Callable[[int, int], None] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Refine poses, depths and per-pair similarities so that all pairs' pointmaps agree in the world; `on_iteration`
    gets (done, total) after each iteration.

    Minimises sum over pairs e and their views v of conf * |X_v - S_e(P_v^e)|, with X_v = R_v (d_v * ray) + t_v the
    world points of view v from its pose and depth, and S_e the pair's similarity. View 0 is held at the identity and the
    mean log pair scale at its start value (the gauge). Returns (c2w [N, 4, 4], depth [N, h, w], log).
    """
    torch.manual_seed(settings.seed)
    N, h, w = depth0.shape
    dtype = torch.float64
    unit = float(np.median(depth0[depth0 > 0])) if (depth0 > 0).any() else 1.0   # work at unit median depth
    # Points implausibly close to or far from their camera (failed triangulations) take no part.
    valid0 = (depth0 > 0.02 * unit) & (depth0 < 50.0 * unit)
    rays = torch.as_tensor(pixel_rays(K, w, h), dtype=dtype)

    q_v = torch.tensor(rotmat_to_quat_wxyz(c2w0[:, :3, :3]), dtype=dtype, requires_grad=True)
    # Translations are optimised in units of the median camera baseline of the pairs: generated clips move a few
    # percent of the scene depth per frame, and Adam's steps are about `lr` in parameter units whatever the gradient.
    baselines = [np.linalg.norm(c2w0[p.i, :3, 3] - c2w0[p.j, :3, 3]) for p in pairs]
    tscale = max(float(np.median(baselines)) / unit, 1e-6)
    t_v = torch.tensor(c2w0[:, :3, 3] / unit / tscale, dtype=dtype, requires_grad=True)
    if settings.optimize_depth:
        log_d = torch.tensor(np.log(np.clip(depth0, 1e-6, None) / unit), dtype=dtype, requires_grad=True)
        log_dscale = torch.zeros(N, dtype=dtype)
    else:
        log_d = torch.tensor(np.log(np.clip(depth0, 1e-6, None) / unit), dtype=dtype)
        log_dscale = torch.zeros(N, dtype=dtype, requires_grad=True)
    log_s0 = torch.tensor([np.log(s) for s, _, _ in sims0], dtype=dtype)
    log_s = log_s0.clone().requires_grad_(True)
    q_e = torch.tensor(np.stack([rotmat_to_quat_wxyz(R) for _, R, _ in sims0]), dtype=dtype, requires_grad=True)
    t_e = torch.tensor(np.stack([t for _, _, t in sims0]) / unit / tscale, dtype=dtype, requires_grad=True)

    idx_i = torch.tensor([p.i for p in pairs])
    idx_j = torch.tensor([p.j for p in pairs])
    P_i = torch.tensor(np.stack([p.pts_i for p in pairs]), dtype=dtype)
    P_j = torch.tensor(np.stack([p.pts_j_in_i for p in pairs]), dtype=dtype)
    C_i = torch.tensor(np.stack([alignment_weights(p.conf_i, settings.min_conf) for p in pairs]), dtype=dtype)
    C_j = torch.tensor(np.stack([alignment_weights(p.conf_j, settings.min_conf) for p in pairs]), dtype=dtype)
    C_i = C_i * torch.as_tensor(valid0, dtype=dtype)[idx_i]
    C_j = C_j * torch.as_tensor(valid0, dtype=dtype)[idx_j]
    total = (C_i.sum() + C_j.sum()).clamp_min(1e-12)  # loss: mean relative point disagreement
    not_root = torch.ones(N, 1, dtype=dtype)
    not_root[0] = 0.0
    identity_q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype)

    def loss_fn():
        q = torch.where(not_root.bool(), q_v, identity_q)
        t = t_v * not_root * tscale
        R_v = quat_wxyz_to_rotmat(q)
        d = torch.exp(log_d + log_dscale[:, None, None])
        X = torch.einsum("nij,nhwj->nhwi", R_v, rays * d[..., None])
        X = X + t[:, None, None, :]
        s = torch.exp(log_s - log_s.mean() + log_s0.mean())
        R_e = quat_wxyz_to_rotmat(q_e)
        Y_i = s[:, None, None, None] * torch.einsum("eij,ehwj->ehwi", R_e, P_i / unit) + tscale * t_e[:, None, None, :]
        Y_j = s[:, None, None, None] * torch.einsum("eij,ehwj->ehwi", R_e, P_j / unit) + tscale * t_e[:, None, None, :]
        # Residuals relative to the point's current depth: pointmaps err in proportion to depth, far points must not
        # dominate, and shrinking part of the scene must not pay (the loss is scale-free).
        r_i = (X[idx_i] - Y_i).norm(dim=-1) / d[idx_i]
        r_j = (X[idx_j] - Y_j).norm(dim=-1) / d[idx_j]
        return ((C_i * r_i).sum() + (C_j * r_j).sum()) / total

    # Rotations move a tenth as fast (lr 0.01 on a quaternion is about 0.6 degrees a step).
    optimizer = torch.optim.Adam([
        {"params": [t_v, log_s, t_e, log_d if settings.optimize_depth else log_dscale], "lr": settings.lr},
        {"params": [q_v, q_e], "lr": settings.lr * 0.1},
    ])
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(settings.iterations, 1), eta_min=settings.lr / 100)
    with torch.no_grad():
        start_loss = float(loss_fn())
    for iteration in range(settings.iterations):
        optimizer.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        schedule.step()
        if on_iteration is not None:
            on_iteration(iteration + 1, settings.iterations)
    with torch.no_grad():
        end_loss = float(loss_fn())
        q = torch.where(not_root.bool(), q_v, identity_q)
        R = quat_wxyz_to_rotmat(q).numpy()
        t = (t_v * not_root).numpy() * tscale * unit
        depth = (torch.exp(log_d + log_dscale[:, None, None]).numpy() * unit) * valid0
    c2w = make_c2w(R, t)
    return c2w, depth.astype(np.float32), {"loss_start": start_loss, "loss_end": end_loss}


# --- point cloud ---------------------------------------------------------------------------------------------------

def merge_point_cloud(images: np.ndarray, c2w: np.ndarray, K: np.ndarray, depth: np.ndarray, conf: np.ndarray,
                      min_conf: float, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (points [M, 3] float32, colours [M, 3] uint8): every view's confident pixels in the world, averaged per
    voxel of size `voxel` (world units)."""
    N, h, w = depth.shape
    rays = pixel_rays(K, w, h)
    cam = rays[None] * depth[..., None]
    world = np.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]
    small = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])
    keep = (conf > min_conf) & (depth > 0)
    pts, cols = world[keep], small[keep].astype(np.float64)
    if len(pts) == 0:
        raise AlignmentError("no confident points to build a point cloud from; lower alignment.min_conf")
    keys = np.floor(pts / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, pts)
    colours = np.zeros((len(counts), 3))
    np.add.at(colours, inverse, cols)
    return (merged / counts[:, None]).astype(np.float32), np.round(colours / counts[:, None]).astype(np.uint8)


# --- the stage ---------------------------------------------------------------------------------------------------

def register(images: np.ndarray, pairs: list[PairPointmaps], settings: AlignmentSettings,
             on_iteration: Callable[[int, int], None] | None = None) -> Registration:
    """Register all views from their pair pointmaps; see `Registration` for what is returned. `on_iteration` gets
    (done, total) after each global-alignment iteration."""
    N = len(images)
    h, w = pairs[0].conf_i.shape
    own = [p.pts_i for p in pairs]
    own_conf = [p.conf_i * (p.conf_i > settings.min_conf) for p in pairs]
    focal = estimate_focal(np.stack(own), np.stack(own_conf))
    K = intrinsics(focal, focal, w / 2, h / 2)
    c2w, world, sims, weak_links = chain(pairs, N, K, settings.min_conf)
    depth0 = _depth_in_camera(world, c2w).astype(np.float32)
    depth0[depth0 <= 0] = 0.0
    conf = np.zeros((N, h, w), np.float32)
    for p in pairs:
        conf[p.i] = np.maximum(conf[p.i], p.conf_i)
        conf[p.j] = np.maximum(conf[p.j], p.conf_j)
    log: dict = {"focal_px": focal, "pointmap_size": [w, h], "weak_links": weak_links}
    if settings.iterations > 0:
        c2w, depth, ga_log = global_alignment(pairs, c2w, depth0, sims, K, settings, on_iteration)
        log.update(ga_log)
    else:
        depth = depth0
    return _registration(images, c2w, K, depth, conf, settings, log)


def _registration(images, c2w, K, depth, conf, settings: AlignmentSettings, log: dict) -> Registration:
    """The Registration of registered cameras and coarse depth, with its point cloud (voxel: `voxel_size` x the
    median depth)."""
    valid = depth[depth > 0]
    voxel = settings.voxel_size * (float(np.median(valid)) if len(valid) else 1.0)
    points, colours = merge_point_cloud(images, c2w, K, depth, conf, settings.min_conf, voxel)
    log["points"] = len(points)
    return Registration(c2w, K, depth, conf, points, colours, log)


def place_chunks(chunks: list[ViewChunk], num_views: int, min_conf: float):
    """Bring every chunk into one world: chunk 0's frame with view 0 at the identity, at chunk 0's scale.

    Each later chunk is mapped by the similarity (weighted Procrustes with scale) that takes its points of the views
    it shares with the chunks before it onto theirs, weighted by the smaller of the two confidences; a view keeps the
    pose and points of the first chunk that holds it. Returns (c2w [N, 4, 4], pts [N, h, w, 3] in each view's camera
    frame at the world's scale, conf [N, h, w], per-chunk log: scale and weighted RMS residual relative to the
    shared points' median depth)."""
    first = chunks[0]
    if 0 not in list(first.frames):
        raise AlignmentError("view 0 must be in the first chunk: the world is its camera frame")
    h, w = first.conf.shape[1:]
    c2w = np.zeros((num_views, 4, 4))
    pts = np.zeros((num_views, h, w, 3), np.float32)
    conf = np.zeros((num_views, h, w), np.float32)
    world_pts: dict[int, np.ndarray] = {}
    log = []
    for k, chunk in enumerate(chunks):
        frames = [int(v) for v in chunk.frames]
        if k == 0:
            to_view0 = c2w_to_w2c(chunk.c2w[frames.index(0)])
            S = (1.0, to_view0[:3, :3], to_view0[:3, 3])
            log.append({"views": len(frames), "shared": 0, "scale": 1.0, "residual_rel": 0.0})
        else:
            shared = [n for n, v in enumerate(frames) if v in world_pts]
            if not shared:
                raise AlignmentError(f"chunk {k} (views {frames[0]}..{frames[-1]}) shares no view with the chunks "
                                     "before it; raise matching.vggt_overlap")
            a = np.concatenate([_to_world(chunk.c2w[n], chunk.pts[n]).reshape(-1, 3) for n in shared])
            b = np.concatenate([world_pts[frames[n]].reshape(-1, 3) for n in shared])
            weight = np.concatenate([np.minimum(chunk.conf[n], conf[frames[n]]).reshape(-1) for n in shared])
            ok = weight > min_conf
            if ok.sum() < 3:
                raise AlignmentError(f"chunk {k} has fewer than 3 confident points on the {len(shared)} views it "
                                     "shares with the chunks before it; raise matching.vggt_overlap or lower "
                                     "alignment.min_conf")
            S = procrustes(a[ok], b[ok], weight[ok])
            residual = np.linalg.norm(_similarity_apply(S, a[ok]) - b[ok], axis=1)
            z = np.concatenate([chunk.pts[n][..., 2].reshape(-1) for n in shared])[ok]
            depth_scale = S[0] * float(np.median(np.abs(z))) or 1.0
            log.append({"views": len(frames), "shared": len(shared), "scale": float(S[0]),
                        "residual_rel": float(np.sqrt(np.average(residual ** 2, weights=weight[ok])) / depth_scale)})
        s_k, R, t = S
        for n, v in enumerate(frames):
            if v in world_pts:
                continue
            c2w[v] = make_c2w(R @ chunk.c2w[n][:3, :3], s_k * R @ chunk.c2w[n][:3, 3] + t)
            pts[v] = s_k * chunk.pts[n]
            conf[v] = chunk.conf[n]
            world_pts[v] = _to_world(c2w[v], pts[v])
    missing = sorted(set(range(num_views)) - set(world_pts))
    if missing:
        raise AlignmentError(f"views {missing[:8]} are in no chunk")
    return c2w, pts, conf, log


def _to_world(c2w: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


def register_chunks(images: np.ndarray, chunks: list[ViewChunk], settings: AlignmentSettings) -> Registration:
    """Register all views from a multi-view matcher's chunks (see `place_chunks`); the focal shared by all views is
    the Weiszfeld estimate over their camera-frame pointmaps, as for pairs, and there is no global alignment (the
    network has made each chunk consistent)."""
    N = len(images)
    c2w, pts, conf, chunk_log = place_chunks(chunks, N, settings.min_conf)
    h, w = conf.shape[1:]
    focal = estimate_focal(pts, conf * (conf > settings.min_conf))
    K = intrinsics(focal, focal, w / 2, h / 2)
    depth = np.where((pts[..., 2] > 0) & (conf > 0), pts[..., 2], 0.0).astype(np.float32)
    return _registration(images, c2w, K, depth, conf, settings,
                         {"focal_px": focal, "pointmap_size": [w, h], "chunks": chunk_log})
