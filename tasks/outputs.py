"""The last two stage tasks of a lift: render the novel-view video into the store, and export the run folder's files
(lift_core.export.write_run_folder: Gaussians as PLY and .splat, the mp4, frames with COLMAP text cameras and
nerfstudio transforms.json, the registered point cloud, depth previews). The export is complete when its
`manifest.json`, written last, names its key."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task

from lift_core import pipeline
from lift_core.config import LiftConfig
from lift_core.export import run_folder_damage, write_run_folder
from lift_core.trajectory import Plan
from tasks.accelerator import rasterizer_ready
from tasks.progress import ProgressBar
from tasks.stages import INPUT_SIZE, PERSIST, read_array, read_gaussians, read_registration, read_views
from tasks.workspace import StageCache, StageRef, Workspace

RENDER = StageCache(stage="video", version="1",
                    reads=("output.video_frames", "output.video_fps", "output.video_sweep", "output.video_path",
                           "training.background", *INPUT_SIZE))


@task(name="render-video", cache_policy=RENDER, **PERSIST)
def render_video(ws: Workspace, image: StageRef, gaussians: StageRef, registration: StageRef, plan: Plan,
                 config: LiftConfig) -> StageRef:
    """Render the canonical Gaussians along a loop through the covered views (or `output.video_path`); store
    `frames` [F, H, W, 3] uint8 and `path` [F, 4, 4] (OpenCV c2w)."""
    key = RENDER.key(locals())
    (g, _), reg = read_gaussians(ws, gaussians), read_registration(ws, registration)
    rasterizer_ready(config.training)
    frames, path = pipeline.novel_view_video(g, reg, plan, config, ProgressBar("video", get_run_logger(), "frame"))
    store, group = ws.store(), ws.group(image.image, "video", key)
    store.write_array(group, "frames", frames)
    store.write_array(group, "path", path)
    store.mark_complete(group, fps=config.output.video_fps)
    return StageRef(stage="video", key=key, image=image.image, group=group,
                    facts={"frames": len(frames), "fps": config.output.video_fps})


def export_ready(inputs: dict, key: str, stage: str) -> bool:
    """The export of `key` is in place: its manifest names the key, and every file it lists is there with the
    SHA-256 it records (`run_folder_damage`)."""
    return run_folder_damage(inputs["out"], key) is None


EXPORT = StageCache(stage="export", version="2", ready=export_ready, output=None,
                    reads=("output.depth_previews", "output.video_fps"))


@task(name="export", cache_policy=EXPORT, **PERSIST)
def export(ws: Workspace, image: StageRef, clips: list[StageRef], registration: StageRef, calibrated: StageRef,
           gaussians: StageRef, video: StageRef, plan: Plan, config: LiftConfig, out: str) -> StageRef:
    """Write the run folder's files (see the module docstring) and, last, `manifest.json`."""
    key = EXPORT.key(locals())
    store = ws.store()
    (g, _), reg = read_gaussians(ws, gaussians), read_registration(ws, registration)
    views, frames, depth = read_views(ws, image, clips, plan), read_array(store, video, "frames"), read_array(store, calibrated,
                                                                                                    "depth")
    files = write_run_folder(out, key, g, frames, config.output.video_fps, views, reg, depth,
                             config.output.depth_previews)
    return StageRef(stage="export", key=key, image=image.image, group="",
                    facts={"out": str(Path(out)), "files": len(files), "gaussians": len(g)})
