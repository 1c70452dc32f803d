"""Frame generators behind one protocol (`FrameGenerator`) and the articulated runner that executes a plan."""

from __future__ import annotations

from lift_core.generation.base import ClipRequest, FrameGenerator, run_plan

__all__ = ["ClipRequest", "FrameGenerator", "make_generator", "run_plan"]


def make_generator(settings, depth_estimator=None) -> FrameGenerator:
    """Return the generator named by `settings.backend` (GenerationSettings). `warp` and `viewcrafter` take the
    anchor's depth from `depth_estimator` (the depth stage's protocol) in the plan's unit (`settings.depth_unit`), a
    later anchor's placed in the input view's scale as `settings.anchor_depth` says (`warp.anchor_depth`). The oracle
    is built by callers that hold a synthetic scene."""
    if settings.backend in ("warp", "viewcrafter"):
        from lift_core.depth.calibration import relative_depth

        def in_unit(depth):
            return relative_depth(depth, "depth", settings.depth_unit, settings.warp_median_depth)

        if settings.backend == "viewcrafter" and settings.viewcrafter.points == "dust3r":
            from lift_core.generation.viewcrafter import ViewCrafterGenerator, load_dust3r, load_model

            return ViewCrafterGenerator(*load_model(settings.viewcrafter), settings.viewcrafter,
                                        place=settings.anchor_depth == "input",
                                        dust3r=load_dust3r(settings.viewcrafter), in_unit=in_unit)
        if depth_estimator is None:
            raise ValueError(f"the {settings.backend} generator needs a depth estimator for the anchor frames")

        def depth_of(anchor):
            mono = depth_estimator.estimate(anchor)
            return relative_depth(mono.map, mono.kind, settings.depth_unit, settings.warp_median_depth)

        if settings.backend == "warp":
            from lift_core.generation.warp import WarpGenerator

            return WarpGenerator(depth_of, place=settings.anchor_depth == "input")
        from lift_core.generation.viewcrafter import ViewCrafterGenerator, load_model

        return ViewCrafterGenerator(*load_model(settings.viewcrafter), settings.viewcrafter, depth_of,
                                    settings.anchor_depth == "input")
    if settings.backend == "motionctrl":
        from lift_core.generation.motionctrl import MotionCtrlGenerator, load_pipeline

        return MotionCtrlGenerator(load_pipeline(settings.motionctrl), settings.motionctrl)
    if settings.backend == "frames":
        from lift_core.generation.frames import FramesGenerator

        return FramesGenerator(settings.frames_dir)
    raise ValueError(f"generation.backend {settings.backend!r} needs a synthetic scene; build OracleGenerator directly")
