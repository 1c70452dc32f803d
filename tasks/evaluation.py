"""Prefect tasks of the evaluation (lift_core.evaluation.protocol does the work):

- `prepare_views`: read a dataset scene, choose the input and ground-truth views, store them at the lift's working
  resolution (`evaluation/<scene digest>/views/<key>` in the Zarr store) and write the input view as the PNG the
  `lift` flow lifts;
- `score_scene`: bring the ground-truth cameras into the reconstruction, refine their poses, score them;
- `SCENE`: the cache policy of a whole scene's row (the task that runs the `evaluate_scene` flow lives in
  flows/evaluate.py), keyed by the scene's content and the full config, so an interrupted benchmark re-runs only the
  scenes it had not finished.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from prefect import get_run_logger, task

from lift_core import pipeline
from lift_core.config import LiftConfig
from lift_core.evaluation import protocol
from lift_core.evaluation.datasets import read_scene
from tasks.progress import ProgressBar
from tasks.stages import PERSIST, read_gaussians
from tasks.workspace import StageCache, StageRef, Workspace


def views_group(scene_digest: str, key: str) -> str:
    return f"evaluation/{scene_digest}/views/{key}"


def input_png(ws: Workspace, key: str) -> Path:
    return Path(ws.root) / "evaluation" / f"{key}.png"


def _views_ready(inputs: dict, key: str, stage: str) -> bool:
    ws: Workspace = inputs["ws"]
    return ws.store().is_complete(views_group(inputs["scene_digest"], key)) and input_png(ws, key).is_file()


def _always_ready(inputs: dict, key: str, stage: str) -> bool:
    return True       # the output is the JSON result record itself


PREPARE = StageCache(stage="eval-views", version="1", ready=_views_ready,
                     parts=lambda p: [p["kind"], p["scene_digest"], p["config"].input.width, p["config"].input.height,
                                      p["config"].evaluation.input_view, p["config"].evaluation.gt_views])
SCORE = StageCache(stage="eval-score", version="1", ready=_always_ready,
                   parts=lambda p: [p["views"].key, p["gaussians"].key, p["config"].evaluation,
                                    p["config"].training.background, p["config"].input, p["config"].generation.fov_x_deg])


@task(name="prepare-views", cache_policy=PREPARE, **PERSIST)
def prepare_views(ws: Workspace, kind: str, folder: str, scene_digest: str, config: LiftConfig) -> StageRef:
    """Store the chosen views (images [V, H, W, 3] uint8, c2w [V, 4, 4], K [V, 3, 3], depth [V, H, W] when the
    dataset has it; view 0 = input) and the scene's sparse points; write the input view as a PNG."""
    key = PREPARE.key(locals())
    scene = read_scene(kind, folder, min_width=config.input.width)
    first, gt = protocol.select_views(scene.c2w, scene.names, config.evaluation)
    views = protocol.prepare_views(scene, [first, *gt], config.input.width, config.input.height)
    store = ws.store()
    group = views_group(scene_digest, key)
    store.write_array(group, "images", np.stack([v.image for v in views]))
    store.write_array(group, "c2w", np.stack([v.c2w for v in views]))
    store.write_array(group, "K", np.stack([v.K for v in views]))
    if views[0].depth is not None:
        store.write_array(group, "depth", np.stack([v.depth for v in views]))
    if scene.points is not None:
        store.write_array(group, "points", scene.points)
    png = input_png(ws, key)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(views[0].image, cv2.COLOR_RGB2BGR))
    facts = {"names": [v.name for v in views], "scene_views": len(scene),
             "fov_x_deg": protocol.fov_x_deg(views[0].K, config.input.width), "input_png": str(png)}
    store.mark_complete(group, **facts)
    return StageRef(stage="eval-views", key=key, image=scene_digest, group=group, facts=facts)


def read_views(ws: Workspace, ref: StageRef) -> tuple[list[protocol.EvalView], np.ndarray | None]:
    store = ws.store()

    def read(name: str) -> np.ndarray | None:
        path = f"{ref.group}/{name}"
        return store.read_array(path)[0] if store.has_array(path) else None

    arrays = {name: read(name) for name in ("images", "c2w", "K")}
    depth, points = read("depth"), read("points")
    views = [protocol.EvalView(name, arrays["images"][i], arrays["c2w"][i], arrays["K"][i],
                               None if depth is None else depth[i]) for i, name in enumerate(ref.facts["names"])]
    return views, points


@task(name="score-scene", cache_policy=SCORE, **PERSIST)
def score_scene(ws: Workspace, views: StageRef, gaussians: StageRef, config: LiftConfig) -> dict:
    """Align, refine and score the ground-truth views against the lift's Gaussians (protocol steps 3-5)."""
    chosen, points, g, background = _scene_inputs(ws, views, gaussians, config)
    return protocol.evaluate_views(g, pipeline.input_K(config), chosen, points, config.evaluation, background,
                                   ProgressBar("refinement", get_run_logger(), "step"))


def _scene_inputs(ws: Workspace, views: StageRef, gaussians: StageRef, config: LiftConfig):
    """(the chosen views, the scene's points or None, the lift's Gaussians, the training background)."""
    import torch

    chosen, points = read_views(ws, views)
    g, _ = read_gaussians(ws, gaussians)
    return chosen, points, g, torch.tensor(config.training.background, dtype=torch.float32)


def write_comparison(ws: Workspace, views: StageRef, gaussians: StageRef, scores: dict, config: LiftConfig,
                     path: Path) -> None:
    """Write the scene's comparison picture (input, first ground-truth view, render at its refined pose) as a PNG."""
    chosen, _, g, background = _scene_inputs(ws, views, gaussians, config)
    picture = protocol.comparison(g, chosen, scores, background)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))


SCENE = StageCache(stage="scene", version="1", ready=_always_ready,
                   parts=lambda p: [p["kind"], p["scene_digest"], p["config"]])
