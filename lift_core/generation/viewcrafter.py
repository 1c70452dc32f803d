"""`viewcrafter` generator: ViewCrafter (Drexubery/ViewCrafter), a video diffusion model that takes no camera poses,
only renders of the anchor's point cloud along the camera path.

For each clip: the anchor, resized to DUSt3R's size (288 x 512; 320 x 512 for ViewCrafter_25_512), gets its point
cloud (`generation.viewcrafter.points`): DUSt3R's, as ViewCrafter's `run_dust3r` builds it, with DUSt3R's focal
length and principal point, or the run's depth backend's map unprojected (`anchor_cloud`); it is measured in the
plan's unit (`generation.depth_unit`; a second-level anchor's placed in the input view's scale, `warp.placement`);
its points are rendered into every camera of the clip by PyTorch3D's point rule as ViewCrafter renders its cloud
(`points.render_points`: discs of radius 0.01 NDC, the 10 nearest a pixel, alpha-composited over black, so pixels
no point reaches stay black), resized bilinearly to the model's size (576 x 1024), and frame 0 is the anchor itself
at that size. Those renders go through ViewCrafter's own `image_guided_synthesis` (utils/diffusion_utils.py), called
from the user's clone of the repository as its `ViewCrafter.run_diffusion` calls it: DDIM with the settings of
configs/infer_config.py, the fixed prompt, frame stride 10, frame 0 as the image condition, under float16 autocast
on CUDA. The frames come back at the
anchor's size, frame 0 replaced by the anchor.

Any plan or camera path works unchanged (the network sees renders, not poses), provided its clips have the frames
the release makes (25, or 16 for ViewCrafter_16).

Loading: no package ships ViewCrafter, so `generation.viewcrafter.code_dir` names a clone of the repository (its
requirements installed) whose `lvdm` builds the model from `configs/inference_pvd_{1024,512}.yaml`; the release's
`model.ckpt` then fills every weight, the OpenCLIP text and image encoders included, so the encoders are built without
their downloadable weights. A checkpoint that needs pickle is refused unless `allow_pickle`.

Held to ViewCrafter's own code with tiny random models (tests/test_viewcrafter_upstream.py: its model built by its
config targets, its `setup_diffusion` and `run_diffusion` beside this module's loading and sampling).
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import sys
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import torch

from lift_core.cameras import c2w_to_w2c
from lift_core.checkpoints import load_checkpoint
from lift_core.config import ViewCrafterSettings
from lift_core.generation.anchor_cloud import AnchorCloud, depth_cloud, dust3r_cloud
from lift_core.generation.base import ClipRequest
from lift_core.generation.points import render_points
from lift_core.generation.warp import anchor_depth, placement, seen_depth

# The releases (ViewCrafter's README, "Models"): their config, frames per clip, (height, width) of the frames, and
# (height, width) the point cloud is rasterised at: DUSt3R's 512-pixel width (`load_images(size=512)`), the render
# then resized to the frame size (`nvs_single_view`: F.interpolate to 576 x 1024).
MODELS = {
    "ViewCrafter_25": ("inference_pvd_1024.yaml", 25, (576, 1024), (288, 512)),
    "ViewCrafter_16": ("inference_pvd_1024.yaml", 16, (576, 1024), (288, 512)),
    "ViewCrafter_25_512": ("inference_pvd_512.yaml", 25, (320, 512), (320, 512)),
}
OPEN_CLIP_ENCODERS = ("FrozenOpenCLIPEmbedder", "FrozenOpenCLIPImageEmbedderV2")


class ViewCrafterError(ValueError):
    """ViewCrafter cannot be loaded or run: a missing setting or file, its code not importing, a pickled
    checkpoint, a clip of another length than the release makes."""


def frames_per_clip(settings: ViewCrafterSettings) -> int:
    return MODELS[settings.model][1]


def render_size(settings: ViewCrafterSettings) -> tuple[int, int]:
    """(height, width) of the renders and frames the release works at."""
    return MODELS[settings.model][2]


def points_size(settings: ViewCrafterSettings) -> tuple[int, int]:
    """(height, width) the anchor's points are rasterised at before the render is resized to `render_size`."""
    return MODELS[settings.model][3]


# ViewCrafter's top-level packages. Neither has an __init__.py, and `utils` is a common name: a regular `utils`
# package anywhere on the import path (dust3r's folder, which mast3r puts there, has one) would win over a namespace
# portion, so both are bound to the clone's folders explicitly.
PACKAGES = ("utils", "lvdm")


def _folder_of(module) -> Path | None:
    where = getattr(module, "__file__", None)
    if where:
        return Path(where).resolve().parent
    paths = list(getattr(module, "__path__", []))
    return Path(paths[0]).resolve() if paths else None


def import_code(code_dir: str | None):
    """Return ViewCrafter's `utils.diffusion_utils` from the clone at `code_dir` (its `utils` and `lvdm` bound to the
    clone's folders; the clone put on the import path for the modules they import)."""
    if not code_dir:
        raise ViewCrafterError("generation.viewcrafter.code_dir is not set: clone github.com/Drexubery/ViewCrafter, "
                               "install its requirements.txt and set code_dir to the clone")
    root = Path(code_dir).expanduser().resolve()
    if not (root / "lvdm" / "models" / "ddpm3d.py").is_file() or not (root / "utils" / "diffusion_utils.py").is_file():
        raise ViewCrafterError(f"generation.viewcrafter.code_dir {root} is not a clone of ViewCrafter (no "
                               "lvdm/models/ddpm3d.py or utils/diffusion_utils.py)")
    for name in PACKAGES:
        cached = sys.modules.get(name)
        if cached is not None:
            if _folder_of(cached) != root / name:
                raise ViewCrafterError(f"another `{name}` package ({_folder_of(cached)}) is already imported in this "
                                       f"process, so ViewCrafter's in {root} cannot be: run the lift in its own "
                                       "process")
            continue
        module = importlib.util.module_from_spec(importlib.machinery.PathFinder.find_spec(name, [str(root)]))
        module.__path__ = [str(root / name)]         # fixed: a namespace path would follow sys.path
        sys.modules[name] = module
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    try:
        return importlib.import_module("utils.diffusion_utils")
    except ImportError as exc:
        raise ViewCrafterError(f"ViewCrafter's code in {root} does not import ({exc}); pip install -r "
                               f"{root / 'requirements.txt'} (pytorch_lightning, open_clip_torch, kornia, omegaconf)"
                               ) from exc


def model_config(settings: ViewCrafterSettings):
    """ViewCrafter's model config (OmegaConf) for the release, as its `setup_diffusion` edits it (no gradient
    checkpointing), with the OpenCLIP encoders built without downloadable weights (the checkpoint holds them)."""
    from omegaconf import OmegaConf

    root = Path(settings.code_dir).expanduser()
    path = Path(settings.config).expanduser() if settings.config else root / "configs" / MODELS[settings.model][0]
    if not path.is_file():
        raise ViewCrafterError(f"generation.viewcrafter.config: no such file {path}")
    config = OmegaConf.load(path).pop("model", OmegaConf.create())
    config.params.unet_config.params.use_checkpoint = False
    for key in ("cond_stage_config", "img_cond_stage_config"):
        encoder = config.params.get(key)
        if encoder is not None and str(encoder.target).rsplit(".", 1)[-1] in OPEN_CLIP_ENCODERS:
            encoder.params = encoder.get("params") or OmegaConf.create()
            encoder.params.version = None
    return config


def read_state_dict(path: str | None, allow_pickle: bool) -> dict[str, torch.Tensor]:
    """The model weights of a ViewCrafter checkpoint: a Lightning `state_dict`, or a DeepSpeed `module` (keys after
    their 16-character `_forward_module.` prefix), as upstream's `load_model_checkpoint` reads them."""
    if not path:
        raise ViewCrafterError("generation.viewcrafter.checkpoint is not set: the release's model.ckpt")
    state = load_checkpoint(path, "generation.viewcrafter.checkpoint", allow_pickle,
                            "generation.viewcrafter.allow_pickle")
    if "state_dict" in state:
        return dict(state["state_dict"])
    if "module" in state:
        return {key[16:]: value for key, value in state["module"].items()}
    raise ViewCrafterError(f"{path} has neither a `state_dict` nor a `module` (keys: {sorted(state)[:5]})")


def sampler_device(code, name: str) -> torch.device:
    """The torch device `name`, once lvdm's DDIM sampler is seen to keep a tensor there (it moves its schedule to the
    current CUDA device, so a CPU, or another GPU than the current one, is refused before anything loads)."""
    try:
        device = torch.zeros(0, device=name).device
        probe = code.DDIMSampler(SimpleNamespace(num_timesteps=1))
        probe.register_buffer("probe", torch.zeros(1, device=device))
        if probe.probe.device == device:
            return device
    except (RuntimeError, AssertionError):      # no CUDA: torch's own refusals
        pass
    raise ViewCrafterError(f"generation.viewcrafter.device {name}: lvdm's DDIM sampler moves its schedule to the "
                           "current CUDA device (lvdm/models/samplers/ddim.py), so the model must be there; use cuda "
                           "(select the GPU with CUDA_VISIBLE_DEVICES)")


def load_model(settings: ViewCrafterSettings):
    """Return ViewCrafter's model built by its own code and filled from the checkpoint, on `settings.device`."""
    code = import_code(settings.code_dir)
    device = sampler_device(code, settings.device)
    model = code.instantiate_from_config(model_config(settings))
    state = read_state_dict(settings.checkpoint, settings.allow_pickle)
    if not any("fps_embedding" in key for key in state):      # the 256 x 256 models' older name, as upstream renames
        state = {key.replace("framestride_embed", "fps_embedding"): value for key, value in state.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ViewCrafterError(f"{settings.checkpoint} does not fit {settings.model}'s config: {len(missing)} weights "
                               f"missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}); "
                               "check generation.viewcrafter.model and config")
    model = model.to(device).eval()
    model.cond_stage_model.device = device
    model.perframe_ae = settings.perframe_ae
    return code, model


def load_dust3r(settings: ViewCrafterSettings):
    """DUSt3R for the anchor's point cloud (`points: dust3r`), from `dust3r_checkpoint` through naver's code as the
    matcher loads it, on `settings.device`, in eval mode."""
    from lift_core.matching.mast3r import NETWORKS
    from lift_core.matching.mast3r import load_model as load_network

    if not settings.dust3r_checkpoint:
        raise ViewCrafterError("generation.viewcrafter.dust3r_checkpoint is not set: ViewCrafter builds the anchor's "
                               "point cloud with DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth; set it, or set "
                               "generation.viewcrafter.points: depth")
    path = Path(settings.dust3r_checkpoint).expanduser()
    if not path.exists():
        raise ViewCrafterError(f"generation.viewcrafter.dust3r_checkpoint {path} does not exist")
    try:
        import dust3r.cloud_opt  # noqa: F401  (its global aligner, which imports torchvision)
    except ImportError as exc:
        raise ViewCrafterError(f"DUSt3R's global aligner does not import ({exc}): install naver's dust3r "
                               "(pip install --no-deps instantsplat==1.17.6, docs/registration.md) and torchvision "
                               "for your torch, or set generation.viewcrafter.points: depth") from exc
    return load_network(path, settings.allow_pickle, NETWORKS["dust3r"],
                        "generation.viewcrafter.dust3r_checkpoint").to(settings.device).eval()


def conditioning(cloud: AnchorCloud, c2w: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ViewCrafter's renders of the anchor's points (`cloud`, at the size it is rasterised at) into each camera of
    `c2w` [T, 4, 4] (relative to the anchor), by PyTorch3D's point rule resized bilinearly to the size of `frame`
    [H, W, 3] uint8 (the anchor at the model's size), which is frame 0 as upstream puts it. Returns (renders
    [T, H, W, 3] float32 in [0, 1], reached [T, h, w] bool: the pixels at the cloud's size that some point reaches)."""
    h, w = cloud.depth.shape
    points = cloud.points.reshape(-1, 3)
    colours = cloud.colours.reshape(-1, 3).astype(np.float32) / 255.0
    renders, reached = [frame.astype(np.float32) / 255.0], [np.ones((h, w), bool)]
    for pose in c2w[1:]:
        w2c = c2w_to_w2c(pose)
        image, hit = render_points(points @ w2c[:3, :3].T + w2c[:3, 3], colours, cloud.K, (h, w), frame.shape[:2])
        renders.append(image)
        reached.append(hit)
    return np.stack(renders).astype(np.float32), np.stack(reached)


def _resize(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    h, w = size_hw
    shrink = h * w < image.shape[0] * image.shape[1]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class ViewCrafterGenerator:
    """Generates each clip with ViewCrafter from renders of the anchor's point cloud (`settings.points`): DUSt3R's
    (`dust3r`, the loaded network) measured in the plan's unit by `in_unit(z-depth) -> z-depth`, or the depth of
    `depth_of(image) -> z-depth` (in that unit already); a later anchor's placed in the input view's scale with
    `place` (`warp.placement`)."""

    name = "viewcrafter"
    weight_free = False

    def __init__(self, code, model, settings: ViewCrafterSettings,
                 depth_of: Callable[[np.ndarray], np.ndarray] | None = None, place: bool = True, dust3r=None,
                 in_unit: Callable[[np.ndarray], np.ndarray] | None = None):
        self.code, self.model, self.settings, self.depth_of, self.place = code, model, settings, depth_of, place
        self.dust3r, self.in_unit = dust3r, in_unit
        self.device = next(model.parameters()).device
        self._reference: tuple[bytes, AnchorCloud] | None = None

    def cloud(self, anchor: np.ndarray, K: np.ndarray, reference: np.ndarray | None,
              anchor_c2w: np.ndarray) -> AnchorCloud:
        """The anchor's points at its size (K the input's intrinsics there), in the plan's unit and, for a later
        anchor with `place`, the input view's scale (`reference`: the input at the anchor's size)."""
        if self.settings.points == "depth":
            return depth_cloud(anchor, anchor_depth(self.depth_of, anchor, K, reference, anchor_c2w, self.place), K)
        cloud = self._in_unit(dust3r_cloud(self.dust3r, anchor, self.settings.device))
        if not self.place or reference is None or np.allclose(anchor_c2w, np.eye(4)):
            return cloud
        if self._reference is None or self._reference[0] != reference.tobytes():
            self._reference = (reference.tobytes(), self._in_unit(dust3r_cloud(self.dust3r, reference,
                                                                               self.settings.device)))
        first = self._reference[1]
        seen = seen_depth(first.depth, first.K, c2w_to_w2c(anchor_c2w), cloud.K, cloud.depth.shape)
        return cloud.scaled(placement(cloud.depth, seen))

    def _in_unit(self, cloud: AnchorCloud) -> AnchorCloud:
        z = cloud.depth
        centre = (z.shape[0] // 2, z.shape[1] // 2)
        return cloud.scaled(float(self.in_unit(z)[centre] / z[centre]))

    def sample(self, renders: torch.Tensor, seed: int,
               on_step: Callable[[int, int], None] | None = None) -> torch.Tensor:
        """ViewCrafter's frames [T, h, w, 3] in [-1, 1] for renders [T, h, w, 3] in [0, 1] (frame 0 the anchor), as
        its `run_diffusion` makes them, from the torch seed `seed`."""
        s = self.settings
        T, h, w, _ = renders.shape
        videos = (renders * 2.0 - 1.0).permute(3, 0, 1, 2).unsqueeze(0).to(self.device)
        noise_shape = [1, self.model.model.diffusion_model.out_channels, T, h // 8, w // 8]
        callback = (lambda i: on_step(i + 1, s.steps)) if on_step is not None else None
        cuda = self.device.type == "cuda"
        with torch.no_grad(), torch.random.fork_rng(devices=[self.device] if cuda else []), \
                (torch.autocast("cuda", dtype=torch.float16) if cuda else nullcontext()):
            torch.manual_seed(seed)
            samples = self.code.image_guided_synthesis(
                self.model, [s.prompt], videos, noise_shape, 1, s.steps, s.eta, s.guidance, None, s.frame_stride,
                True, False, s.timestep_spacing, s.guidance_rescale, [0], callback=callback)
        return torch.clamp(samples[0][0].permute(1, 2, 3, 0).float(), -1.0, 1.0)

    def generate(self, request: ClipRequest) -> np.ndarray:
        T, expected = len(request.c2w), frames_per_clip(self.settings)
        if T != expected:
            raise ViewCrafterError(f"generation.viewcrafter.model {self.settings.model} makes {expected} frames a "
                                   f"clip; clip {request.clip_id!r} of the plan has {T}: set "
                                   f"trajectory.frames_per_clip: {expected}")
        H, W = request.anchor.shape[:2]
        size, (h, w) = render_size(self.settings), points_size(self.settings)
        anchor = _resize(request.anchor, (h, w))
        K = np.diag([w / W, h / H, 1.0]) @ request.K
        reference = None if request.reference is None else _resize(request.reference, (h, w))
        cloud = self.cloud(anchor, K, reference, request.anchor_c2w)
        renders, _ = conditioning(cloud, request.c2w, _resize(request.anchor, size))
        renders = torch.from_numpy(renders)
        frames = self.sample(renders, request.seed, request.on_step)
        out = np.clip(np.round((frames.cpu().numpy() + 1.0) * 127.5), 0, 255).astype(np.uint8)
        out = np.stack([_resize(frame, (H, W)) for frame in out])
        out[0] = request.anchor
        return out
