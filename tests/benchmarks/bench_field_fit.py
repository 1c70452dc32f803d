"""Benchmark: how fast the distortion field can learn the ablation's true offsets when it is told them directly.

The field is fitted by regression (mean squared error, Adam, one training frame a step, the benchmark's field learning
rates) to `TrueOffsets` at a sample of the ablation scene's initial points, each frame at the points it sees (in the
image, in front of the camera: elsewhere the true offsets are undefined and the photometric loss does not see them);
the relative error (mean |learned - true| over mean |true|, over those points of all training frames) is printed at
each checkpoint. The first row is the floor of a field that is linear in the stamp at each point: the relative error
left by the best per-point fit a + t_i b + t_j c to the true offsets of the frames that see the point. Training
through the photometric loss gets a weaker signal than this, so the figure bounds what the field can learn in as many
iterations (docs/splatting.md).

Run: python tests/benchmarks/bench_field_fit.py [--size 64] [--distortion 4] [--steps 100,400,1500]
     [--spatial 32] [--stamp 9] [--coherence stamp|scene]
Writes one JSON row per checkpoint to stdout.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from lift_core.cameras import in_image, project_points
from lift_core.config import DistortionSettings, TrajectorySettings
from lift_core.evaluation.ablation import ablation_scene, ablation_settings
from lift_core.splatting.distortion import DistortionField, field_box
from lift_core.splatting.trainer import field_optimizer


def relative_error(field: DistortionField, means: torch.Tensor, targets: list) -> float:
    with torch.no_grad():
        err = sum(float((field(means[k], s)["position"] - o).norm(dim=1).sum()) for s, k, o in targets)
        return err / sum(float(o.norm(dim=1).sum()) for _, _, o in targets)


def linear_fit_residual(stamps: torch.Tensor, masks: torch.Tensor, offsets: torch.Tensor) -> float:
    """Relative error of the best per-point fit a + t_i b + t_j c, over the frames that see each point (at least 4).
    stamps [F, 2], masks [F, N] bool, offsets [F, N, 3]."""
    basis = torch.cat([torch.ones(len(stamps), 1), stamps], 1).double()
    err = total = 0.0
    for n in range(masks.shape[1]):
        k = masks[:, n]
        if int(k.sum()) < 4:
            continue
        y = offsets[k, n].double()
        fit = basis[k] @ torch.linalg.lstsq(basis[k], y).solution
        err += float((y - fit).norm(dim=1).sum())
        total += float(y.norm(dim=1).sum())
    return err / total


def seen(view, means: torch.Tensor) -> torch.Tensor:
    """Mask [N] of the points that project into `view`'s image in front of its camera."""
    uv, z = project_points(means.double().numpy(), view.c2w.double().numpy(), view.K.double().numpy())
    H, W = view.image.shape[:2]
    return torch.from_numpy(in_image(uv, z, W, H))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--distortion", type=float, default=4.0)
    parser.add_argument("--steps", default="100,400,1500")
    parser.add_argument("--spatial", type=int, default=32, help="field spatial resolution (the benchmark's 32)")
    parser.add_argument("--stamp", type=int, default=9, help="field stamp resolution (the benchmark's 9)")
    parser.add_argument("--points", type=int, default=4000)
    parser.add_argument("--coherence", default="stamp", help="the displacement's coherence (stamp or scene)")
    args = parser.parse_args()
    torch.manual_seed(0)
    scene = ablation_scene(0, TrajectorySettings.model_validate({"preset": "small"}), args.size,
                           DistortionSettings(displacement_px=args.distortion, coherence=args.coherence))
    true = scene.true_field
    points = torch.from_numpy(scene.points).float()
    means = points[torch.randperm(len(points))[:args.points]]
    masks = torch.stack([seen(v, means) for v in scene.distorted])
    everywhere = torch.stack([true(means, v.stamp)["position"] for v in scene.distorted])
    stamps = torch.stack([v.stamp for v in scene.distorted])
    print(json.dumps({"coherence": args.coherence,
                      "linear_fit_residual": round(linear_fit_residual(stamps, masks, everywhere), 3)}), flush=True)
    targets = [(stamp, k, offsets[k]) for stamp, k, offsets in zip(stamps, masks, everywhere)]
    settings = ablation_settings(800, len(scene.distorted))       # the ablation's field and its learning rates
    field = DistortionField(settings.field.model_copy(update={"spatial_resolution": args.spatial,
                                                              "stamp_resolution": args.stamp}), field_box(means))
    optimizer = field_optimizer(field, settings)
    checkpoints = sorted(int(s) for s in args.steps.split(","))
    order = torch.randint(len(targets), (checkpoints[-1],))
    true_mean = sum(float(o.norm(dim=1).mean()) for _, _, o in targets) / len(targets)
    start = time.perf_counter()
    for step in range(1, checkpoints[-1] + 1):
        stamp, k, offsets = targets[int(order[step - 1])]
        loss = (field(means[k], stamp)["position"] - offsets).pow(2).sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step in checkpoints:
            print(json.dumps({"steps": step, "spatial": args.spatial, "stamp": args.stamp,
                              "coherence": args.coherence,
                              "relative_error": round(relative_error(field, means, targets), 3),
                              "true_mean": round(true_mean, 4),
                              "seconds": round(time.perf_counter() - start, 1)}), flush=True)


if __name__ == "__main__":
    main()
