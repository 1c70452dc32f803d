"""The project's CPU 3DGS trainer beside OpenSplat's (pierotofy/OpenSplat, its CPU build) on fountain-P11: the same
training views at the same size with their true cameras, the same initial points (the project's triangulation,
`splat_benchmark.triangulated_points`), the same number of iterations, the same held-out views scored by
`splat_benchmark.score_views` (OpenSplat's Gaussians read from its .ply). Each trainer runs in a process of its own
under `/usr/bin/time -v`, one after the other: seconds per iteration (the process's wall time over the iterations,
loading and scoring included) and peak resident memory.

OpenSplat's scores from its .ply are not its own: its CPU path projects the means with the principal point at the
image centre and cuts each Gaussian at 3 standard deviations plus 2 pixels, so the project's renderer scores its .ply
far below OpenSplat's own renders. The row prints them as measured; docs/performance.md has its own renders' scores
(`--val --val-image V.png --val-render DIR`, one held-out view a run).

OpenSplat is built outside the project's dependencies by tests/benchmarks/build_opensplat.sh. It trains at its own
defaults otherwise (its SSIM weight, densification schedule and spherical-harmonics degree), with `--num-downscales 0`
(full size from the first step, as the project's trainer) and `--keep-crs` (its .ply in the COLMAP model's frame).

Run: python tests/benchmarks/bench_vs_opensplat.py --opensplat BUILD/opensplat [--iterations 300] [--size 384]
     [--test 0002,0005,0008] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[2]
FOUNTAIN = REPO.parent / "shared" / "data" / "strecha-fountain-p11"


def peak_and_seconds(command: list[str], log: Path) -> tuple[float, float, str]:
    """Run `command` under /usr/bin/time -v; return (wall seconds, peak resident GiB, its stdout)."""
    start = time.perf_counter()
    done = subprocess.run(["/usr/bin/time", "-v", *command], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    log.write_text(done.stdout + "\n" + done.stderr)
    if done.returncode != 0:
        raise SystemExit(f"{command[0]} failed ({done.returncode}); see {log}")
    peak_kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", done.stderr).group(1))
    return seconds, peak_kib / 2**20, done.stdout


def scene_and_split(size: int, test_names: list[str]):
    from lift_core.evaluation.registration import colmap_source

    names = sorted(p.stem for p in (FOUNTAIN / "images").iterdir())
    scene = colmap_source(FOUNTAIN, size)
    test = [names.index(t) for t in test_names]
    return scene, names, test, [v for v in range(len(names)) if v not in test]


def ours(args) -> None:
    """The project's trainer (the `bench-splat` preset's vanilla 3DGS at `iterations`), its row on stdout."""
    import torch

    from lift_core.evaluation import splat_benchmark as SB

    scene, _, test, _ = scene_and_split(args.size, args.test.split(","))
    settings = SB.benchmark_settings(args.iterations, "cpu")
    row = SB.splat_benchmark(scene, test, settings, None)
    del row["curve"]
    print(json.dumps({**row, "threads": torch.get_num_threads()}))


def opensplat_input(folder: Path, size: int, test_names: list[str]) -> tuple[int, int]:
    """The training views at `size` and their true cameras as a binary COLMAP model with the project's initial points;
    returns (points, training views)."""
    import pycolmap

    from lift_core.evaluation.colmap import ColmapPoints, write_colmap_text
    from lift_core.evaluation.splat_benchmark import triangulated_points

    scene, names, test, train = scene_and_split(size, test_names)
    points, colours = triangulated_points(scene, train)
    (folder / "images").mkdir(parents=True)
    for v in train:
        cv2.imwrite(str(folder / "images" / f"{names[v]}.png"), cv2.cvtColor(scene.images[v], cv2.COLOR_RGB2BGR))
    H, W = scene.images.shape[1:3]
    empty = np.zeros(0, np.int64)
    write_colmap_text(folder / "text", [f"{names[v]}.png" for v in train], scene.c2w[train], scene.K, W, H,
                      ColmapPoints(points.astype(np.float64), colours, np.zeros(len(points)), empty, empty,
                                   np.zeros((0, 2))))
    (folder / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction(str(folder / "text")).write_binary(str(folder / "sparse" / "0"))
    return len(points), len(train)


def score_ply(ply: Path, size: int, test_names: list[str]) -> dict:
    import torch

    from lift_core.config import load_config
    from lift_core.evaluation.splat_benchmark import score_views, to_view
    from lift_core.splatting.gaussians import load_ply

    scene, _, test, _ = scene_and_split(size, test_names)
    gaussians = load_ply(ply)
    background = torch.tensor(load_config("bench-splat").training.background)
    return {**score_views(gaussians, [to_view(scene, v) for v in test], background), "gaussians": len(gaussians)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--opensplat", type=Path, help="the opensplat binary (tests/benchmarks/build_opensplat.sh)")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--size", type=int, default=384, help="longest image side, pixels")
    parser.add_argument("--test", default="0002,0005,0008", help="held-out views, by image name")
    parser.add_argument("--out", type=Path, default=None, help="where the logs and OpenSplat's input go")
    parser.add_argument("--ours", action="store_true", help=argparse.SUPPRESS)        # the child process
    args = parser.parse_args()
    if args.ours:
        return ours(args)
    if args.opensplat is None or not args.opensplat.is_file():
        raise SystemExit("--opensplat: the opensplat binary is needed (tests/benchmarks/build_opensplat.sh builds it)")
    out = args.out or Path(tempfile.mkdtemp(prefix="vs-opensplat-"))
    out.mkdir(parents=True, exist_ok=True)
    common = ["--iterations", str(args.iterations), "--size", str(args.size), "--test", args.test]
    seconds, peak, stdout = peak_and_seconds([sys.executable, __file__, "--ours", *common], out / "ours.log")
    row = json.loads(stdout.strip().splitlines()[-1])
    rows = {"lift3d": {**{k: row[k] for k in ("psnr", "ssim", "lpips", "gaussians", "initial_points")},
                       "seconds": round(seconds, 1), "seconds_per_iteration": round(seconds / args.iterations, 4),
                       "peak_gib": round(peak, 2), "threads": row["threads"]}}
    points, train = opensplat_input(out / "input", args.size, args.test.split(","))
    command = [str(args.opensplat), str(out / "input"), "--cpu", "-n", str(args.iterations), "--num-downscales", "0",
               "--keep-crs", "-o", str(out / "opensplat.ply")]
    seconds, peak, _ = peak_and_seconds(command, out / "opensplat.log")
    rows["opensplat"] = {**score_ply(out / "opensplat.ply", args.size, args.test.split(",")),
                         "initial_points": points, "seconds": round(seconds, 1),
                         "seconds_per_iteration": round(seconds / args.iterations, 4), "peak_gib": round(peak, 2)}
    print(json.dumps({"scene": "strecha-fountain-p11", "size": args.size, "iterations": args.iterations,
                      "train_views": train, "test": args.test, "rows": rows, "out": str(out)}))


if __name__ == "__main__":
    main()
