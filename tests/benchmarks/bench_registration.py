"""Benchmark: matching + alignment seconds and accuracy for chain vs star vs complete pairs on ~49 synthetic frames.

Run: python tests/benchmarks/bench_registration.py [--matchers flow,oracle] [--graphs chain,star,complete]
Writes one JSON row per (matcher, graph) to stdout; the table in docs/performance.md comes from it.
"""

from __future__ import annotations

import argparse
import json

from lift_core.alignment import AlignmentError
from lift_core.config import AlignmentSettings, MatchingSettings, TrajectorySettings
from lift_core.evaluation.registration import run_registration_benchmark, synthetic_source
from lift_core.matching import MatchingError


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--matchers", default="oracle,flow")
    parser.add_argument("--graphs", default="chain,star,complete")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=400, help="global alignment iterations")
    args = parser.parse_args()
    # 4 directions x 4 frames x 2 levels of the official plan: 16 clips, 49 views.
    trajectory = TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 4})
    scene = synthetic_source(0, trajectory, args.size)
    for matcher in args.matchers.split(","):
        for graph in args.graphs.split(","):
            settings = MatchingSettings(backend=matcher, pairs=graph, image_size=args.size,
                                        focal_prior_px=float(scene.K[0, 0]) if matcher == "flow" else None)
            try:
                row = run_registration_benchmark(scene, settings, AlignmentSettings(iterations=args.iterations))
            except (AlignmentError, MatchingError) as exc:
                row = {"matcher": matcher, "pair_graph": graph, "frames": len(scene.images), "status": "failed",
                       "error": str(exc)}
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
