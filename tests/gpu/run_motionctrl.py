"""Real-weights MotionCtrl-SVD run on a GPU (not part of the test suite; needs checkpoints and CUDA).

  LIFT3D_SVD_DIR=/ckpt/stable-video-diffusion-img2vid LIFT3D_MOTIONCTRL_CKPT=/ckpt/motionctrl_svd.ckpt \
  python tests/gpu/run_motionctrl.py IMAGE OUT_DIR [--allow-pickle]

Generates the `left` clip of the official plan (16 frames at 1024x576) and writes PNGs plus timing; check by eye that
the camera orbits left around a point 0.8 ahead.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from lift_core.config import MotionCtrlSettings, RenderSettings, TrajectorySettings
from lift_core.generation.base import clip_request
from lift_core.generation.motionctrl import MotionCtrlGenerator, load_pipeline
from lift_core.synthetic import default_intrinsics
from lift_core.trajectory import plan_trajectory


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("image")
    parser.add_argument("out")
    parser.add_argument("--allow-pickle", action="store_true")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this script is for a GPU machine")
    settings = MotionCtrlSettings(base_dir=os.environ["LIFT3D_SVD_DIR"], checkpoint=os.environ["LIFT3D_MOTIONCTRL_CKPT"],
                                  allow_pickle=args.allow_pickle, device="cuda")
    image = cv2.cvtColor(cv2.imread(args.image, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    image = cv2.resize(image, (settings.width, settings.height), interpolation=cv2.INTER_AREA)
    plan = plan_trajectory(TrajectorySettings.model_validate("official"))
    K = default_intrinsics(RenderSettings(width=settings.width, height=settings.height))
    start = time.perf_counter()
    pipe = load_pipeline(settings)
    loaded = time.perf_counter()
    frames = MotionCtrlGenerator(pipe, settings).generate(clip_request(plan, plan.clip("left"), image, K, seed=0))
    done = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(out / f"{k:03d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    print(json.dumps({"frames": len(frames), "load_seconds": round(loaded - start, 1),
                      "clip_seconds": round(done - loaded, 1), "max_memory_gib":
                      round(torch.cuda.max_memory_allocated() / 2**30, 2), "mean_abs_change":
                      float(np.abs(frames[-1].astype(int) - frames[0]).mean())}))


if __name__ == "__main__":
    main()
