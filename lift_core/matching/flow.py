"""`flow` matcher (weight-free default): dense optical flow, essential matrix by RANSAC, triangulation.

Per pair (i, j): SIFT matches give a homography that initialises DIS optical flow both ways (so wider baselines still
converge); a forward-backward check marks consistent flow; the shared focal length is self-calibrated from all pairs'
fundamental matrices (Mendonca-Cipolla: E = K^T F K must have two equal singular values) unless a prior is given; the
essential matrix (RANSAC) and its pose give each pair's geometry at unit baseline, and every pointmap pixel is
triangulated (mid-point). With known cameras (`match(..., K=, w2c=)`, as benchmarks on posed datasets have) the true
relative pose replaces the essential matrix and the pointmaps come out at the cameras' metric scale. Confidence
combines flow consistency, epipolar error and triangulation angle.

This is a geometric stand-in for MASt3R, not the paper's matcher: it needs texture and parallax, and its confidence is
heuristic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lift_core.cameras import intrinsics, scale_intrinsics
from lift_core.matching.base import MatchingError, PairPointmaps


@dataclass
class _PairFlow:
    fwd: np.ndarray        # [H, W, 2] flow i -> j
    bwd: np.ndarray        # [H, W, 2] flow j -> i
    err_fwd: np.ndarray    # [H, W] forward-backward inconsistency at i's pixels
    err_bwd: np.ndarray    # [H, W] at j's pixels
    F: np.ndarray | None   # fundamental matrix i -> j (x_j^T F x_i = 0), or None
    inliers: int


def _resize_longest(image: np.ndarray, longest: int) -> np.ndarray:
    H, W = image.shape[:2]
    scale = min(1.0, longest / max(H, W))
    if scale == 1.0:
        return image
    return cv2.resize(image, (round(W * scale), round(H * scale)), interpolation=cv2.INTER_AREA)


def _sample(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinearly sample field [H, W, C] at continuous pixel coordinates xy [..., 2] (centres at +0.5)."""
    xy = xy.astype(np.float32) - 0.5
    return cv2.remap(field, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _pixel_grid(W: int, H: int) -> np.ndarray:
    return np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).astype(np.float32)


def _sift_matches(g0: np.ndarray, g1: np.ndarray, sift) -> tuple[np.ndarray, np.ndarray]:
    """Return ratio-tested SIFT matches ([M, 2] each) in this project's pixel convention (centres at +0.5)."""
    k0, d0 = sift.detectAndCompute(g0, None)
    k1, d1 = sift.detectAndCompute(g1, None)
    if d0 is None or d1 is None or len(k0) < 8 or len(k1) < 8:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    good = [m for m, n in (mn for mn in matches if len(mn) == 2) if m.distance < 0.75 * n.distance]
    # OpenCV puts pixel centres at integers; this project at +0.5.
    p0 = np.float64([k0[m.queryIdx].pt for m in good]).reshape(-1, 2) + 0.5
    p1 = np.float64([k1[m.trainIdx].pt for m in good]).reshape(-1, 2) + 0.5
    return p0, p1


def _init_flow(Hm: np.ndarray | None, W: int, H: int) -> np.ndarray:
    grid = _pixel_grid(W, H)
    if Hm is None:
        return np.zeros((H, W, 2), np.float32)
    warped = cv2.perspectiveTransform(grid.reshape(-1, 1, 2), Hm).reshape(H, W, 2)
    return (warped - grid).astype(np.float32)


def focal_from_fundamentals(Fs: list[np.ndarray], weights: list[float], W: int, H: int) -> float | None:
    """Return the focal (pixels) making E = K^T F K closest to essential for all F, or None if unobservable.

    K has its principal point at the image centre and square pixels. The cost sum w (s1 - s2) / (s1 + s2) is scanned on a
    log grid of 0.3 to 3 times the image size, then refined; it is flat (unobservable) for pure translations.
    """
    if not Fs:
        return None
    size = max(W, H)
    grid = np.exp(np.linspace(np.log(0.3 * size), np.log(3.0 * size), 240))

    def cost(f: float) -> float:
        K = intrinsics(f, f, W / 2, H / 2)
        total = 0.0
        for F, w in zip(Fs, weights):
            s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
            total += w * (s[0] - s[1]) / max(s[0] + s[1], 1e-12)
        return total / sum(weights)

    costs = np.array([cost(f) for f in grid])
    if costs.max() - costs.min() < 1e-3:
        return None
    k = int(np.argmin(costs))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    for _ in range(30):                                  # golden-section refinement
        a, b = lo + 0.382 * (hi - lo), lo + 0.618 * (hi - lo)
        if cost(a) < cost(b):
            hi = b
        else:
            lo = a
    return float(0.5 * (lo + hi))


def _triangulate(x_i: np.ndarray, x_j: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Mid-point triangulation of pixel pairs [..., 2]; return (points in i's frame [..., 3], angle deg, ok mask)."""
    Kinv = np.linalg.inv(K)
    a = np.concatenate([x_i, np.ones(x_i.shape[:-1] + (1,))], -1) @ Kinv.T
    b = (np.concatenate([x_j, np.ones(x_j.shape[:-1] + (1,))], -1) @ Kinv.T) @ R      # R^T applied: direction in i
    c = -R.T @ t                                                                      # camera j's centre in i
    aa, bb, ab = (a * a).sum(-1), (b * b).sum(-1), (a * b).sum(-1)
    ac, bc = a @ c, b @ c
    det = ab * ab - aa * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (ab * bc - bb * ac) / det
        mu = (aa * bc - ab * ac) / det
    X = 0.5 * (lam[..., None] * a + c + mu[..., None] * b)
    cos = ab / np.sqrt(aa * bb)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    ok = np.isfinite(lam) & np.isfinite(mu) & (lam > 0) & (mu > 0) & (np.abs(det) > 1e-12)
    return X, angle, ok


def _sampson(x_i: np.ndarray, x_j: np.ndarray, F: np.ndarray) -> np.ndarray:
    p = np.concatenate([x_i, np.ones(x_i.shape[:-1] + (1,))], -1)
    q = np.concatenate([x_j, np.ones(x_j.shape[:-1] + (1,))], -1)
    Fp = p @ F.T
    Ftq = q @ F
    num = (q * Fp).sum(-1) ** 2
    den = Fp[..., 0] ** 2 + Fp[..., 1] ** 2 + Ftq[..., 0] ** 2 + Ftq[..., 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def _relative_pose(p_i: np.ndarray, p_j: np.ndarray, K: np.ndarray):
    """Return (R, t) with x_j ~ R x_i + t, |t| = 1, from pixel matches [M, 2], or (None, None).

    USAC_ACCURATE (local optimisation + polishing) is about ten times more accurate than plain RANSAC on small
    baselines, but near-planar views (a wall filling the frame) make the 5-point solution ambiguous: plain RANSAC and
    LMedS solutions are tried too, and the one that puts the most matches in front of both cameras wins.
    """
    best = (0, None, None)
    for method in (cv2.USAC_ACCURATE, cv2.RANSAC, cv2.LMEDS):
        try:
            E, mask = cv2.findEssentialMat(p_i, p_j, K, method, 0.999, 0.75)
        except cv2.error:            # USAC asserts on degenerate samples instead of returning nothing
            continue
        if E is None or E.shape[0] < 3:
            continue
        inl = mask.ravel().astype(bool)
        # Cheirality by our own triangulation: cv2.recoverPose drops points beyond 50 baselines, which is most of a
        # small-baseline pair.
        R1, R2, t = cv2.decomposeEssentialMat(E[:3])
        for R, tt in ((R1, t), (R1, -t), (R2, t), (R2, -t)):
            _, _, ok = _triangulate(p_i[inl], p_j[inl], K, R, tt[:, 0])
            count = int(ok.sum())
            if count > 1.05 * best[0]:
                best = (count, R, tt)
    return best[1], best[2]


class FlowMatcher:
    """Weight-free pointmaps from optical flow; see the module docstring."""

    name = "flow"
    weight_free = True

    def __init__(self, pointmap_size: int = 64, image_size: int = 512, focal_prior_px: float | None = None,
                 min_parallax_deg: float = 1.0, min_conf: float = 0.0):
        self.min_conf = min_conf
        self.pointmap_size = pointmap_size
        self.image_size = image_size
        self.focal_prior_px = focal_prior_px
        self.min_parallax_deg = min_parallax_deg
        self.log: dict = {}

    def _flows(self, g_i: np.ndarray, g_j: np.ndarray, sift, dis) -> _PairFlow:
        H, W = g_i.shape
        m_i, m_j = _sift_matches(g_i, g_j, sift)
        H_ij = H_ji = F = None
        inliers = 0
        if len(m_i) >= 16:
            H_ij, _ = cv2.findHomography(m_i, m_j, cv2.RANSAC, 4.0)
            H_ji = None if H_ij is None else np.linalg.inv(H_ij)
            # Sparse matches give the fundamental matrix for self-calibration: dense flow is biased on wide baselines.
            try:
                F, mask = cv2.findFundamentalMat(m_i, m_j, cv2.USAC_ACCURATE, 0.5, 0.999)
            except cv2.error:        # USAC asserts on degenerate samples instead of returning nothing
                F = None
            if F is not None and F.shape == (3, 3):
                inliers = int(mask.sum())
            else:
                F = None
        fwd = dis.calc(g_i, g_j, _init_flow(H_ij, W, H))
        bwd = dis.calc(g_j, g_i, _init_flow(H_ji, W, H))
        grid = _pixel_grid(W, H)
        err_fwd = np.linalg.norm(fwd + _sample(bwd, grid + fwd), axis=-1)
        err_bwd = np.linalg.norm(bwd + _sample(fwd, grid + bwd), axis=-1)
        return _PairFlow(fwd, bwd, err_fwd, err_bwd, F, inliers)

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]],
              on_pair: Callable[[int, int], None] | None = None, K: np.ndarray | None = None,
              w2c: np.ndarray | None = None) -> list[PairPointmaps]:
        """Match `pairs` of `images` (see the Matcher protocol; `on_pair` follows each pair's flow). With known
        cameras (K [3, 3] at the images' size and
        world-to-camera w2c [N, 4, 4], both or neither), each pair's geometry is the true relative pose and the
        pointmaps are at the cameras' metric scale; otherwise the essential matrix gives it at unit baseline."""
        if (K is None) != (w2c is None):
            raise MatchingError("known cameras need both K and w2c (or neither)")
        if K is not None and (np.shape(K) != (3, 3) or np.shape(w2c) != (len(images), 4, 4)):
            raise MatchingError(f"known cameras: K must be [3, 3] and w2c [{len(images)}, 4, 4] (one world-to-camera "
                                f"matrix per image); got K {np.shape(K)} and w2c {np.shape(w2c)}")
        small = [_resize_longest(im, self.image_size) for im in images]
        H, W = small[0].shape[:2]
        scale_to_small = W / images.shape[2]
        gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in small]
        sift = cv2.SIFT_create(nfeatures=4000)
        # Finer than OpenCV's presets: full-resolution patches every 2 px with variational refinement; on the
        # synthetic benchmark this halves the median end-point error of PRESET_MEDIUM (0.25 -> 0.13 px).
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        dis.setFinestScale(0)
        dis.setPatchSize(8)
        dis.setPatchStride(2)
        dis.setGradientDescentIterations(25)
        dis.setVariationalRefinementIterations(10)
        flows = []
        for i, j in pairs:
            flows.append(self._flows(gray[i], gray[j], sift, dis))
            if on_pair is not None:
                on_pair(i, j)

        if K is not None:
            focal, source = float(K[0, 0]) * scale_to_small, "known cameras"
        elif self.focal_prior_px is not None:
            focal, source = self.focal_prior_px * scale_to_small, "prior"
        else:
            usable = [(f.F, float(f.inliers)) for f in flows if f.F is not None]
            focal = focal_from_fundamentals([u[0] for u in usable], [u[1] for u in usable], W, H)
            source = "self-calibrated"
            if focal is None:
                focal, source = 0.5 * W / np.tan(np.radians(30.0)), "default 60 deg field of view (unobservable)"
        K_small = intrinsics(focal, focal, W / 2, H / 2) if K is None else scale_intrinsics(
            np.asarray(K, np.float64), images.shape[2:0:-1], (W, H))
        self.log = {"focal_px_input": focal / scale_to_small, "focal_source": source}

        pm_scale = self.pointmap_size / max(W, H)
        w, h = max(1, round(W * pm_scale)), max(1, round(H * pm_scale))
        grid_small = _pixel_grid(W, H)
        pm_grid = (_pixel_grid(w, h) / np.array([w / W, h / H], np.float32)).astype(np.float32)
        out = []
        for (i, j), fl in zip(pairs, flows):
            if w2c is not None:
                R = w2c[j, :3, :3] @ w2c[i, :3, :3].T            # x_j = R x_i + t in camera coordinates
                t = w2c[j, :3, 3] - R @ w2c[i, :3, 3]
            else:
                p_i = grid_small[fl.err_fwd < 0.5][::7]
                p_j = (grid_small + fl.fwd)[fl.err_fwd < 0.5][::7]
                if len(p_i) < 16:
                    raise MatchingError(f"pair ({i}, {j}): too few consistent flow matches ({len(p_i)}); frames too "
                                        "different")
                R, t = _relative_pose(p_i.astype(np.float64), p_j.astype(np.float64), K_small)
                if R is None:
                    raise MatchingError(f"pair ({i}, {j}): no essential matrix found; is there camera motion with "
                                        "parallax?")
                t = t[:, 0]
            Kinv = np.linalg.inv(K_small)
            F = Kinv.T @ (np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R) @ Kinv
            maps = []
            for grid_pts, flow, err, forward in ((pm_grid, fl.fwd, fl.err_fwd, True), (pm_grid, fl.bwd, fl.err_bwd, False)):
                other = grid_pts + _sample(flow, grid_pts)
                e_fb = _sample(err[..., None], grid_pts)
                e_fb = e_fb[..., 0] if e_fb.ndim == 3 else e_fb
                x_i, x_j = (grid_pts, other) if forward else (other, grid_pts)
                X, angle, ok = _triangulate(x_i.astype(np.float64), x_j.astype(np.float64), K_small, R, t)
                epi = _sampson(x_i.astype(np.float64), x_j.astype(np.float64), F)
                inside = (other[..., 0] >= 0) & (other[..., 0] <= W) & (other[..., 1] >= 0) & (other[..., 1] <= H)
                conf = (np.exp(-(e_fb / 0.5) ** 2) * np.exp(-(epi / 1.0) ** 2)
                        * np.clip(angle / self.min_parallax_deg, 0.0, 1.0) * ok * inside)
                conf = np.where(conf > self.min_conf, conf, 0.0)
                X = np.where(ok[..., None], X, 0.0)
                maps.append((X.astype(np.float32), conf.astype(np.float32)))
            out.append(PairPointmaps(i, j, maps[0][0], maps[1][0], maps[0][1], maps[1][1]))
        return out
