"""The anchor's point cloud the `viewcrafter` generator renders: DUSt3R's, as ViewCrafter builds it, or the run's
monocular depth unprojected.

ViewCrafter (`viewcrafter.py`: `load_initial_images`, `run_dust3r`, `nvs_single_view`) pairs the reference image with
a copy of itself (`complete` pairs, symmetrised), runs DUSt3R on both pairs, aligns them with DUSt3R's own
`PointCloudOptimizer` (`mst` initialisation, 300 iterations, linear schedule, lr 0.01: its configs/infer_config.py),
and renders the last view's points with that view's focal length and principal point, which DUSt3R estimates.
`dust3r_cloud` does exactly that through naver's dust3r package (the one the matcher loads): the points come back in
that camera's frame. Its `dpt_trd` of 1 clips depths at their own maximum, which changes nothing, so it is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lift_core.cameras import pixel_rays

ALIGNMENT = {"init": "mst", "niter": 300, "schedule": "linear", "lr": 0.01}   # ViewCrafter's run_dust3r and its opts


@dataclass(frozen=True)
class AnchorCloud:
    """One point per pixel of an anchor image at (h, w): `points` [h, w, 3] float32 in the anchor camera's frame
    (OpenCV axes), `colours` [h, w, 3] uint8, `K` [3, 3] the intrinsics they project with (pixel centres at +0.5)."""

    points: np.ndarray
    colours: np.ndarray
    K: np.ndarray

    @property
    def depth(self) -> np.ndarray:
        return self.points[..., 2]

    def scaled(self, factor: float) -> "AnchorCloud":
        return AnchorCloud((self.points * np.float32(factor)).astype(np.float32), self.colours, self.K)


def depth_cloud(image: np.ndarray, depth: np.ndarray, K: np.ndarray) -> AnchorCloud:
    """The cloud of `image` [h, w, 3] uint8 with z-depth [h, w] (intrinsics K): a pixel without depth (sky, where a
    relative disparity is 0) is put as far as the farthest pixel that has one, so that it is drawn behind the scene
    as DUSt3R's points of the sky are, not left as a hole."""
    depth = np.asarray(depth, dtype=np.float64)
    if not (depth > 0).any():
        raise ValueError("the anchor's depth map has no positive value to make points of")
    depth = np.where(depth > 0, depth, depth.max())
    h, w = depth.shape
    return AnchorCloud((pixel_rays(K, w, h) * depth[..., None]).astype(np.float32), image, np.asarray(K, np.float64))


def dust3r_view(image: np.ndarray, index: int) -> dict:
    """DUSt3R's view dict of `image` [h, w, 3] uint8 (h and w multiples of 16), as its `load_images` makes it at
    its own long side: the image normalised to [-1, 1], its true shape, `idx`, and `instance` "0" (ViewCrafter's
    copy of the reference keeps the original's)."""
    x = torch.from_numpy(image.astype(np.float32).transpose(2, 0, 1) / 255.0)
    return {"img": ((x - 0.5) / 0.5)[None], "true_shape": np.int32([image.shape[:2]]), "idx": index,
            "instance": "0"}


def dust3r_cloud(model, image: np.ndarray, device: str | torch.device) -> AnchorCloud:
    """DUSt3R's point cloud of `image` [h, w, 3] uint8 (h and w multiples of 16: 288 x 512 in ViewCrafter) paired
    with a copy of itself, globally aligned as ViewCrafter's `run_dust3r` aligns it; in the copy's camera frame
    (ViewCrafter renders the last view's points), with DUSt3R's focal length and principal point."""
    from dust3r.cloud_opt import GlobalAlignerMode, global_aligner
    from dust3r.image_pairs import make_pairs
    from dust3r.inference import inference

    h, w = image.shape[:2]
    if h % 16 or w % 16:
        raise ValueError(f"DUSt3R's cloud needs an image whose sides are multiples of 16, not {w} x {h}")
    views = [dust3r_view(image, 0), dust3r_view(image, 1)]
    pairs = make_pairs(views, scene_graph="complete", prefilter=None, symmetrize=True)
    with torch.enable_grad():
        output = inference(pairs, model, device, batch_size=1, verbose=False)
        scene = global_aligner(output, device=device, mode=GlobalAlignerMode.PointCloudOptimizer, verbose=False)
        scene.compute_global_alignment(**ALIGNMENT)
    with torch.no_grad():
        c2w = scene.get_im_poses()[-1].double().cpu().numpy()
        world = scene.get_pts3d()[-1].double().cpu().numpy()
        focal = float(scene.get_focals()[-1].reshape(-1)[0])
        cx, cy = (float(v) for v in scene.get_principal_points()[-1].reshape(-1))
    points = (world - c2w[:3, 3]) @ c2w[:3, :3]
    K = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])
    return AnchorCloud(points.astype(np.float32), image, K)
