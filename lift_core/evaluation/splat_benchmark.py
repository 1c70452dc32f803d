"""Splatting on real photographs: vanilla 3DGS trained on a COLMAP scene's views with their true cameras, scored on
held-out views (`splat_benchmark`); initial points triangulated by the flow matcher on consecutive training views with
the true cameras. `score_views` scores any held-out views, optionally after test-pose refinement (the ablation on
synthetic truth, lift_core.evaluation.ablation, scores with it too).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from lift_core.alignment import merge_point_cloud
from lift_core.cameras import scale_intrinsics
from lift_core.config import EvaluationSettings, TrainingSettings, load_config
from lift_core.evaluation.metrics import image_scores, lpips_models, masked_psnr
from lift_core.evaluation.protocol import median_depth, refine_pose
from lift_core.evaluation.registration import GroundTruthScene
from lift_core.matching.flow import FlowMatcher
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.render import View, render_view
from lift_core.splatting.trainer import Trainer, scene_extent


def triangulated_points(scene: GroundTruthScene, views: list[int], pointmap_size: int = 96):
    """Points [M, 3] and colours [M, 3] uint8 triangulated from flow between consecutive `views` with the true
    cameras (metric, in the scene's frame)."""
    matcher = FlowMatcher(pointmap_size, max(scene.images.shape[1:3]))
    pairs = list(zip(views[:-1], views[1:]))
    pms = matcher.match(scene.images, pairs, K=scene.K, w2c=np.linalg.inv(scene.c2w))
    h, w = pms[0].conf_i.shape
    H, W = scene.images.shape[1:3]
    K_pm = scale_intrinsics(scene.K, (W, H), (w, h))
    depth = np.stack([pm.pts_i[..., 2] for pm in pms]).astype(np.float32)
    index = [i for i, _ in pairs]
    valid = depth[depth > 0]
    return merge_point_cloud(scene.images[index], scene.c2w[index], K_pm, depth, np.stack([pm.conf_i for pm in pms]),
                             0.3, 0.005 * float(np.median(valid)))


def to_view(scene: GroundTruthScene, v: int) -> View:
    return View(torch.from_numpy(scene.images[v]).float() / 255.0, torch.from_numpy(scene.c2w[v]).float(),
                     torch.from_numpy(scene.K).float())


def score_views(gaussians, views: list[View], background: torch.Tensor,
                seen: list[torch.Tensor] | None = None, refine: EvaluationSettings | None = None) -> dict:
    """PSNR, SSIM and LPIPS (AlexNet; None when its weights are not installed) of the Gaussians on `views`, means over
    the views (no distortion offsets). With `seen` (one [H, W] mask a view, `input_seen_masks`), also
    "psnr_input_seen": the PSNR of the squared error pooled over the masked pixels of all the views. With `refine`
    (refine_iterations > 0), the paper's protocol: each view's pose is first refined against the frozen Gaussians
    (`protocol.refine_pose`), the scores are those at the refined poses, and the same scores at the true poses come
    as "<key>_before"."""
    scored = {"": views}
    if refine is not None and refine.refine_iterations > 0:
        scored = {"_before": views, "": []}
        for v in views:
            c2w = v.c2w.double().numpy()
            refined, _ = refine_pose(gaussians, v.image, v.K.double().numpy(), c2w, refine, background,
                                     median_depth(gaussians, np.linalg.inv(c2w)))
            scored[""].append(replace(v, c2w=torch.from_numpy(refined).float()))
    lpips = lpips_models(("alex",))
    row = {}
    for suffix, posed in scored.items():
        with torch.no_grad():
            renders = [render_view(gaussians, v, background).rgb.clamp(0, 1) for v in posed]
        scores = [image_scores(r, v.image, lpips) for r, v in zip(renders, posed)]
        row.update({key + suffix: None if scores[0][key] is None else float(np.mean([s[key] for s in scores]))
                    for key in ("psnr", "ssim", "lpips")})
        if seen is not None:
            row["psnr_input_seen" + suffix] = masked_psnr(renders, [v.image for v in posed], seen)
    return row


def benchmark_settings(iterations: int = 100_000, device: str = "auto") -> TrainingSettings:
    """The real-photo benchmark's training settings: the `bench-splat` preset (configs/bench-splat.yaml), at most
    `iterations`, densifying until then."""
    preset = load_config("bench-splat").training
    return preset.model_copy(update={"vanilla_iterations": iterations, "device": device,
                                     "densification": preset.densification.model_copy(update={"stop": iterations})})


def splat_benchmark(scene: GroundTruthScene, test: list[int], settings: TrainingSettings,
                    max_seconds: float | None) -> dict:
    """Train vanilla 3DGS on all views but `test`; return the benchmark row with the PSNR-over-time curve."""
    start = time.perf_counter()
    train = [v for v in range(len(scene.images)) if v not in test]
    points, colours = triangulated_points(scene, train)
    gaussians = from_points(points, colours)
    test_views = [to_view(scene, v) for v in test]
    trainer = Trainer(gaussians, [to_view(scene, v) for v in train], settings, scene_extent(scene.c2w[train, :3, 3]),
                      eval_views=test_views)
    remaining = None if max_seconds is None else max_seconds - (time.perf_counter() - start)
    result, log = trainer.train(max_seconds=remaining)
    return {"variant": "vanilla", "train_views": len(train), "test_views": len(test), "iterations": trainer.step,
            **score_views(result, test_views, torch.tensor(settings.background)),
            "seconds": round(time.perf_counter() - start, 1), "gaussians": len(result), "initial_points": len(points),
            "device": log["device"],
            "curve": [{"step": e["step"], "seconds": e["seconds"], "psnr": round(e.get("psnr", float("nan")), 3)}
                      for e in log["eval"]]}
