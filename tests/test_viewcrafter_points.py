"""ViewCrafter's point renderer (lift_core/generation/points.py) held to PyTorch3D's own algorithm and to ViewCrafter's
settings for it.

PyTorch3D has no wheel for this torch, so the reference here is a loop-for-loop transcription of its C++ CPU code
(facebookresearch/pytorch3d, pytorch3d/csrc: `rasterize_points/rasterization_utils.h` `NonSquareNdcRange` and
`PixToNonSquareNdc`, `rasterize_points/rasterize_points_cpu.cpp` `RasterizePointsNaiveCpu` with its priority queue,
`compositing/alpha_composite_cpu.cpp` `alphaCompositeCpuForward`; `renderer/points/renderer.py` for the weights
1 - dists / r^2), in float32 as the C++ computes. The scenes have overlapping surfaces, z ties, points behind the
camera, discs crossing the image edges and magnification up to 3x. ViewCrafter's settings (radius, points per pixel,
compositor) are read by running its `setup_renderer` (the pinned copy) with recording stand-ins for PyTorch3D's
classes. These carry the `upstream` marker; where PyTorch3D itself imports (built from source; no wheel fits this
torch), its renderer is compared too, and that test skips without it.
"""

from __future__ import annotations

import heapq

import numpy as np
import pytest
import torch

from lift_core.cameras import c2w_to_w2c, make_c2w, pixel_rays
from lift_core.generation import points as pr
from tests.upstream import viewcrafter_module

# --- the transcription of PyTorch3D's C++ -----------------------------------------------------------------------------

def _non_square_ndc_range(s1: int, s2: int) -> np.float32:
    extent = np.float32(2.0)
    if s1 > s2:
        extent = np.float32(s1) * extent / np.float32(s2)
    return extent


def _pix_to_non_square_ndc(i: int, s1: int, s2: int) -> np.float32:
    extent = _non_square_ndc_range(s1, s2)
    offset = extent / np.float32(2.0)
    return -offset + (extent * np.float32(i) + offset) / np.float32(s1)


def reference_rasterize(points: np.ndarray, H: int, W: int, radius: float, K: int):
    """RasterizePointsNaiveCpu for one cloud: (point_idxs, zbuf, pix_dists), each [H, W, K], -1 where empty."""
    points = points.astype(np.float32)
    idx = np.full((H, W, K), -1, np.int64)
    zbuf = np.full((H, W, K), -1, np.float32)
    dists = np.full((H, W, K), -1, np.float32)
    radius2 = np.float32(radius) * np.float32(radius)
    for yi in range(H):
        yf = _pix_to_non_square_ndc(H - 1 - yi, H, W)
        for xi in range(W):
            xf = _pix_to_non_square_ndc(W - 1 - xi, W, H)
            q: list = []                       # std::priority_queue<tuple<float, int, float>>: a max-heap
            for p in range(len(points)):
                px, py, pz = points[p]
                if pz < 0:
                    continue
                dx, dy = px - xf, py - yf
                dist2 = dx * dx + dy * dy
                if dist2 < radius2:
                    heapq.heappush(q, (-pz, -p, -dist2))
                    if len(q) > K:
                        heapq.heappop(q)        # the largest (z, index, dist2)
            while q:
                z, p, d = heapq.heappop(q)
                i = len(q)
                zbuf[yi, xi, i], idx[yi, xi, i], dists[yi, xi, i] = -z, -p, -d
    return idx, zbuf, dists


def reference_composite(features: np.ndarray, alphas: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """alphaCompositeCpuForward for one image, channels last."""
    H, W, K = idx.shape
    out = np.zeros((H, W, features.shape[1]), np.float32)
    for c in range(features.shape[1]):
        for j in range(H):
            for i in range(W):
                cum = np.float32(1.0)
                for k in range(K):
                    n = idx[j, i, k]
                    if n < 0:
                        continue
                    alpha = alphas[j, i, k]
                    out[j, i, c] += cum * alpha * features[n, c]
                    cum = cum * (np.float32(1.0) - alpha)
    return out


def reference_render(ndc: np.ndarray, features: np.ndarray, H: int, W: int, radius: float, K: int) -> np.ndarray:
    idx, _, dists = reference_rasterize(ndc, H, W, radius, K)
    alphas = (np.float32(1.0) - dists / np.float32(radius * radius)).astype(np.float32)
    return reference_composite(features.astype(np.float32), alphas, idx)


# --- scenes -----------------------------------------------------------------------------------------------------------

def two_planes(H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, 3] of a camera at the origin, colours [N, 3], K): a back wall at z 2 and a square at z 1 before
    it, one point per pixel of an H x W view; some points repeated at the same z (ties) and two behind the camera."""
    K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])
    depth = np.full((H, W), 2.0)
    depth[H // 4: 3 * H // 4, W // 3: 2 * W // 3] = 1.0
    pts = (pixel_rays(K, W, H) * depth[..., None]).reshape(-1, 3)
    rng = np.random.default_rng(0)
    colours = rng.uniform(0, 1, (len(pts), 3))
    ties = pts[:: 7] + np.array([0.002, 0.0, 0.0])          # the same z as a neighbour, another colour
    behind = np.array([[0.1, 0.0, -0.5], [0.0, 0.1, -1.0]])
    pts = np.concatenate([pts, ties, behind])
    colours = np.concatenate([colours, rng.uniform(0, 1, (len(ties) + 2, 3))])
    return pts, colours, K


CAMERAS = {
    "same": make_c2w(np.eye(3), np.zeros(3)),
    "sideways": make_c2w(np.eye(3), np.array([0.15, -0.05, 0.0])),           # parallax: the square's edges open
    "magnified 3x": make_c2w(np.eye(3), np.array([0.0, 0.0, 2.0 / 3.0])),     # the square at z 1/3: 3x larger
    "turned": make_c2w(np.array([[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]]),
                       np.array([0.2, 0.0, 0.1])),                            # discs across the left and right edges
}


@pytest.mark.upstream
@pytest.mark.parametrize("size", [(12, 20), (16, 10)], ids=["wide", "tall"])
@pytest.mark.parametrize("camera", list(CAMERAS))
def test_the_point_rule_equals_pytorch3ds_cpu_rasteriser_and_compositor(size, camera):
    H, W = size
    pts, colours, K = two_planes(H, W)
    w2c = c2w_to_w2c(CAMERAS[camera])
    ndc = pr.points_to_ndc(pts @ w2c[:3, :3].T + w2c[:3, 3], K, size)
    radius = 0.3                                  # 1.5 to 1.8 pixels here: discs overlap their neighbours
    idx, dist2 = pr.rasterize_points(ndc, size, radius, 4)
    ref_idx, _, ref_dists = reference_rasterize(ndc, H, W, radius, 4)
    assert np.array_equal(idx, ref_idx)
    assert np.array_equal(dist2, ref_dists)
    assert (idx[..., 1] >= 0).any() and (idx[..., 3] >= 0).any()        # pixels with several points, and full ones
    image = pr.alpha_composite(idx, dist2, colours, radius)
    np.testing.assert_allclose(image, reference_render(ndc, colours, H, W, radius, 4), rtol=1e-6, atol=1e-7)


@pytest.mark.upstream
def test_viewcrafters_own_radius_keeps_the_ten_nearest_a_pixel():
    H, W = 9, 16
    rng = np.random.default_rng(1)
    ndc = np.stack([rng.uniform(-1.0, 1.0, 400) * W / H, rng.uniform(-1.0, 1.0, 400),
                    rng.choice([0.5, 1.0, 1.5], 400)], axis=-1).astype(np.float32)
    ndc[:40, :2] = ndc[40:80, :2] + 0.001                    # crowded pixels: more than 10 discs on a centre
    colours = rng.uniform(0, 1, (400, 3))
    idx, dist2 = pr.rasterize_points(ndc, (H, W), 0.3, pr.POINTS_PER_PIXEL)
    ref_idx, _, ref_dists = reference_rasterize(ndc, H, W, 0.3, pr.POINTS_PER_PIXEL)
    assert np.array_equal(idx, ref_idx) and np.array_equal(dist2, ref_dists)
    assert (idx[..., -1] >= 0).any()
    np.testing.assert_allclose(pr.alpha_composite(idx, dist2, colours, 0.3),
                               reference_render(ndc, colours, H, W, 0.3, pr.POINTS_PER_PIXEL), rtol=1e-6, atol=1e-7)


@pytest.mark.upstream
def test_a_point_lands_where_the_opencv_camera_projects_it():
    """The NDC conversion is PyTorch3D's screen-space camera after ViewCrafter's RDF-to-LUF flip: a point projecting
    (OpenCV, K) onto a pixel's centre has distance 0 there and takes its colour whole; right and down in the image
    stay right and down."""
    H, W = 8, 14
    K = np.array([[10.0, 0, 7.0], [0, 10.0, 4.0], [0, 0, 1]])
    u, v, z = 9.5, 2.5, 2.0                               # the centre of pixel (row 2, column 9)
    point = np.array([[(u - 7.0) * z / 10.0, (v - 4.0) * z / 10.0, z]])
    image, hit = pr.render_points(point, np.array([[0.2, 0.4, 0.6]]), K, (H, W))
    assert hit[2, 9] and hit.sum() == 1                   # radius 0.01 NDC = 0.04 px here: that pixel only
    np.testing.assert_allclose(image[2, 9], [0.2, 0.4, 0.6], rtol=1e-6)
    assert image.sum() == pytest.approx(1.2, rel=1e-6)


@pytest.mark.upstream
def test_the_render_is_resized_as_viewcrafter_resizes_it():
    H, W = 6, 10
    pts, colours, K = two_planes(H, W)
    small, _ = pr.render_points(pts, colours, K, (H, W))
    big, hit = pr.render_points(pts, colours, K, (H, W), (2 * H, 2 * W))
    expected = torch.nn.functional.interpolate(torch.from_numpy(small).permute(2, 0, 1)[None], size=(2 * H, 2 * W),
                                               mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
    assert hit.shape == (H, W) and np.array_equal(big, expected)


@pytest.mark.upstream
def test_viewcrafters_setup_renderer_uses_this_radius_points_per_pixel_and_compositor():
    pvd = viewcrafter_module("utils/pvd_utils.py", "viewcrafter_pvd_utils_points")
    pvd.PointsRasterizationSettings = lambda **settings: settings
    pvd.PointsRasterizer = lambda cameras, raster_settings: ("rasterizer", raster_settings)
    pvd.AlphaCompositor = lambda **options: ("alpha", options)
    pvd.PointsRenderer = lambda rasterizer, compositor: (rasterizer, compositor)
    setup = pvd.setup_renderer("cameras", image_size=(288, 512))
    (_, raster), compositor = setup["renderer"]
    assert raster == {"image_size": (288, 512), "radius": pr.RADIUS_NDC, "points_per_pixel": pr.POINTS_PER_PIXEL,
                      "bin_size": 0}
    assert compositor == ("alpha", {})                    # no background colour: composited over black


@pytest.mark.parametrize("size", [(12, 20), (16, 10)], ids=["wide", "tall"])
@pytest.mark.parametrize("camera", list(CAMERAS))
@pytest.mark.parametrize("radius, per_pixel", [(0.3, 4), (pr.RADIUS_NDC, pr.POINTS_PER_PIXEL)])
def test_pytorch3ds_own_renderer_gives_the_same_points_and_image_where_it_is_installed(size, camera, radius,
                                                                                      per_pixel):
    p3d = pytest.importorskip("pytorch3d.renderer", reason="PyTorch3D is not installed (it builds from source only)")
    from pytorch3d.structures import Pointclouds

    H, W = size
    pts, colours, K = two_planes(H, W)
    c2w = CAMERAS[camera]
    # ViewCrafter's generate_traj_txt: OpenCV c2w to PyTorch3D's (x left, y up) and its w2c in row-vector form.
    c2w_t = torch.from_numpy(c2w).float()[None]
    R = torch.stack([-c2w_t[:, :3, 0], -c2w_t[:, :3, 1], c2w_t[:, :3, 2]], 2)
    w2c = torch.linalg.inv(torch.cat([torch.cat([R, c2w_t[:, :3, 3:]], 2), torch.tensor([[[0.0, 0, 0, 1]]])], 1))
    cameras = p3d.PerspectiveCameras(focal_length=torch.tensor([[K[0, 0], K[1, 1]]]).float(),
                                     principal_point=torch.tensor([[K[0, 2], K[1, 2]]]).float(), in_ndc=False,
                                     image_size=((H, W),), R=w2c[:, :3, :3].permute(0, 2, 1), T=w2c[:, :3, 3])
    rasterizer = p3d.PointsRasterizer(cameras=cameras, raster_settings=p3d.PointsRasterizationSettings(
        image_size=(H, W), radius=radius, points_per_pixel=per_pixel, bin_size=0))
    cloud = Pointclouds(points=[torch.from_numpy(pts).float()], features=[torch.from_numpy(colours).float()])
    their_idx = rasterizer(cloud).idx[0].numpy()
    theirs = p3d.PointsRenderer(rasterizer=rasterizer, compositor=p3d.AlphaCompositor())(cloud)[0].numpy()
    w2c_cv = c2w_to_w2c(c2w)
    ndc = pr.points_to_ndc(pts @ w2c_cv[:3, :3].T + w2c_cv[:3, 3], K, (H, W))
    idx, dist2 = pr.rasterize_points(ndc, (H, W), radius, per_pixel)
    assert np.array_equal(idx, their_idx)
    np.testing.assert_allclose(pr.alpha_composite(idx, dist2, colours, radius), theirs, atol=1e-4)
