"""The paper's networks and training on a GPU, one JSON line a step, the steps in the order given
(tests/gpu/device_checks.sh runs each step in a call of its own, under its own time limit):

  python tests/gpu/real_networks.py STEP [STEP ...] [--device cuda] [--tiny]

STEP is one of:
- `motionctrl`: one clip of the official plan (the right orbit, 16 frames) at 1024 x 576 with the `paper` preset's
  MotionCtrl settings (50 steps; float32 weights, the UNet under float16 autocast, as MotionCtrl's script),
  conditioned on the bundled photo;
- `mast3r`: the official plan's 240 chain pairs, symmetrized as the preset does (480 inferences), at 448 px;
- `dust3r`: the same pairs through the `dust3r` matching backend at DUSt3R's 512 px (the network ViewCrafter builds
  its conditioning point cloud with);
- `viewcrafter`: one clip of the `paper-viewcrafter` plan (the right orbit) at the release's 25 frames and 576 x
  1024, with that preset's ViewCrafter settings (DDIM 50 steps, guidance 7.5, float16 autocast), conditioned on
  renders of the bundled photo's DUSt3R point cloud (300 alignment iterations at 288 x 512; random DUSt3R weights
  have their points bent onto a camera's rays, `tests.upstream.points_onto_rays`);
- `depth`: Depth Anything V2 (vitl) on the plan's 241 views at the preset's input size;
- `training`: the `paper` preset's training settings (gsplat) on a synthetic scene's views, for a time budget.

Weights come from the environment: LIFT3D_SVD_DIR and LIFT3D_MOTIONCTRL_CKPT (MotionCtrl-SVD), LIFT3D_MAST3R_CKPT,
LIFT3D_DUST3R_CKPT, LIFT3D_VIEWCRAFTER_CKPT with LIFT3D_VIEWCRAFTER_CODE (a ViewCrafter clone, its requirements
installed), LIFT3D_DA2_CKPT. A network whose weights are absent runs with random weights of the same architecture,
built through the same code (its seconds and memory are the real network's; its outputs mean nothing), and its line
names the missing variables. Each network's line also says how far its output in the step (on the device, in the
precision the preset runs it in) is from the same network in float32 on the CPU on the same inputs
(`cpu_fp32_max_abs_error`, `cpu_fp32_rel_error`: the first call replayed; for the two video UNets with their latents
cut to 16 x 16, `cpu_fp32_latents`, as a float32 CPU pass at the clip's size would take minutes). ViewCrafter with random weights is built from the pinned copy of its code
($LIFT3D_SHARED_UPSTREAM/viewcrafter) with stand-ins for its two OpenCLIP encoders, which run once a clip: its
seconds are the UNet's and VAE's, its memory lacks the encoders' (ViT-H-14, about 4 GB in float32). `--tiny` shrinks
every network and input so that the script runs on a CPU in seconds (tests/test_gpu_script.py keeps it working).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from lift_core.config import MatchingSettings, TrajectorySettings, load_config, with_overrides  # noqa: E402
from lift_core.trajectory import plan_trajectory  # noqa: E402
from tests.published import (  # noqa: E402
    DA2_VITL,
    DUST3R_LARGE,
    DUST3R_TINY,
    MAST3R_LARGE,
    MAST3R_TINY,
    SVD_IMAGE_ENCODER,
    SVD_SCHEDULER,
    SVD_UNET,
    SVD_VAE,
)


def missing(*names: str) -> list[str]:
    return [n for n in names if not os.environ.get(n) or not Path(os.environ[n]).exists()]


class FirstCall:
    """The inputs and output of a network's first call in a step (a forward hook), moved to the CPU, so that a float32
    CPU copy of the network can be run on the same inputs afterwards (`cpu_float32_error`). `state` (get, put) reads
    what else the call depended on (MotionCtrl's camera poses, held beside the UNet for the call) and puts it back,
    on a given device, for a replay."""

    def __init__(self, module: torch.nn.Module, state=None):
        self.module, self.inputs, self.output, self.state, self.saved = module, None, None, state, None
        self.handle = module.register_forward_hook(self._record, with_kwargs=True)

    def _record(self, module, args, kwargs, output):
        self.inputs, self.output = _on_cpu((args, kwargs)), _on_cpu(output)
        self.saved = None if self.state is None else _on_cpu(self.state[0]())
        self.handle.remove()

    def restore(self, device, dtype=None) -> None:
        if self.state is not None:
            self.state[1](_on(self.saved, device, dtype))


def _map_tensors(value, fn):
    """`value` (tensors in dicts, lists and tuples, as networks take and return them) with `fn` applied to each
    tensor; everything else as it is."""
    if isinstance(value, torch.Tensor):
        return fn(value)
    if isinstance(value, dict):
        return {k: _map_tensors(v, fn) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_map_tensors(v, fn) for v in value)
    return value


def _on_cpu(value):
    """Tensors detached on the CPU, floating ones in float32."""
    return _map_tensors(value, lambda t: t.detach().cpu().float() if t.is_floating_point() else t.detach().cpu())


def _tensors(value) -> list[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value] if value.is_floating_point() else []
    if isinstance(value, dict):
        return [t for k in sorted(value) for t in _tensors(value[k])]
    if isinstance(value, (list, tuple)):
        return [t for v in value for t in _tensors(v)]
    return []


def cpu_float32_error(call: FirstCall) -> dict:
    """How far the step's first call of its network (on its device, in the precision the preset runs it in) is from
    the same network in float32 on the CPU on the same inputs: the largest absolute difference over every output
    tensor, and that over the largest absolute CPU value. The network is moved to the CPU for it (the step is done)."""
    if call.output is None:
        return {"cpu_fp32": "not called"}
    reference = call.module.float().cpu().eval()
    args, kwargs = call.inputs
    call.restore("cpu", torch.float32)
    with torch.no_grad():
        expected = _on_cpu(reference(*args, **kwargs))
    got, want = _tensors(call.output), _tensors(expected)
    if len(got) != len(want) or not want:
        return {"cpu_fp32": f"outputs differ in number ({len(got)} against {len(want)})"}
    error = max(float((a - b).abs().max()) for a, b in zip(got, want))
    scale = max(float(b.abs().max()) for b in want)
    return {"cpu_fp32_max_abs_error": round(error, 6), "cpu_fp32_rel_error": round(error / max(scale, 1e-12), 6)}


def _cropped(value, side: int):
    """`value` with every floating tensor of 4 or more dimensions (latents) cut to its first `side` x `side` in its
    last two."""
    return _map_tensors(value, lambda t: t[..., :side, :side].contiguous()
                        if t.is_floating_point() and t.dim() >= 4 else t)


def _on(value, device, dtype=None):
    """Tensors on `device`, floating ones in `dtype` when it is given."""
    return _map_tensors(value, lambda t: t.to(device, dtype) if dtype is not None and t.is_floating_point()
                        else t.to(device))


def replayed_error(call: FirstCall, autocast: torch.dtype | None, side: int = 16) -> dict:
    """`cpu_float32_error` for a video UNet, whose float32 CPU pass at the clip's size would take minutes: its first
    call's inputs, latents cut to `side` x `side`, run once on its device (weights as loaded, under `autocast` as the
    preset runs it) and once in float32 on the CPU."""
    if call.output is None:
        return {"cpu_fp32": "not called"}
    module = call.module
    device = next(module.parameters()).device
    dtype = next(module.parameters()).dtype
    args, kwargs = _cropped(call.inputs, side)
    call.restore(device, dtype)
    with torch.no_grad(), (torch.autocast(device.type, dtype=autocast) if autocast is not None and
                           device.type == "cuda" else nullcontext()):
        got = _on_cpu(module(*_on(args, device, dtype), **_on(kwargs, device, dtype)))
    call.output = got
    call.inputs = (args, kwargs)
    return {**cpu_float32_error(call), "cpu_fp32_latents": [side, side]}


def memory_gib(device: str) -> float | None:
    return round(torch.cuda.max_memory_allocated() / 2**30, 2) if device.startswith("cuda") else None


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def photo(width: int, height: int) -> np.ndarray:
    """The bundled photo, stretched to width x height (lift_core.images needs the Zarr store, absent on a GPU image)."""
    import cv2

    image = cv2.cvtColor(cv2.imread(str(REPO / "docs" / "examples" / "coffee.png")), cv2.COLOR_BGR2RGB)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def random_frames(count: int, width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth random frames: content does not change a network's time."""
    import cv2

    rng = np.random.default_rng(seed)
    small = (rng.random((count, 9, 16, 3)) * 255).astype(np.uint8)
    return np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_CUBIC) for f in small])


# --- steps ---------------------------------------------------------------------------------------------------------

def random_svd_pipeline(tiny: bool, dtype: torch.dtype, device: str):
    """stable-video-diffusion-img2vid's architecture (tests/published.py) with random weights, or the tests' tiny
    one (tests/motionctrl_tiny.py)."""
    from diffusers import (
        AutoencoderKLTemporalDecoder,
        EulerDiscreteScheduler,
        StableVideoDiffusionPipeline,
        UNetSpatioTemporalConditionModel,
    )
    from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModelWithProjection

    from tests.motionctrl_tiny import tiny_pipeline

    if tiny:
        return tiny_pipeline().to(device=device, dtype=dtype)
    torch.manual_seed(0)
    with torch.device(device):
        unet, vae = UNetSpatioTemporalConditionModel(**SVD_UNET), AutoencoderKLTemporalDecoder(**SVD_VAE)
        encoder = CLIPVisionModelWithProjection(CLIPVisionConfig(**SVD_IMAGE_ENCODER))
    pipe = StableVideoDiffusionPipeline(vae=vae, image_encoder=encoder, unet=unet,
                                        scheduler=EulerDiscreteScheduler(**SVD_SCHEDULER),
                                        feature_extractor=CLIPImageProcessor(crop_size=224, size=224))
    return pipe.to(device=device, dtype=dtype)


def step_motionctrl(args) -> dict:
    from lift_core.generation.base import clip_request
    from lift_core.generation.motionctrl import MotionCtrlGenerator, add_camera_control, load_pipeline, precision_of

    settings = load_config("paper").generation.motionctrl.model_copy(update={"device": args.device})
    absent = missing("LIFT3D_SVD_DIR", "LIFT3D_MOTIONCTRL_CKPT")
    if args.tiny:
        settings = settings.model_copy(update={"steps": 2})
    width, height = (128, 64) if args.tiny else (1024, 576)
    trajectory = TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 4 if args.tiny else 16})
    plan = plan_trajectory(trajectory)
    start = time.perf_counter()
    if absent:
        pipe = random_svd_pipeline(args.tiny, precision_of(settings).weights, args.device)
        add_camera_control(pipe.unet)
    else:
        pipe = load_pipeline(settings.model_copy(update={"base_dir": os.environ["LIFT3D_SVD_DIR"],
                                                         "checkpoint": os.environ["LIFT3D_MOTIONCTRL_CKPT"]}))
    synchronize(args.device)
    loaded = time.perf_counter()
    camera = pipe.unet._motionctrl_camera             # the clip's RT rows, set only while the generator calls

    def put(rt):
        camera.rt = rt

    first = FirstCall(pipe.unet, state=(lambda: camera.rt, put))
    frames = MotionCtrlGenerator(pipe, settings).generate(
        clip_request(plan, plan.clip("right"), photo(width, height), np.eye(3), seed=42))
    synchronize(args.device)
    seconds, memory = round(time.perf_counter() - loaded, 1), memory_gib(args.device)
    return {"weights": "random" if absent else "real", "missing": absent, "frames": list(frames.shape),
            "dtype": str(pipe.unet.dtype), "autocast": str(precision_of(settings).autocast), "steps": settings.steps,
            "load_seconds": round(loaded - start, 1), "clip_seconds": seconds, "max_memory_gib": memory,
            "mean_abs_change": round(float(np.abs(frames[-1].astype(int) - frames[0]).mean()), 2),
            **replayed_error(first, precision_of(settings).autocast)}


# The pairwise networks: their matching settings (the `paper` preset's, DUSt3R's at its 512 model's size), weights
# variable and constructors (released, tiny).
PAIRWISE = {"mast3r": ([], "LIFT3D_MAST3R_CKPT", MAST3R_LARGE, MAST3R_TINY),
            "dust3r": (["matching.backend=dust3r", "matching.image_size=512"], "LIFT3D_DUST3R_CKPT", DUST3R_LARGE,
                       DUST3R_TINY)}


def step_pairwise(args) -> dict:
    """MASt3R or DUSt3R (`args.step`) on the official plan's pairs, through the `matching` backend of that name."""
    import importlib

    from lift_core.matching import pair_graph, run_matcher
    from lift_core.matching.mast3r import NETWORKS, PairwiseNetworkMatcher, model_arguments

    overrides, variable, large, small = PAIRWISE[args.step]
    absent = missing(variable)
    preset = with_overrides(load_config("paper"), overrides).matching
    assert preset.backend == args.step, (overrides, preset.backend)
    trajectory = TrajectorySettings.model_validate("tiny" if args.tiny else "official")
    plan = plan_trajectory(trajectory)
    size = 64 if args.tiny else preset.image_size
    with tempfile.TemporaryDirectory() as tmp:
        if absent:
            import dust3r  # noqa: F401  (first: it puts croco's modules on sys.path)

            network = NETWORKS[args.step]
            torch.manual_seed(0)
            constructor = small if args.tiny else large
            model = getattr(importlib.import_module(network.module), network.class_name)(
                **model_arguments(constructor, network.class_name))
            checkpoint = Path(tmp) / f"{args.step}_random.pth"
            torch.save({"args": argparse.Namespace(model=constructor), "model": model.state_dict()}, checkpoint)
            del model
        else:
            checkpoint = Path(os.environ[variable])
        settings = preset.model_copy(update={"checkpoint": str(checkpoint), "device": args.device, "image_size": size,
                                             "allow_pickle": False})
        start = time.perf_counter()
        matcher = PairwiseNetworkMatcher(MatchingSettings.model_validate(settings.model_dump()))
        synchronize(args.device)
        loaded = time.perf_counter()
    H, W = (48, 64) if args.tiny else (576, 1024)
    pairs = pair_graph(settings.pairs, plan.predecessor, settings.symmetrize)
    first = FirstCall(matcher.model)
    pointmaps = run_matcher(matcher, random_frames(plan.num_views, W, H), pairs)
    synchronize(args.device)
    seconds = time.perf_counter() - loaded
    memory = memory_gib(args.device)
    return {"weights": "random" if absent else "real", "missing": absent, "views": plan.num_views,
            "pairs": len(pairs), "image_size": size, "pointmap": list(pointmaps[0].conf_i.shape),
            "load_seconds": round(loaded - start, 1), "match_seconds": round(seconds, 1),
            "seconds_per_pair": round(seconds / len(pairs), 4), "max_memory_gib": memory, **cpu_float32_error(first)}


def step_viewcrafter(args) -> dict:
    from lift_core.depth.calibration import relative_depth
    from lift_core.generation.base import clip_request
    from lift_core.generation.viewcrafter import ViewCrafterGenerator, load_dust3r, load_model

    preset = load_config("paper-viewcrafter")
    settings = preset.generation.viewcrafter.model_copy(update={"device": args.device})
    absent = missing("LIFT3D_VIEWCRAFTER_CKPT", "LIFT3D_VIEWCRAFTER_CODE")
    frames = 25 if settings.model != "ViewCrafter_16" else 16
    plan = plan_trajectory(preset.trajectory.model_copy(update={"frames_per_clip": frames}))
    width, height = (128, 64) if args.tiny else (1024, 576)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        if absent:
            from tests.upstream import viewcrafter_root
            from tests.viewcrafter_tiny import random_checkpoint, write_stand_in_config

            root = viewcrafter_root()
            config = write_stand_in_config(root, Path(tmp) / "config.yaml", tiny=args.tiny)
            settings = settings.model_copy(update={
                "code_dir": str(root), "config": str(config), "steps": 2 if args.tiny else settings.steps,
                "checkpoint": str(random_checkpoint(root, config, Path(tmp) / "model.ckpt"))})
            if args.tiny:       # lvdm's DDIM sampler moves its schedule to CUDA: on a CPU it stays on the model's
                import lvdm.models.samplers.ddim as ddim

                ddim.DDIMSampler.register_buffer = lambda self, name, attr: setattr(self, name, attr)
        else:
            settings = settings.model_copy(update={"code_dir": os.environ["LIFT3D_VIEWCRAFTER_CODE"],
                                                   "checkpoint": os.environ["LIFT3D_VIEWCRAFTER_CKPT"]})
        code, model = load_model(settings)
        # The anchor's cloud as the preset builds it: DUSt3R (LIFT3D_DUST3R_CKPT, or random weights of the release).
        dust3r_absent = missing("LIFT3D_DUST3R_CKPT")
        from tests.upstream import import_upstream

        import_upstream("dust3r.cloud_opt")              # a stand-in for torchvision where it does not import
        if dust3r_absent:
            from lift_core.matching.mast3r import NETWORKS, model_arguments

            _, _, large, small = PAIRWISE["dust3r"]
            torch.manual_seed(0)
            network = getattr(import_upstream("dust3r.model"), NETWORKS["dust3r"].class_name)
            dust3r_path = Path(tmp) / "dust3r_random.pth"
            constructor = small if args.tiny else large
            torch.save({"args": argparse.Namespace(model=constructor),
                        "model": network(**model_arguments(constructor, NETWORKS["dust3r"].class_name)).state_dict()},
                       dust3r_path)
        else:
            dust3r_path = Path(os.environ["LIFT3D_DUST3R_CKPT"])
        settings = settings.model_copy(update={"dust3r_checkpoint": str(dust3r_path)})
        dust3r = load_dust3r(settings)
        if dust3r_absent:
            from tests.upstream import points_onto_rays

            points_onto_rays(dust3r, focal=0.8 * width / 2)
        synchronize(args.device)
        loaded = time.perf_counter()
    anchor = photo(width, height)
    K = np.array([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]])
    generator = ViewCrafterGenerator(code, model, settings, dust3r=dust3r,
                                     in_unit=lambda z: relative_depth(z, "depth", preset.generation.depth_unit))
    if args.tiny:           # the tiny model renders at a tiny size in place of the release's
        import lift_core.generation.viewcrafter as vc

        vc.render_size = lambda _: (height, width)
        vc.points_size = lambda _: (height // 2, width // 2)
    unet, dust3r_call = FirstCall(model.model.diffusion_model), FirstCall(dust3r)
    out = generator.generate(clip_request(plan, plan.clip("right"), anchor, K, seed=42))
    synchronize(args.device)
    seconds, memory = round(time.perf_counter() - loaded, 1), memory_gib(args.device)
    return {"weights": "random" if absent else "real", "dust3r_weights": "random" if dust3r_absent else "real",
            "missing": absent + dust3r_absent, "frames": list(out.shape),
            "model": settings.model, "steps": settings.steps, "load_seconds": round(loaded - start, 1),
            "clip_seconds": seconds, "max_memory_gib": memory,
            "mean_abs_change": round(float(np.abs(out[-1].astype(int) - out[0]).mean()), 2),
            **replayed_error(unet, torch.float16),
            **{f"dust3r_{k}": v for k, v in cpu_float32_error(dust3r_call).items()}}


def step_depth(args) -> dict:
    from lift_core.depth import make_depth_estimator

    absent = missing("LIFT3D_DA2_CKPT")
    preset = load_config("paper").depth
    views = 13 if args.tiny else 241
    with tempfile.TemporaryDirectory() as tmp:
        if absent:
            from tests.upstream import import_upstream

            dpt = import_upstream("depth_anything_v2.dpt")
            torch.manual_seed(0)
            model = (dpt.DepthAnythingV2(encoder="vits", features=16, out_channels=[8, 16, 32, 32]) if args.tiny else
                     dpt.DepthAnythingV2(**DA2_VITL))
            checkpoint = Path(tmp) / "depth_anything_v2_random.pth"
            torch.save(model.state_dict(), checkpoint)
            del model
        else:
            checkpoint = Path(os.environ["LIFT3D_DA2_CKPT"])
        settings = preset.model_copy(update={"checkpoint": str(checkpoint), "device": args.device,
                                             "input_size": 70 if args.tiny else preset.input_size})
        start = time.perf_counter()
        estimator = make_depth_estimator(settings)
    synchronize(args.device)
    loaded = time.perf_counter()
    H, W = (45, 80) if args.tiny else (576, 1024)
    first = FirstCall(estimator.model)
    for frame in random_frames(views, W, H):
        out = estimator.estimate(frame)
    synchronize(args.device)
    seconds = time.perf_counter() - loaded
    memory = memory_gib(args.device)
    return {"weights": "random" if absent else "real", "missing": absent, "views": views, "map": list(out.map.shape),
            "load_seconds": round(loaded - start, 1), "seconds": round(seconds, 1),
            "seconds_per_view": round(seconds / views, 4), "max_memory_gib": memory, **cpu_float32_error(first)}


def step_training(args) -> dict:
    from lift_core.alignment import merge_point_cloud
    from lift_core.evaluation.registration import synthetic_source
    from lift_core.splatting.gaussians import from_points
    from lift_core.splatting.render import View
    from lift_core.splatting.trainer import Trainer, scene_extent

    settings = load_config("paper").training.model_copy(update={"device": args.device})
    if args.tiny:
        settings = settings.model_copy(update={"vanilla_iterations": 5, "distortion_iterations": 5, "eval_every": 5})
    trajectory = TrajectorySettings.model_validate({"preset": "small", "frames_per_clip": 4})
    plan = plan_trajectory(trajectory)
    scene = synthetic_source(0, trajectory, 32 if args.tiny else 384)
    held_out = set(range(5, plan.num_views, 10))

    def view(v: int) -> View:
        return View(torch.from_numpy(scene.images[v]).float() / 255, torch.from_numpy(scene.c2w[v]).float(),
                         torch.from_numpy(scene.K).float(), torch.from_numpy(plan.stamps[v]).float(),
                         torch.from_numpy(scene.depth[v]).float(), v == 0)

    train = [v for v in range(plan.num_views) if v not in held_out]
    voxel = (0.05 if args.tiny else 0.005) * float(np.median(scene.depth[scene.depth > 0]))
    points, colours = merge_point_cloud(scene.images[train], scene.c2w[train], scene.K, scene.depth[train],
                                        np.ones_like(scene.depth[train]), 0.5, voxel)
    trainer = Trainer(from_points(points, colours), [view(v) for v in train], settings,
                      scene_extent(scene.c2w[:, :3, 3], 0.5), eval_views=[view(v) for v in sorted(held_out)])
    start = time.perf_counter()
    gaussians, log = trainer.train(max_seconds=args.seconds)
    synchronize(args.device)
    seconds = time.perf_counter() - start
    last = log["eval"][-1] if log["eval"] else {}
    return {"device": log["device"], "views": len(train), "held_out": len(held_out), "size": list(scene.images.shape[1:3]),
            "iterations": trainer.step, "planned": settings.vanilla_iterations + settings.distortion_iterations,
            "seconds": round(seconds, 1), "iterations_per_second": round(trainer.step / seconds, 2),
            "gaussians": len(gaussians), "held_out_psnr": None if "psnr" not in last else round(last["psnr"], 2),
            "max_memory_gib": memory_gib(args.device)}


STEPS = {"motionctrl": step_motionctrl, "mast3r": step_pairwise, "dust3r": step_pairwise,
         "viewcrafter": step_viewcrafter, "depth": step_depth, "training": step_training}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("steps", nargs="+", choices=sorted(STEPS), metavar="STEP")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--tiny", action="store_true", help="tiny networks and inputs, for a CPU")
    parser.add_argument("--seconds", type=float, default=90.0, help="training: time budget")
    args = parser.parse_args()
    if args.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device: run with --device cpu --tiny on a machine without one")
    for step in args.steps:
        if args.device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        args.step = step                # the step functions read which step they run (mast3r or dust3r)
        start = time.perf_counter()
        try:
            row = {"step": step, "status": "ok", **STEPS[step](args)}
        except Exception as exc:        # one line per step, whatever went wrong: the next step still runs
            row = {"step": step, "status": "failed", "error": f"{type(exc).__name__}: {str(exc)[:500]}"}
        row["wall_seconds"] = round(time.perf_counter() - start, 1)
        print(json.dumps(row, default=lambda x: None if isinstance(x, float) and not math.isfinite(x) else str(x)),
              flush=True)


if __name__ == "__main__":
    main()
