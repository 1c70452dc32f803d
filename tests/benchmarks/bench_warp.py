"""Benchmark: seconds per 256x256 frame of the weight-free `warp` generator (median over the `tiny` plan's frames),
with the true depth of synthetic scene 1, and PSNR against the true render on pixels that needed no inpainting.

Run: python tests/benchmarks/bench_warp.py
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from lift_core.config import RenderSettings, SceneSettings, TrajectorySettings
from lift_core.generation.base import clip_request
from lift_core.generation.warp import WarpGenerator
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory


def main() -> None:
    settings = RenderSettings(width=256, height=256, supersample=2)
    scene = make_scene(SceneSettings(seed=1))
    K = default_intrinsics(settings)
    view = render(scene, np.eye(4), K, settings)
    plan = plan_trajectory(TrajectorySettings.model_validate("tiny"))
    gen = WarpGenerator(lambda anchor: view.depth)
    per_frame, psnrs, holes = [], [], []
    for clip in plan.clips:
        start = time.perf_counter()
        frames = gen.generate(clip_request(plan, clip, view.rgb, K, seed=0))
        per_frame.append((time.perf_counter() - start) / (len(frames) - 1))
        for k in range(1, len(frames)):
            truth = render(scene, plan.c2w[clip.views[k]], K, settings).rgb
            ok = ~gen.last_holes[k]
            psnrs.append(10 * np.log10(255**2 / np.mean((frames[k][ok].astype(float) - truth[ok]) ** 2)))
            holes.append(1 - ok.mean())
    print(json.dumps({"size": 256, "seconds_per_frame_median": round(statistics.median(per_frame), 4),
                      "psnr_db_min": round(min(psnrs), 2), "psnr_db_median": round(statistics.median(psnrs), 2),
                      "inpainted_fraction_median": round(statistics.median(holes), 3)}))


if __name__ == "__main__":
    main()
