"""Benchmark: the seconds of each training step at the paper's scale, timed inside `Trainer.train`.

The lift of bench_paper_scale.py (its settings, --out DIR and --iterations of each training stage) runs in this
process with every `Trainer._iteration` timed, so what is printed is the steps alone: no setup (views, the initial
Gaussians, the optimiser), checkpoint or evaluation. The stages before training come from DIR's cache: run
bench_paper_scale.py into DIR first. The training stage itself must compute; where DIR holds it for these
--iterations, nothing is timed and the script says so.

Run: python tests/benchmarks/bench_train_steps.py --out DIR [--iterations 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from bench_paper_scale import lift_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="a folder bench_paper_scale.py has run into")
    parser.add_argument("--iterations", type=int, default=2, help="training iterations of each stage")
    args = parser.parse_args()
    out = args.out.resolve()
    image = out / "scene" / "images" / "0000.png"
    if not image.is_file():
        sys.exit(f"{image} is missing: run tests/benchmarks/bench_paper_scale.py --out {args.out} first")
    os.environ.update({"PREFECT_HOME": str(out / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                       "PREFECT_LOGGING_LEVEL": "WARNING"})
    from flows.cli import main as lift3d
    from lift_core.splatting.trainer import Trainer

    steps: list[dict] = []
    iteration = Trainer._iteration

    def timed(trainer: Trainer) -> dict:
        began = time.perf_counter()
        terms = iteration(trainer)
        stage = "distortion" if trainer.step >= trainer.s.vanilla_iterations else "vanilla"
        steps.append({"step": trainer.step, "stage": stage, "seconds": round(time.perf_counter() - began, 2)})
        return terms

    Trainer._iteration = timed
    argv = ["lift", str(image), "--config", "paper", "--workspace", str(out / "ws"), "--out", str(out / "run-steps")]
    for setting in lift_settings(args.iterations, 100, 8):
        argv += ["--set", setting]
    code = lift3d(argv)
    if code:
        sys.exit(f"lift3d lift exited {code}")
    if not steps:
        sys.exit(f"training at --iterations {args.iterations} is cached in {out / 'ws'}: delete "
                 f"{out / 'ws' / 'results'}/gaussians-* or choose other --iterations")
    print(json.dumps({"iterations": args.iterations, "steps": steps,
                      "mean_seconds": round(sum(s["seconds"] for s in steps) / len(steps), 2)}))


if __name__ == "__main__":
    main()
