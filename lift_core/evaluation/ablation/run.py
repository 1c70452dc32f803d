"""Training every variant of the ablation on one scene and scoring its clean held-out views."""

from __future__ import annotations

import time

import torch

from lift_core.config import EvaluationSettings, TrainingSettings
from lift_core.evaluation.ablation.scenes import AblationScene, input_seen_masks
from lift_core.evaluation.ablation.variants import variant_settings
from lift_core.evaluation.splat_benchmark import score_views
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.trainer import Trainer


def synthetic_ablation(scene: AblationScene, settings: TrainingSettings, variants: list[str],
                       on_row=None, refine: EvaluationSettings | None = None) -> list[dict]:
    """Train each variant (names of ABLATION_VARIANTS or DIAGNOSTIC_VARIANTS) with the same budget; return one
    benchmark row each (`on_row` is called with each row as it is finished). `refine`: score after test-pose
    refinement, as `score_views` does."""
    rows = []
    seen = input_seen_masks(scene.test, next(v for v in scene.clean if v.is_input))
    for name in variants:
        variant = variant_settings(settings, name)
        start = time.perf_counter()
        field = scene.true_field if name == "true-offsets" else None
        trainer = Trainer(from_points(scene.points, scene.colours), scene.clean if name == "clean" else scene.distorted,
                          variant, scene.extent, field=field)
        result, _ = trainer.train()
        rows.append({"variant": name, "train_views": len(scene.clean), "test_views": len(scene.test),
                     "iterations": trainer.step,
                     **score_views(result, scene.test, torch.tensor(variant.background), seen, refine),
                     "seconds": round(time.perf_counter() - start, 1), "gaussians": len(result),
                     "device": trainer.log["device"]})
        if on_row is not None:
            on_row(rows[-1])
    return rows
