"""Benchmark: seconds to ray cast one synthetic frame (median of repeats); numbers go to docs/performance.md.

Run: python tests/benchmarks/bench_render.py [--size 256] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from lift_core.config import RenderSettings, SceneSettings
from lift_core.synthetic import default_intrinsics, make_scene, render


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    scene = make_scene(SceneSettings(seed=1))
    rows = []
    for ss in (1, 2):
        settings = RenderSettings(width=args.size, height=args.size, supersample=ss)
        K = default_intrinsics(settings)
        render(scene, np.eye(4), K, settings)  # warm-up
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            render(scene, np.eye(4), K, settings)
            times.append(time.perf_counter() - start)
        rows.append({"size": args.size, "supersample": ss, "seconds_median": round(statistics.median(times), 4),
                     "objects": len(scene.objects), "threads": torch.get_num_threads()})
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
