"""`frames` generator: the user's own clips (from any video model), one per clip of the plan, validated; and
`write_clips`, which runs any generator over a plan into that same layout (what `lift3d generate` writes).

Layout under `frames_dir`: a clip with id "left/up" is the folder `left/up/` (image files, in natural name order) or the
video `left/up.mp4` (or .mov, .avi, .mkv, .webm). A clip has either T frames (frame 0 = its anchor, replaced by the
anchor the runner passes, so clips chain exactly) or T - 1 frames (the anchor left out). Every frame must have the
anchor's size.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from lift_core.generation.base import ClipRequest, FrameGenerator, run_plan
from lift_core.images import write_png
from lift_core.trajectory import Plan

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm")


class FramesError(ValueError):
    """The user's clips do not fit the plan: missing clip, wrong count, wrong size, unreadable file."""


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _read_folder(folder: Path) -> list[np.ndarray]:
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: _natural_key(p.name))
    frames = []
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if image is None:
            raise FramesError(f"{f}: not a readable image")
        frames.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    return frames


def _read_video(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    if not frames:
        raise FramesError(f"{path}: no frames could be decoded")
    return frames


class FramesGenerator:
    name = "frames"
    weight_free = True   # no model runs here; the frames' provenance is the user's

    def __init__(self, frames_dir: str | Path | None):
        if not frames_dir:
            raise FramesError("generation.frames_dir is not set; point it at the folder holding your clips")
        self.root = Path(frames_dir).expanduser()
        if not self.root.is_dir():
            raise FramesError(f"generation.frames_dir {self.root} is not a folder")

    def _clip_frames(self, clip_id: str) -> tuple[list[np.ndarray], Path]:
        folder = self.root / clip_id
        if folder.is_dir():
            frames = _read_folder(folder)
            if frames:
                return frames, folder
        for suffix in VIDEO_SUFFIXES:
            video = self.root / f"{clip_id}{suffix}"
            if video.is_file():
                return _read_video(video), video
        raise FramesError(f"clip {clip_id!r}: neither a folder of images {folder} nor a video {folder}.mp4 (or "
                          f"{', '.join(VIDEO_SUFFIXES[1:])}) exists")

    def generate(self, request: ClipRequest) -> np.ndarray:
        T = len(request.c2w)
        frames, source = self._clip_frames(request.clip_id)
        if len(frames) == T - 1:
            frames = [request.anchor] + frames
        if len(frames) != T:
            raise FramesError(f"{source}: {len(frames)} frames, but clip {request.clip_id!r} needs {T} (with its anchor) "
                              f"or {T - 1} (without)")
        for k, frame in enumerate(frames):
            if frame.shape != request.anchor.shape:
                raise FramesError(f"{source}: frame {k} is {frame.shape[1]}x{frame.shape[0]}, the anchor is "
                                  f"{request.anchor.shape[1]}x{request.anchor.shape[0]}; resize the clip to match")
        frames[0] = request.anchor
        return np.stack(frames).astype(np.uint8)


def write_clips(out: str | Path, generator: FrameGenerator, plan: Plan, image: np.ndarray, K: np.ndarray, seed: int,
                on_clip=None) -> dict:
    """Generate every clip of `plan` from `image` [H, W, 3] uint8 (K [3, 3] its intrinsics) into `out`:
    `clips/<clip id>/NNN.png` (readable back by this backend with `frames_dir: out/clips`) and `cameras.json` (K,
    every view's c2w, stamp, clip and predecessor, the clips' tree); `on_clip(done, total, clip_id)` after each clip.
    Return the summary {"out", "backend", "weight_free", "clips", "views"}."""
    out = Path(out)
    done = []

    def save(clip, frames):
        folder = out / "clips" / clip.id
        folder.mkdir(parents=True, exist_ok=True)
        for k, frame in enumerate(frames):
            write_png(folder / f"{k:03d}.png", frame)
        done.append(clip.id)
        if on_clip is not None:
            on_clip(len(done), len(plan.clips), clip.id)

    run_plan(generator, plan, image, K, seed, on_clip=save)
    cameras = {
        "convention": "OpenCV c2w relative to the input view (view 0); K in pixels, pixel centres at +0.5",
        "backend": generator.name,
        "weight_free": generator.weight_free,
        "K": np.asarray(K).tolist(),
        "views": [{"view": v, "clip": plan.clip_of_view[v], "predecessor": int(plan.predecessor[v]),
                   "stamp": plan.stamps[v].tolist(), "c2w": plan.c2w[v].tolist()} for v in range(plan.num_views)],
        "clips": [{"id": c.id, "level": c.level, "direction": c.direction, "parent": c.parent, "views": list(c.views)}
                  for c in plan.clips],
    }
    (out / "cameras.json").write_text(json.dumps(cameras, indent=1))
    return {"out": str(out), "backend": generator.name, "weight_free": generator.weight_free, "clips": len(done),
            "views": plan.num_views}
