"""Splatting benchmark on real photographs: train on a COLMAP scene's views with their true cameras, score held-out
views. Initial points are triangulated by the flow matcher on consecutive training views with the true cameras (each
pair's unit baseline scaled to the true one)."""

from __future__ import annotations

import time

import numpy as np
import torch

from lift_core.alignment import merge_point_cloud
from lift_core.cameras import scale_intrinsics
from lift_core.config import TrainingSettings
from lift_core.evaluation.metrics import LPIPS
from lift_core.evaluation.registration import GroundTruthScene
from lift_core.matching.flow import FlowMatcher
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.trainer import Trainer, TrainView, render_view


def triangulated_points(scene: GroundTruthScene, views: list[int], pointmap_size: int = 96):
    """Points [M, 3] and colours [M, 3] uint8 from flow between consecutive `views`, placed with the true cameras."""
    matcher = FlowMatcher(pointmap_size, max(scene.images.shape[1:3]), focal_prior_px=float(scene.K[0, 0]))
    pairs = list(zip(views[:-1], views[1:]))
    pms = matcher.match(scene.images, pairs)
    h, w = pms[0].conf_i.shape
    H, W = scene.images.shape[1:3]
    K_pm = scale_intrinsics(scene.K, (W, H), (w, h))
    depth, conf, c2w, images = [], [], [], []
    for (i, j), pm in zip(pairs, pms):
        baseline = np.linalg.norm(scene.c2w[j, :3, 3] - scene.c2w[i, :3, 3])
        depth.append(pm.pts_i[..., 2] * baseline)
        conf.append(pm.conf_i)
        c2w.append(scene.c2w[i])
        images.append(scene.images[i])
    depth = np.stack(depth)
    valid = depth[depth > 0]
    return merge_point_cloud(np.stack(images), np.stack(c2w), K_pm, depth.astype(np.float32), np.stack(conf), 0.3,
                             0.005 * float(np.median(valid)))


def to_view(scene: GroundTruthScene, v: int) -> TrainView:
    return TrainView(torch.from_numpy(scene.images[v]).float() / 255.0, torch.from_numpy(scene.c2w[v]).float(),
                     torch.from_numpy(scene.K).float())


def splat_benchmark(scene: GroundTruthScene, test: list[int], settings: TrainingSettings,
                    max_seconds: float | None) -> dict:
    """Train vanilla 3DGS on all views but `test`; return the benchmark row with the PSNR-over-time curve."""
    start = time.perf_counter()
    train = [v for v in range(len(scene.images)) if v not in test]
    points, colours = triangulated_points(scene, train)
    gaussians = from_points(points, colours)
    centres = scene.c2w[train, :3, 3]
    extent = float(1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max())
    trainer = Trainer(gaussians, [to_view(scene, v) for v in train], settings, extent,
                      eval_views=[to_view(scene, v) for v in test])
    remaining = None if max_seconds is None else max_seconds - (time.perf_counter() - start)
    result, log = trainer.train(max_seconds=remaining)
    final = trainer.evaluate()
    lpips = None
    if LPIPS.available("alex"):
        metric = LPIPS("alex")
        with torch.no_grad():
            lpips = float(np.mean([float(metric(render_view(result, to_view(scene, v), trainer.background).rgb.clamp(0, 1),
                                                to_view(scene, v).image)) for v in test]))
    return {"variant": "vanilla", "train_views": len(train), "test_views": len(test), "iterations": trainer.step,
            "psnr": final["psnr"], "ssim": final["ssim"], "lpips": lpips,
            "seconds": round(time.perf_counter() - start, 1), "gaussians": len(result), "initial_points": len(points),
            "curve": [{"step": e["step"], "seconds": e["seconds"], "psnr": round(e.get("psnr", float("nan")), 3)}
                      for e in log["eval"]]}
