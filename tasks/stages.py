"""One Prefect task per stage unit of a lift: ingest the image, generate one clip, estimate depth, match the pair
graph, align, calibrate, train. Each reads all its inputs from the Zarr store by reference in one step (the readers
below), calls one plain function of lift_core with arrays and settings, writes its output group (marked complete last)
and returns a `StageRef`. The flow plans the trajectory once and hands the plan to the tasks that need it.

Cache keys (`StageCache`, tasks/workspace.py): each stage declares the settings it reads; bump its version when its
algorithm changes what it writes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from prefect import get_run_logger, task

from lift_core import pipeline
from lift_core.alignment import Registration, register, register_chunks
from lift_core.config import LiftConfig
from lift_core.images import ImageError, fit_to_size, read_input_image
from lift_core.matching.base import PairPointmaps, ViewChunk
from lift_core.splatting.gaussians import PARAMS, Gaussians
from lift_core.store import Store
from lift_core.trajectory import Plan
from tasks.accelerator import cpu_threads, holding, rasterizer_ready
from tasks.progress import ProgressBar, check_stop
from tasks.workspace import StageCache, StageRef, Workspace

# Every stage task persists its reference as JSON in the workspace's result storage (bound by `in_workspace`).
PERSIST = {"persist_result": True, "result_serializer": "json"}


def in_workspace(stage_task, ws: Workspace):
    """Return `stage_task` with its results stored in `ws` (where its cache policy looks for them)."""
    return stage_task.with_options(result_storage=ws.results)


INPUT_SIZE = ("input.width", "input.height")
INPUT_K = (*INPUT_SIZE, "generation.fov_x_deg")          # pipeline.input_K


def depth_model_reads(c: dict) -> list[str]:
    """The settings a monocular depth model is built from (`make_depth_estimator`), of a config's dump `c`."""
    learned = c["depth"]["backend"] in ("onnx", "transformers")
    return ["depth.backend", *(["depth.checkpoint", "depth.input_size", "depth.metric_max_depth"] if learned else [])]


def generation_reads(c: dict) -> list[str]:
    """The settings the configured generator reads (`pipeline.generate_clip`)."""
    own = {"warp": ["generation.depth_unit", "generation.warp_median_depth", "generation.anchor_depth",
                    *depth_model_reads(c)],
           "viewcrafter": ["generation.viewcrafter", "generation.depth_unit", "generation.warp_median_depth",
                           "generation.anchor_depth", *depth_model_reads(c)],
           "motionctrl": ["generation.motionctrl"], "frames": ["generation.frames_dir"],
           "oracle": ["scene", "render", "distortion"]}[c["generation"]["backend"]]
    return ["generation.backend", "generation.seed", *INPUT_K, *own]


def matching_reads(c: dict) -> list[str]:
    """The settings the configured matcher reads (`pipeline.match_views`)."""
    backend = c["matching"]["backend"]
    learned = ["matching.checkpoint", "matching.allow_pickle"] if backend in ("mast3r", "dust3r", "vggt") else []
    chunks = ["matching.vggt_chunk", "matching.vggt_overlap"] if backend == "vggt" else []
    return ["matching.backend", "matching.pairs", "matching.pointmap_size", "matching.image_size", "matching.min_conf",
            "matching.symmetrize", "matching.focal_from_input", "matching.focal_prior_px", *INPUT_K, *learned, *chunks]


def _jsonable(value):
    """`value` with numpy scalars turned into floats, as group attributes need."""
    return json.loads(json.dumps(value, default=float))


def read_array(store: Store, ref: StageRef, name: str) -> np.ndarray:
    """The array `name` of a stage's group."""
    return store.read_array(f"{ref.group}/{name}")[0]


def read_views(ws: Workspace, image: StageRef, clips: list[StageRef], plan: Plan) -> np.ndarray:
    """All views [V, H, W, 3] uint8 in plan order: the input image and each clip's frames."""
    store = ws.store()
    frames = {c.facts["clip"]: read_array(store, c, "frames") for c in clips}
    return pipeline.assemble_views(plan, read_array(store, image, "image"), frames)


# --- ingest -------------------------------------------------------------------------------------------------------

INGEST = StageCache(stage="input", version="1", reads=("input",), unkeyed=("path",))     # its content: `digest`


@task(name="ingest-image", cache_policy=INGEST, **PERSIST)
def ingest_image(ws: Workspace, path: str, digest: str, config: LiftConfig) -> StageRef:
    """Check the photo, crop and resize it to the working resolution; store it as `image` [H, W, 3] uint8."""
    key = INGEST.key(locals())
    settings = config.input
    image, found = read_input_image(path, settings.min_side, settings.max_side)
    if found != digest:
        raise ImageError(f"{path}: the file changed while it was being lifted; start again")
    store = ws.store()
    group = ws.group(digest, "input", key)
    store.write_array(group, "image", fit_to_size(image, settings.width, settings.height),
                      attrs={"convention": "uint8 RGB [H, W, 3]"})
    store.set_attrs(Store.image_group(digest), source=Path(path).name, original_size=[image.shape[1], image.shape[0]])
    store.mark_complete(group, source=Path(path).name)
    return StageRef(stage="input", key=key, image=digest, group=group,
                    facts={"source": Path(path).name, "original_size": [image.shape[1], image.shape[0]]})


# --- stage 1: one clip --------------------------------------------------------------------------------------------

# `devices`: the GPUs a stage holds while it computes (`pipeline.stage_devices`): where it runs, not what it computes.
GENERATE = StageCache(stage="clip", version="1", reads=generation_reads, unkeyed=("devices",))


@task(name="generate-clip", cache_policy=GENERATE, **PERSIST)
def generate_clip(ws: Workspace, image: StageRef, anchor: StageRef, clip_id: str, plan: Plan, config: LiftConfig,
                  devices: list[str]) -> StageRef:
    """Generate clip `clip_id` of `plan` from its anchor (the input image, or the parent clip's last frame); store
    `frames` [T, H, W, 3] uint8 chunked per frame, frame 0 = the anchor."""
    key = GENERATE.key(locals())
    store = ws.store()
    clip = plan.clip(clip_id)
    reference = read_array(store, image, "image")
    anchor_frame = reference if anchor.stage == "input" else read_array(store, anchor, "frames")[-1]
    check_stop()
    with cpu_threads(), holding(devices):     # it runs in the lift's thread runner
        frames, facts = pipeline.generate_clip(plan, clip, anchor_frame, config,
                                               ProgressBar(f"clip {clip.id}", get_run_logger(), "step"), reference)
    group = ws.group(image.image, "clip", key)
    store.write_array(group, "frames", frames, attrs={"convention": "uint8 RGB [T, H, W, 3]", "views": list(clip.views)})
    store.mark_complete(group, clip=clip.id, **facts)
    return StageRef(stage="clip", key=key, image=image.image, group=group, facts={"clip": clip.id, **facts})


# --- stage 3a: monocular depth --------------------------------------------------------------------------------------

DEPTH = StageCache(stage="mono-depth", version="1", reads=depth_model_reads, unkeyed=("devices",))


@task(name="estimate-depth", cache_policy=DEPTH, **PERSIST)
def estimate_depth(ws: Workspace, image: StageRef, clips: list[StageRef], plan: Plan, config: LiftConfig,
                   devices: list[str]) -> StageRef:
    """Monocular depth of every view; store `mono` [V, H, W] float32 with its kind (depth or disparity)."""
    key = DEPTH.key(locals())
    views = read_views(ws, image, clips, plan)
    with holding(devices):
        maps, facts = pipeline.estimate_depths(views, config.depth, ProgressBar("depth", get_run_logger(), "view"))
    group = ws.group(image.image, "mono-depth", key)
    ws.store().write_array(group, "mono", maps, chunks=(1,) + maps.shape[1:], attrs={"kind": facts["kind"]})
    ws.store().mark_complete(group, **facts)
    return StageRef(stage="mono-depth", key=key, image=image.image, group=group, facts=facts)


# --- stage 2: matching ----------------------------------------------------------------------------------------------

MATCH = StageCache(stage="pointmaps", version="1", reads=matching_reads, unkeyed=("devices",))


PAIR_ARRAYS = ("pts_i", "pts_j_in_i", "conf_i", "conf_j")
CHUNK_ARRAYS = ("frames", "c2w", "pts", "conf")


@task(name="match-views", cache_policy=MATCH, **PERSIST)
def match_views(ws: Workspace, image: StageRef, clips: list[StageRef], plan: Plan, config: LiftConfig,
                devices: list[str]) -> StageRef:
    """Pointmaps of the pair graph (chain: each view with its predecessor); store pairs [P, 2] and the pointmaps
    pts_i, pts_j_in_i [P, h, w, 3], conf_i, conf_j [P, h, w] float32 (each in the pair's first camera). A multi-view
    matcher (vggt) stores its chunks instead, their views one after another: chunk [M] (which chunk), frames [M]
    (which view), c2w [M, 4, 4] float64 (camera to chunk), pts [M, h, w, 3] (own camera frame), conf [M, h, w]."""
    key = MATCH.key(locals())
    views = read_views(ws, image, clips, plan)
    with holding(devices):
        result, facts = pipeline.match_views(views, plan, config.matching, pipeline.input_K(config),
                                             ProgressBar("matching", get_run_logger(),
                                                         "chunk" if config.matching.backend == "vggt" else "pair"))
    store, group = ws.store(), ws.group(image.image, "pointmaps", key)
    if facts.get("chunks"):
        arrays = {"chunk": np.concatenate([np.full(len(c.frames), k) for k, c in enumerate(result)]),
                  **{n: np.concatenate([np.asarray(getattr(c, n)) for c in result]) for n in CHUNK_ARRAYS}}
        convention = "chunks: c2w camera to the chunk's frame, pts in each view's camera frame"
    else:
        arrays = {"pairs": np.array([[p.i, p.j] for p in result], np.int64),
                  **{n: np.stack([getattr(p, n) for p in result]).astype(np.float32) for n in PAIR_ARRAYS}}
        convention = "OpenCV camera frame of each pair's first view; arbitrary scale per pair"
    for name, array in arrays.items():     # per-view maps chunked one view (or pair) a chunk, index arrays whole
        store.write_array(group, name, array, chunks=(1,) + array.shape[1:] if array.ndim > 2 else None)
    store.mark_complete(group, convention=convention, **facts)
    return StageRef(stage="pointmaps", key=key, image=image.image, group=group, facts=facts)


def read_matches(ws: Workspace, ref: StageRef) -> list[PairPointmaps] | list[ViewChunk]:
    store = ws.store()
    if ref.facts.get("chunks"):
        chunk = read_array(store, ref, "chunk")
        arrays = {n: read_array(store, ref, n) for n in CHUNK_ARRAYS}
        return [ViewChunk(*(arrays[n][chunk == k] for n in CHUNK_ARRAYS)) for k in range(int(chunk.max()) + 1)]
    pairs = read_array(store, ref, "pairs")
    arrays = {n: read_array(store, ref, n) for n in PAIR_ARRAYS}
    return [PairPointmaps(int(i), int(j), *(arrays[n][k] for n in PAIR_ARRAYS)) for k, (i, j) in enumerate(pairs)]


# --- stage 2b: global alignment -------------------------------------------------------------------------------------

ALIGN = StageCache(stage="registration", version="1", reads=("alignment",))
REGISTRATION_ARRAYS = ("c2w", "K", "depth", "conf", "points", "colours")


@task(name="align", cache_policy=ALIGN, **PERSIST)
def align(ws: Workspace, image: StageRef, matches: StageRef, clips: list[StageRef], plan: Plan,
          config: LiftConfig) -> StageRef:
    """Shared focal, chained poses and global alignment (for chunks: the chunks placed on their shared views); store
    c2w [V, 4, 4] float64 (OpenCV, view 0 = identity), K [3, 3] for the pointmap size, coarse depth and conf
    [V, h, w] float32, points [M, 3] float32, colours [M, 3]."""
    key = ALIGN.key(locals())
    views, matched = read_views(ws, image, clips, plan), read_matches(ws, matches)
    if matches.facts.get("chunks"):
        registration = register_chunks(views, matched, config.alignment)
    else:
        registration = register(views, matched, config.alignment,
                                ProgressBar("alignment", get_run_logger(), "iteration"))
    store, group = ws.store(), ws.group(image.image, "registration", key)
    for name in REGISTRATION_ARRAYS:
        store.write_array(group, name, getattr(registration, name))
    h, w = registration.depth.shape[1:]
    store.mark_complete(group, pointmap_size=[w, h], log=_jsonable(registration.log), convention="OpenCV c2w, float64; K for pointmap_size")
    facts = {"pointmap_size": [w, h], "points": int(len(registration.points)), "focal_px": float(registration.K[0, 0])}
    if "chunks" in registration.log:           # a multi-view matcher's chunks: how each was placed
        facts["chunks"] = _jsonable(registration.log["chunks"])
    return StageRef(stage="registration", key=key, image=image.image, group=group, facts=facts)


def read_registration(ws: Workspace, ref: StageRef) -> Registration:
    store = ws.store()
    arrays = {name: read_array(store, ref, name) for name in REGISTRATION_ARRAYS}
    return Registration(**arrays, log=store.group_attrs(ref.group).get("log", {}))


# --- stage 3b: depth calibration ----------------------------------------------------------------------------------

CALIBRATE = StageCache(stage="depth", version="1", reads=("depth.calibration", "depth.min_conf"))


@task(name="calibrate-depth", cache_policy=CALIBRATE, **PERSIST)
def calibrate_depth(ws: Workspace, image: StageRef, mono: StageRef, registration: StageRef,
                    config: LiftConfig) -> StageRef:
    """Calibrate every view's monocular map to its coarse depth; store `depth` [V, H, W] float32 z-depth
    (0 = invalid) in the registration's units."""
    key = CALIBRATE.key(locals())
    store = ws.store()
    (maps, attrs), reg = store.read_array(f"{mono.group}/mono"), read_registration(ws, registration)
    depth, fits = pipeline.calibrate_views(maps, attrs["kind"], reg.depth, reg.conf, config.depth)
    group = ws.group(image.image, "depth", key)
    store.write_array(group, "depth", depth, chunks=(1,) + depth.shape[1:], attrs={"kind": "depth", "units": "scene"})
    fitted = [f for f in fits if "scale" in f]
    facts = {"space": fitted[0]["space"] if fitted else None, "views": len(fits),
             "median_scale": float(np.median([f["scale"] for f in fitted])) if fitted else None,
             "coarse_fallbacks": len(fits) - len(fitted)}
    store.mark_complete(group, fits=_jsonable(fits), **facts)
    return StageRef(stage="depth", key=key, image=image.image, group=group, facts=facts)


# --- stage 4: training ------------------------------------------------------------------------------------------------

TRAIN = StageCache(stage="gaussians", version="2", reads=("training",), unkeyed=("devices",))


@task(name="train", cache_policy=TRAIN, **PERSIST)
def train(ws: Workspace, image: StageRef, clips: list[StageRef], registration: StageRef, calibrated: StageRef,
          plan: Plan, config: LiftConfig, devices: list[str]) -> StageRef:
    """Distortion-aware training from the registered points; store the canonical Gaussians (means [N, 3], quats
    [N, 4] wxyz, log_scales [N, 3], opacity_logits [N], sh [N, 16, 3]) and the training log. A killed run resumes
    from `<workspace>/checkpoints/<key>.pt`."""
    key = TRAIN.key(locals())
    logger = get_run_logger()
    views, reg = read_views(ws, image, clips, plan), read_registration(ws, registration)
    depth = read_array(ws.store(), calibrated, "depth")
    lpips, warning = pipeline.training_lpips(config.training)
    if warning:
        logger.warning(warning)
    checkpoint = ws.checkpoints / f"{key}.pt"
    rasterizer_ready(config.training)
    with holding(devices):
        gaussians, log = pipeline.train_gaussians(views, reg, depth, plan, config.training, checkpoint,
                                                  ProgressBar("training", logger), lpips)
    if log.get("damaged_checkpoint"):
        logger.warning("training started afresh: its checkpoint was damaged (%s)", log["damaged_checkpoint"])
    store, group = ws.store(), ws.group(image.image, "gaussians", key)
    for name in PARAMS:
        store.write_array(group, name, getattr(gaussians, name).numpy())
    facts = {"gaussians": len(gaussians), "iterations": int(log["loss"][-1]["step"]) if log["loss"] else 0,
             "resumed_from": log["resumed_from"], "lpips_loss": lpips is not None,
             "train_views": log["train_views"], "held_out_views": log["held_out_views"],
             "device": log["device"], "rasterizer": log["rasterizer"]}
    store.mark_complete(group, sh_degree=gaussians.sh_degree, log=_jsonable(log), **facts)
    checkpoint.unlink(missing_ok=True)
    return StageRef(stage="gaussians", key=key, image=image.image, group=group, facts=facts)


def read_gaussians(ws: Workspace, ref: StageRef) -> tuple[Gaussians, dict]:
    """Return (canonical Gaussians, the group's attributes: sh_degree, training log, facts)."""
    import torch

    store = ws.store()
    tensors = [torch.from_numpy(read_array(store, ref, name)) for name in PARAMS]
    attrs = store.group_attrs(ref.group)
    return Gaussians(*tensors, sh_degree=int(attrs["sh_degree"])), attrs
