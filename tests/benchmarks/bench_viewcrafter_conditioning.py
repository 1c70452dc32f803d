"""What the `viewcrafter` backend's conditioning renders hold, on a synthetic scene: for every frame of every clip of a
config's plan, the share of pixels its points reach (ViewCrafter's point rule at DUSt3R's 288 x 512,
`viewcrafter.conditioning` with `points: depth`), and at frames 12 and 24 the PSNR of the reached pixels against the
true view.

Each anchor's depth is the scene's true depth in the plan's unit as the backend measures it (`generation.depth_unit`:
median `warp_median_depth`, or the input view's centre pixel at 1); a second-level anchor is the true view at the end
of its parent clip, its depth in the input's scale (what `generation.anchor_depth: input` aims at).

Run: python tests/benchmarks/bench_viewcrafter_conditioning.py [--config paper-viewcrafter] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lift_core.config import RenderSettings, SceneSettings, load_config, with_overrides
from lift_core.generation.anchor_cloud import depth_cloud
from lift_core.generation.viewcrafter import MODELS, conditioning
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory

PSNR_FRAMES = (12, 24)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="paper-viewcrafter")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    config = with_overrides(load_config(args.config), args.set)
    h, w = MODELS[config.generation.viewcrafter.model][3]
    settings = RenderSettings(width=w, height=h, supersample=1)
    scene, K = make_scene(SceneSettings()), default_intrinsics(settings)
    plan = plan_trajectory(config.trajectory)
    start = time.perf_counter()
    first = render(scene, np.eye(4), K, settings)
    g = config.generation
    # scene units per plan unit
    scale = (first.depth[h // 2, w // 2] if g.depth_unit == "centre" else
             np.median(first.depth[first.depth > 0]) / g.warp_median_depth)
    print(f"plan {config.trajectory.frames_per_clip} frames x {len(plan.clips)} clips, depth_unit {g.depth_unit}: "
          f"{scale:.3f} scene units a plan unit\n")
    print("| clip | least reached (frame) | frame 12 | frame 24 | PSNR of the reached, 12 / 24 (dB) |")
    print("|---|---|---|---|---|")
    least = (1.0, None, None)
    for clip in plan.clips:
        anchor_c2w = plan.c2w[clip.anchor].copy()
        anchor_c2w[:3, 3] *= scale
        anchor = first if clip.anchor == 0 else render(scene, anchor_c2w, K, settings)
        c2w = plan.clip_c2w(clip)
        renders, reached = conditioning(depth_cloud(anchor.rgb, anchor.depth / scale, K), c2w, anchor.rgb)
        share = reached.reshape(len(c2w), -1).mean(axis=1)
        worst = int(np.argmin(share))
        if share[worst] < least[0]:
            least = (float(share[worst]), clip.id, worst)
        psnr = []
        for frame in PSNR_FRAMES:
            if frame >= len(c2w) or not reached[frame].any():
                psnr.append("-")
                continue
            pose = anchor_c2w @ _scaled(c2w[frame], scale)
            truth = render(scene, pose, K, settings).rgb.astype(np.float64) / 255.0
            err = ((renders[frame][reached[frame]] - truth[reached[frame]]) ** 2).mean()
            psnr.append(f"{10 * np.log10(1 / err):.1f}")
        cells = [f"{share[f]:.0%}" if f < len(share) else "-" for f in PSNR_FRAMES]
        print(f"| {clip.id} | {share[worst]:.0%} ({worst}) | {cells[0]} | {cells[1]} | {' / '.join(psnr)} |")
    print(f"\nleast reached frame: {least[0]:.1%} (clip {least[1]}, frame {least[2]}); "
          f"{time.perf_counter() - start:.0f} s")


def _scaled(c2w: np.ndarray, scale: float) -> np.ndarray:
    out = c2w.copy()
    out[:3, 3] *= scale
    return out


if __name__ == "__main__":
    main()
