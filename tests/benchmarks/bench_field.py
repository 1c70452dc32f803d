"""Benchmark: seconds of the distortion field's forward and backward at a training step, and the process's peak
resident memory.

The field has a preset's settings (`training.field`, the `paper` preset's by default) over --n Gaussians spread in a
box, at --stamps frame stamps (a training step asks for its views' stamps and, for L_distort, the input's: three at
the paper's batch of two). The heads' last layers start at random instead of at zero so every layer gets a gradient,
as after the first steps. The loss is the offsets' sum of squares; what is timed is the field's call and the
backward, after one warm-up step.

Run: python tests/benchmarks/bench_field.py [--n 817812] [--stamps 3] [--preset paper] [--steps 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from lift_core.config import load_config
from lift_core.splatting.distortion import DistortionField


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=817812, help="Gaussians (the paper-scale benchmark's count)")
    parser.add_argument("--stamps", type=int, default=3)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=2)
    args = parser.parse_args()
    settings = load_config(args.preset).training.field
    generator = torch.Generator().manual_seed(0)
    means = (torch.rand(args.n, 3, generator=generator) * 2 - 1).requires_grad_()
    field = DistortionField(settings, torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    with torch.no_grad():
        for head in field.heads.values():
            head[-1].weight.normal_(0.0, 0.01, generator=generator)
    stamps = torch.rand(args.stamps, 2, generator=generator) * 2 - 1

    def step() -> tuple[float, float]:
        began = time.perf_counter()
        offsets = field(means, stamps)
        forward = time.perf_counter() - began
        sum(o.square().sum() for o in offsets.values()).backward()
        return forward, time.perf_counter() - began - forward

    step()
    times = [step() for _ in range(args.steps)]
    print(json.dumps({"gaussians": args.n, "stamps": args.stamps, "preset": args.preset,
                      "threads": torch.get_num_threads(),
                      "forward_s": round(min(t[0] for t in times), 2), "backward_s": round(min(t[1] for t in times), 2),
                      "step_s": round(min(sum(t) for t in times), 2),
                      "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)}))


if __name__ == "__main__":
    main()
