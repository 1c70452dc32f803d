"""The last two stage tasks of a lift: render the novel-view video into the store, and export the run folder's files
(Gaussians as PLY and .splat, the mp4, frames with COLMAP text cameras and nerfstudio transforms.json, the registered
point cloud, depth previews). The export is complete when its `manifest.json`, written last, names its key."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from prefect import get_run_logger, task

from lift_core.cameras import scale_intrinsics
from lift_core.config import LiftConfig
from lift_core.evaluation.colmap import write_colmap_text
from lift_core.export import depth_preview, render_path, video_path, write_mp4, write_point_cloud, write_transforms_json
from lift_core.splatting.gaussians import save_ply, save_splat
from lift_core.trajectory import plan_trajectory
from tasks.progress import ProgressBar
from tasks.stages import PERSIST, _read, all_views, pointmap_size, read_gaussians, read_registration
from tasks.workspace import StageCache, StageRef, Workspace


def frame_K(registration: dict, size: tuple[int, int], width: int, height: int) -> np.ndarray:
    """The registration's shared K, for the pointmap `size` (w, h), scaled to the frames' width x height."""
    return scale_intrinsics(registration["K"], size, (width, height))


RENDER = StageCache(stage="video", version="1",
                    parts=lambda p: [p["gaussians"].key, p["registration"].key, p["config"].output,
                                     p["config"].trajectory, p["config"].training.background])


@task(name="render-video", cache_policy=RENDER, **PERSIST)
def render_video(ws: Workspace, image: StageRef, gaussians: StageRef, registration: StageRef,
                 config: LiftConfig) -> StageRef:
    """Render the canonical Gaussians along a loop through the covered views; store `frames` [F, H, W, 3] uint8
    and `path` [F, 4, 4] (OpenCV c2w)."""
    key = RENDER.key(locals())
    g, _ = read_gaussians(ws, gaussians)
    reg = read_registration(ws, registration)
    W, H = config.input.width, config.input.height
    path = video_path(plan_trajectory(config.trajectory), reg["c2w"], config.output.video_frames,
                      config.output.video_sweep)
    frames = render_path(g, path, frame_K(reg, pointmap_size(registration), W, H), W, H,
                         config.training.background, ProgressBar("video", get_run_logger()))
    store, group = ws.store(), ws.group(image.image, "video", key)
    store.write_array(group, "frames", frames)
    store.write_array(group, "path", path)
    store.mark_complete(group, fps=config.output.video_fps)
    return StageRef(stage="video", key=key, image=image.image, group=group,
                    facts={"frames": len(frames), "fps": config.output.video_fps})


def export_ready(inputs: dict, key: str, stage: str) -> bool:
    """The export of `key` is in place: its manifest names the key and every file it lists exists."""
    out = Path(inputs["out"])
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return manifest.get("key") == key and all((out / f).is_file() for f in manifest.get("files", []))


EXPORT = StageCache(stage="export", version="1", ready=export_ready,
                    parts=lambda p: [p["gaussians"].key, p["registration"].key, p["calibrated"].key, p["video"].key,
                                     [c.key for c in p["clips"]], p["config"].output, str(Path(p["out"]).resolve())])


@task(name="export", cache_policy=EXPORT, **PERSIST)
def export(ws: Workspace, image: StageRef, clips: list[StageRef], registration: StageRef, calibrated: StageRef,
           gaussians: StageRef, video: StageRef, config: LiftConfig, out: str) -> StageRef:
    """Write the run folder's files (see the module docstring) and, last, `manifest.json`."""
    key = EXPORT.key(locals())
    root = Path(out)
    for sub in ("frames", "depth", "sparse/0"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "manifest.json").unlink(missing_ok=True)
    store = ws.store()
    g, _ = read_gaussians(ws, gaussians)
    save_ply(g, root / "gaussians.ply")
    save_splat(g, root / "gaussians.splat")
    write_mp4(root / "video.mp4", _read(store, video, "frames"), config.output.video_fps)
    views = all_views(ws, image, clips, config)
    names = [f"frames/{v:04d}.png" for v in range(len(views))]
    for name, view in zip(names, views):
        cv2.imwrite(str(root / name), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
    reg = read_registration(ws, registration)
    H, W = views.shape[1:3]
    K = frame_K(reg, pointmap_size(registration), W, H)
    write_colmap_text(root / "sparse" / "0", [Path(n).name for n in names], reg["c2w"], K, W, H)
    write_transforms_json(root / "transforms.json", names, reg["c2w"], K, W, H)
    write_point_cloud(root / "points.ply", reg["points"], reg["colours"])
    depth = _read(store, calibrated, "depth")
    previews = []
    if config.output.depth_previews > 0:
        for v in np.unique(np.linspace(0, len(depth) - 1, config.output.depth_previews).round().astype(int)):
            previews.append(f"depth/{v:04d}.png")
            cv2.imwrite(str(root / previews[-1]), cv2.cvtColor(depth_preview(depth[v]), cv2.COLOR_RGB2BGR))
    files = ["gaussians.ply", "gaussians.splat", "video.mp4", "transforms.json", "points.ply",
             "sparse/0/cameras.txt", "sparse/0/images.txt", "sparse/0/points3D.txt", *names, *previews]
    (root / "manifest.json").write_text(json.dumps({"key": key, "files": files}, indent=1))
    return StageRef(stage="export", key=key, image=image.image, group="",
                    facts={"out": str(root), "files": len(files), "gaussians": len(g)})
