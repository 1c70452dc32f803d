"""`lift3d plan`, `lift3d synth` and `lift3d generate`: the trajectory plan, synthetic scenes, a plan's clips."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from flows.cli.common import UsageError, config_of, emit, trajectory_of
from lift_core.config import load_config, validate_settings, with_overrides


def _size(value: str) -> tuple[int, int]:
    parts = value.lower().split("x")
    if len(parts) > 2 or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"{value!r}: N or WxH in pixels, e.g. 256 or 1024x576")
    return int(parts[0]), int(parts[-1])


def cmd_plan(args) -> int:
    from lift_core.config import LiftConfig, MotionCtrlSettings, TrajectorySettings
    from lift_core.generation.motionctrl import motionctrl_rt
    from lift_core.trajectory import camera_path, plan_trajectory

    if args.file and args.config:
        raise UsageError("give --file or --config, not both")
    if args.config:
        config = load_config(args.config)
    else:
        trajectory = TrajectorySettings(file=args.file) if args.file else trajectory_of(args.preset, "--preset")
        config = LiftConfig(trajectory=trajectory)
    config = with_overrides(config, args.set or [])
    plan = plan_trajectory(config.trajectory)
    if args.poses:
        if args.motionctrl_rt:
            raise UsageError("--poses prints the camera-path file; ask for --motionctrl-rt separately")
        emit(camera_path(plan), True)
        return 0
    summary = plan.summary()
    if args.motionctrl_rt:
        speed = config.generation.motionctrl.speed
        if args.speed is not None:
            speed = validate_settings(MotionCtrlSettings, {"speed": args.speed}, "--speed").speed
        summary["speed"] = speed
        summary["rt"] = {clip.id: motionctrl_rt(plan.clip_c2w(clip), speed).tolist() for clip in plan.clips}
    elif args.speed is not None:
        raise UsageError("--speed only applies with --motionctrl-rt")
    emit(summary, args.json)
    return 0


def cmd_synth(args) -> int:
    from lift_core.config import RenderSettings, SceneSettings
    from lift_core.evaluation.datasets import write_scene_folder

    out = Path(args.out)
    if (out / "images").is_dir() and any((out / "images").iterdir()) and not args.overwrite:
        raise UsageError(f"--out {out}: already holds images; choose another folder or pass --overwrite")
    start = time.perf_counter()
    width, height = args.size
    meta = write_scene_folder(out, validate_settings(SceneSettings, {"seed": args.scene}, "--scene"),
                              trajectory_of(args.plan),
                              validate_settings(RenderSettings, {"width": width, "height": height}, "--size"))
    emit({"out": str(out), "views": meta["views"], "seconds": round(time.perf_counter() - start, 3)}, args.json)
    return 0


def cmd_generate(args) -> int:
    import numpy as np

    from lift_core.cameras import intrinsics_from_fov
    from lift_core.config import DepthSettings, GenerationSettings, SceneSettings
    from lift_core.generation.frames import write_clips
    from lift_core.images import read_input_image
    from lift_core.pipeline import generator_for
    from lift_core.synthetic import default_intrinsics, make_scene, render
    from lift_core.trajectory import plan_trajectory

    config = config_of(args)
    generation = config.generation.model_dump()
    for key, value in (("backend", args.backend), ("frames_dir", args.frames_dir), ("fov_x_deg", args.fov),
                       ("seed", args.seed)):
        if value is not None:
            generation[key] = value
    generation = validate_settings(GenerationSettings, generation, "generation options")
    plan = plan_trajectory(trajectory_of(args.plan) if args.plan else config.trajectory)
    out = Path(args.out)
    if (out / "clips").is_dir() and any((out / "clips").iterdir()) and not args.overwrite:
        raise UsageError(f"--out {out}: already holds clips; choose another folder or pass --overwrite")
    scene = validate_settings(SceneSettings, {"seed": args.scene}, "--scene")
    if generation.backend == "oracle":
        K = default_intrinsics(config.render)
        image = render(make_scene(scene), np.eye(4), K, config.render).rgb
    else:
        if not args.image:
            raise UsageError(f"the {generation.backend} backend needs an IMAGE")
        image, _ = read_input_image(args.image, config.input.min_side, config.input.max_side)
        K = intrinsics_from_fov(image.shape[1], image.shape[0], generation.fov_x_deg)
    depth = config.depth if config.depth.backend != "oracle" else DepthSettings()
    generator = generator_for(generation, depth, scene, config.render, config.distortion)
    start = time.perf_counter()
    summary = write_clips(out, generator, plan, image, K, generation.seed,
                          on_clip=lambda done, total, clip: print(f"clip {done}/{total}: {clip}", file=sys.stderr))
    emit({**summary, "seconds": round(time.perf_counter() - start, 3)}, args.json)
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("plan", help="print the articulated trajectory plan's summary, or its camera path")
    p.add_argument("--preset", default="official", help="trajectory preset (official, small, tiny, viewcrafter)")
    p.add_argument("--config", help="take the trajectory from this config (YAML path or preset name)")
    p.add_argument("--file", help="a camera-path JSON (or a nerfstudio camera-path export) of your own clips")
    p.add_argument("--poses", action="store_true", help="print the plan as a camera-path JSON (every clip's 4x4 "
                   "poses), the format --file and trajectory.file read")
    p.add_argument("--motionctrl-rt", action="store_true", help="add \"rt\": each clip's camera rows [T x 12] as "
                   "the motionctrl generator feeds them to the UNet")
    p.add_argument("--speed", type=float, help="with --motionctrl-rt: MotionCtrl's speed (default: --config's "
                   "generation.motionctrl.speed, else 1.0)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting, e.g. "
                   "trajectory.frames_per_clip=14 or generation.motionctrl.speed=1.6 (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("synth", help="write a synthetic ground-truth scene (images, depth, COLMAP text cameras)")
    p.add_argument("--scene", type=int, default=0, help="scene number (its seed)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--plan", default="tiny", help="trajectory preset whose views are rendered")
    p.add_argument("--size", type=_size, default=(256, 256), help="image size in pixels: N (square) or WxH, e.g. "
                   "1024x576 (default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace images already in --out")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("generate", help="generate the plan's clips from one image")
    p.add_argument("image", nargs="?", help="input image (not needed for --backend oracle)")
    p.add_argument("--backend", choices=["warp", "frames", "oracle"], help="generator (default: config's, warp)")
    p.add_argument("--plan", help="trajectory preset (default: the config's trajectory)")
    p.add_argument("--out", required=True, help="output folder: clips/<clip id>/NNN.png and cameras.json")
    p.add_argument("--frames-dir", help="frames backend: folder with one sub-folder or video per clip")
    p.add_argument("--fov", type=float, help="horizontal field of view of the input image in degrees (default 60)")
    p.add_argument("--scene", type=int, default=0, help="oracle backend: synthetic scene number")
    p.add_argument("--seed", type=int)
    p.add_argument("--config", help="config YAML or preset")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_generate)
