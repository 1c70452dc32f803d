"""Benchmark: the `paper` preset's data path on the CPU, end to end: the official plan's 16 clips x 16 frames (241
views) at 1024 x 576, the chain's 240 pairs symmetrised (480 matcher calls), global alignment, calibration, a few
training iterations, the video and the export, with the networks replaced by what runs without weights or a GPU.

The input is view 0 of a synthetic scene (`lift3d synth --size 1024x576`); the `oracle` generator renders the scene's
true views along the plan (one ray a pixel: 0.8 s a frame instead of 3.6 s for 2 x 2), so the frames agree with
each other as a good video model's would, and the `flow` matcher
and `prior` depth stand in for MASt3R and Depth Anything V2. Every other setting is the paper preset's, except the
iterations (--iterations of the vanilla stage, as many of the distortion stage, --alignment-iterations), the video's
frames and the devices (cpu). The lift runs as `lift3d lift` in a child process with the workspace and Prefect
home in --out; what is printed is its wall time, its peak resident memory (the child's, from getrusage), the seconds
each stage took to compute (from its report: the run that computed it, when this one found it cached) and the
counts. A second run into the same --out with other --iterations reuses every stage before training.

Run: python tests/benchmarks/bench_paper_scale.py --out DIR [--iterations 1] [--alignment-iterations 100]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WIDTH, HEIGHT = 1024, 576


def lift_settings(iterations: int, alignment_iterations: int, video_frames: int) -> list[str]:
    """The overrides laid over the `paper` preset."""
    return ["generation.backend=oracle", f"render.width={WIDTH}", f"render.height={HEIGHT}", "render.supersample=1",
            "generation.fov_x_deg=60.0",                  # the synthetic camera's (RenderSettings.fov_x_deg)
            "matching.backend=flow", "matching.device=cpu", "depth.backend=prior", "depth.device=cpu",
            "training.device=cpu", f"training.vanilla_iterations={iterations}",
            f"training.distortion_iterations={iterations}", f"alignment.iterations={alignment_iterations}",
            f"output.video_frames={video_frames}"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="an empty folder for the scene, workspace and run")
    parser.add_argument("--scene", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=1, help="training iterations of each stage (one takes "
                        "about a minute on 2 cores)")
    parser.add_argument("--alignment-iterations", type=int, default=100)
    parser.add_argument("--video-frames", type=int, default=8)
    args = parser.parse_args()
    out = args.out.resolve()
    env = {**os.environ, "PREFECT_HOME": str(out / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_LOGGING_LEVEL": "WARNING"}
    command = [sys.executable, "-m", "flows.cli"]
    if not (out / "scene" / "images" / "0000.png").is_file():
        subprocess.run([*command, "synth", "--scene", str(args.scene), "--plan", "tiny", "--size",
                        f"{WIDTH}x{HEIGHT}",
                        "--out", str(out / "scene")], check=True, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
    lift = [*command, "lift", str(out / "scene" / "images" / "0000.png"), "--config", "paper", "--workspace",
            str(out / "ws"), "--out", str(out / "run"), "--json"]
    for setting in lift_settings(args.iterations, args.alignment_iterations, args.video_frames):
        lift += ["--set", setting]
    began = time.perf_counter()
    done = subprocess.run(lift, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - began
    peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20     # KiB on Linux
    if done.returncode != 0:
        sys.exit(f"lift3d lift exited {done.returncode}:\n{done.stderr[-4000:]}")
    report = json.loads((out / "run" / "report.json").read_text())
    rows = report["stages"]
    stages = {row["stage"]: row["computed_seconds"] for row in rows if not row["stage"].startswith("clip ")}
    levels: dict[int, float] = {}            # a level's clips run at once; each one's seconds count from the level's start
    for row in rows:
        if row["stage"].startswith("clip "):
            level = row["stage"].count("/") + 1
            levels[level] = max(levels.get(level, 0.0), row["computed_seconds"])
    stages = {"clips": sum(levels.values()), **stages}
    print(json.dumps({"wall_s": round(wall, 1), "peak_rss_gb": round(peak_gb, 2), "threads": report["threads"],
                      "stage_seconds": {k: round(v, 1) for k, v in stages.items()},
                      "cached": [row["stage"] for row in rows if row["state"] == "Cached"],
                      "clips": report["counts"]["clips"], "views": report["counts"]["views"],
                      "pairs": report["counts"]["pairs"],
                      "gaussians": report["counts"]["gaussians"], "size": [WIDTH, HEIGHT]}))


if __name__ == "__main__":
    main()
