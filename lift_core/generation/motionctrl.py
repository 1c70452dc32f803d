"""`motionctrl` generator: MotionCtrl on Stable Video Diffusion through diffusers' StableVideoDiffusionPipeline.

MotionCtrl's Camera Motion Control Module adds, to every temporal transformer block of the SVD UNet, a
`cc_projection = Linear(C + 12, C)` applied after the temporal self-attention (attn1) and before norm2/attn2, to the
concatenation of the hidden state and the camera pose RT of each frame (`motionctrl_rt`). The poses are repeated for
classifier-free guidance. What reaches the UNet follows MotionCtrl's own inference script (main/inference/
motionctrl_cmcm.py, TencentARC/MotionCtrl, branch svd): get_RT's rows (the middle window of a 16-pose camera file
for shorter clips), the fps_id, the anchor resized to a multiple of 64 (never cropped, so the frames resized back keep
its geometry), sampling under float16 autocast with float32 weights on CUDA, and a float32 VAE decoding `decode_chunk`
frames at a time.

Loading: the base SVD components (VAE, image encoder, scheduler, feature extractor, UNet) from a local diffusers folder,
plus either the official `motionctrl_svd.ckpt` (sgm key layout, the `state_dict` of a full DiffusionEngine; its UNet
under `model.diffusion_model.` is converted to diffusers names on load) or a ready diffusers-format MotionCtrl UNet
folder. Checkpoints load with `weights_only=True`; a pickled one is refused unless `allow_pickle` is set. Weights
without camera control (a plain SVD UNet) are refused, never run as plain SVD.

Held to MotionCtrl's own code with tiny random models (tests/test_motionctrl_upstream.py: its VideoUNet, sampler and
get_RT) and at the published sizes on the meta device (tests/test_checkpoint_layouts.py); the real-weights run is
tests/gpu/.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lift_core.cameras import c2w_to_w2c
from lift_core.checkpoints import load_checkpoint
from lift_core.config import MotionCtrlSettings
from lift_core.generation.base import ClipRequest

RT_TRANSLATION_SCALE = np.array([3.0, 1.0, 4.0])
# Frame 0 of MotionCtrl's camera files (examples/camera_poses/test_camera_Round-RI_90.json and the other orbits) is the
# world-to-camera [I | (0, 0, 1.7)]. Its translations are scaled in that frame before the poses are made relative, so
# an orbit's relative translation depends on where frame 0 sits; the planner's poses are re-anchored there first.
RT_FRAME0_TRANSLATION = np.array([0.0, 0.0, 1.7])
# MotionCtrl's camera files hold 16 poses; for a clip of T < 16 frames its get_RT takes the middle T of them
# (`half = (16 - T) // 2; pose[half:half + T]`) before scaling.
CAMERA_FILE_FRAMES = 16
SGM_UNET_PREFIX = "model.diffusion_model."
SIZE_MULTIPLE = 64          # MotionCtrl rounds the conditioning image down to multiples of 64 (its latent grid)


class MotionCtrlError(ValueError):
    """MotionCtrl cannot be loaded or run: missing files, a pickled checkpoint, keys that do not convert."""


def motionctrl_rt(c2w: np.ndarray, speed: float) -> np.ndarray:
    """Return the camera input [T, 12] float32 MotionCtrl's UNet takes for a clip's c2w [T, 4, 4] (OpenCV, relative to
    the clip's anchor).

    As MotionCtrl's `get_RT` on a 16-pose camera file: the clip is frames h..h+T-1 of a path that starts at
    [I | RT_FRAME0_TRANSLATION] (world-to-camera), where h = (16 - T) // 2 for T < 16 (get_RT's middle window) and 0
    otherwise, and the h frames before the clip move by its first step each (the planned clips move uniformly, so
    this is exactly the published file). The path's translation column is multiplied by [3, 1, 4] * speed, then the
    clip's poses are made relative to its frame 0 (R_rel = R_k R_0^T, t_rel = t_k - R_rel t_0) and flattened
    row-major. Pure translations depend on neither the window nor frame 0's placement; orbits do.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    lead_in = (CAMERA_FILE_FRAMES - len(c2w)) // 2 if len(c2w) < CAMERA_FILE_FRAMES else 0
    path = np.linalg.matrix_power(c2w[1], lead_in) @ c2w      # the clip's c2w relative to the path's frame 0
    w2c = c2w_to_w2c(path)
    R = w2c[:, :3, :3]
    t_file = (w2c[:, :3, 3] + R @ RT_FRAME0_TRANSLATION) * RT_TRANSLATION_SCALE * speed
    R_rel = R @ R[0].T
    t_rel = t_file - R_rel @ t_file[0]
    return np.concatenate([R_rel, t_rel[:, :, None]], axis=2).reshape(-1, 12).astype(np.float32)


def generation_size(anchor_hw: tuple[int, int], settings: MotionCtrlSettings) -> tuple[int, int]:
    """Return the (width, height) MotionCtrl generates at for an anchor of (H, W): the settings' size, or the anchor's
    rounded down to multiples of 64 (MotionCtrl's own rule). Raise MotionCtrlError when an explicit size has another
    aspect ratio than the anchor (beyond 2 %)."""
    H, W = anchor_hw
    if settings.width is None or settings.height is None:
        if settings.width is not None or settings.height is not None:
            raise MotionCtrlError("set both generation.motionctrl.width and height, or neither (null: the anchor's "
                                  "size rounded down to multiples of 64)")
        w, h = W - W % SIZE_MULTIPLE, H - H % SIZE_MULTIPLE
        if min(w, h) == 0:
            raise MotionCtrlError(f"the frames are {W}x{H}: MotionCtrl needs at least 64 pixels a side; raise "
                                  "input.width and input.height")
        return w, h
    w, h = settings.width, settings.height
    if abs((w / h) / (W / H) - 1.0) > 0.02:
        raise MotionCtrlError(f"generation.motionctrl.width x height = {w}x{h} has another aspect ratio than the "
                              f"frames ({W}x{H}): MotionCtrl would see them squashed; set both to null (the frames' "
                              "size rounded to multiples of 64) or to a size of the same aspect")
    return w, h


def conditioning_image(anchor: np.ndarray, settings: MotionCtrlSettings):
    """Return the anchor [H, W, 3] uint8 as the PIL image MotionCtrl conditions on, at `generation_size`.

    Only whole-image resizes, never a crop, so that the generated frames resized back to the anchor's size keep its
    geometry (its K): with an explicit size, a bilinear resize to it (MotionCtrl's `--transform` resize; the aspect is
    within 2 %, so its centre crop would cut at most that); with null sizes, MotionCtrl's own bicubic resize to the
    multiples of 64 below the anchor's size.
    """
    from PIL import Image

    width, height = generation_size(anchor.shape[:2], settings)
    image = Image.fromarray(anchor)
    if image.size == (width, height):
        return image
    return image.resize((width, height), Image.BILINEAR if settings.width is not None else Image.BICUBIC)


# --- the Camera Motion Control Module ---------------------------------------------------------------------------

class _CameraPoses:
    """Holds the RT [B, T, 12] of the current call, shared by every controlled block of one UNet."""

    rt: torch.Tensor | None = None


def _temporal_block_class():
    from diffusers.models.attention import TemporalBasicTransformerBlock, _chunked_feed_forward

    class MotionCtrlTemporalBlock(TemporalBasicTransformerBlock):
        """diffusers' temporal block with MotionCtrl's cc_projection after the temporal self-attention."""

        def forward(self, hidden_states, num_frames, encoder_hidden_states=None):
            batch_frames, seq_length, channels = hidden_states.shape
            batch_size = batch_frames // num_frames
            x = hidden_states[None, :].reshape(batch_size, num_frames, seq_length, channels)
            x = x.permute(0, 2, 1, 3).reshape(batch_size * seq_length, num_frames, channels)
            residual = x
            x = self.norm_in(x)
            x = _chunked_feed_forward(self.ff_in, x, self._chunk_dim, self._chunk_size) if self._chunk_size \
                else self.ff_in(x)
            if self.is_res:
                x = x + residual
            x = self.attn1(self.norm1(x), encoder_hidden_states=None) + x
            rt = self._camera.rt
            if rt is None:
                raise MotionCtrlError("MotionCtrl blocks ran without camera poses; call through MotionCtrlGenerator")
            rt = rt.to(x.dtype)
            if rt.shape[0] != batch_size:                       # classifier-free guidance doubles the batch
                rt = rt.repeat(batch_size // rt.shape[0], 1, 1)
            rt = rt[:, None].expand(batch_size, seq_length, num_frames, 12).reshape(-1, num_frames, 12)
            x = self.cc_projection(torch.cat([x, rt], dim=-1))
            if self.attn2 is not None:
                x = self.attn2(self.norm2(x), encoder_hidden_states=encoder_hidden_states) + x
            ff = _chunked_feed_forward(self.ff, self.norm3(x), self._chunk_dim, self._chunk_size) if self._chunk_size \
                else self.ff(self.norm3(x))
            x = ff + x if self.is_res else ff
            x = x[None, :].reshape(batch_size, seq_length, num_frames, channels).permute(0, 2, 1, 3)
            return x.reshape(batch_size * num_frames, seq_length, channels)

    return TemporalBasicTransformerBlock, MotionCtrlTemporalBlock


def add_camera_control(unet) -> int:
    """Give every temporal transformer block of `unet` a cc_projection (identity-initialised, so the UNet is unchanged
    until weights are loaded); return how many blocks were controlled."""
    base, controlled = _temporal_block_class()
    camera = _CameraPoses()
    unet._motionctrl_camera = camera
    count = 0
    for module in unet.modules():
        if isinstance(module, base) and not isinstance(module, controlled):
            dim = module.norm1.normalized_shape[0]
            projection = torch.nn.Linear(dim + 12, dim)
            with torch.no_grad():
                projection.weight.zero_()
                projection.weight[:, :dim] = torch.eye(dim)
                projection.bias.zero_()
            module.cc_projection = projection.to(next(module.parameters()).dtype)
            module.__class__ = controlled
            module._camera = camera
            count += 1
    return count


# --- sgm (generative-models) <-> diffusers UNet key names ---------------------------------------------------------

_RESNET = {"spatial_res_block.norm1": "in_layers.0", "spatial_res_block.conv1": "in_layers.2",
           "spatial_res_block.time_emb_proj": "emb_layers.1", "spatial_res_block.norm2": "out_layers.0",
           "spatial_res_block.conv2": "out_layers.3", "spatial_res_block.conv_shortcut": "skip_connection",
           "temporal_res_block.norm1": "time_stack.in_layers.0", "temporal_res_block.conv1": "time_stack.in_layers.2",
           "temporal_res_block.time_emb_proj": "time_stack.emb_layers.1",
           "temporal_res_block.norm2": "time_stack.out_layers.0", "temporal_res_block.conv2": "time_stack.out_layers.3",
           "time_mixer": "time_mixer"}
_TRANSFORMER = {"temporal_transformer_blocks": "time_stack", "time_pos_embed.linear_1": "time_pos_embed.0",
                "time_pos_embed.linear_2": "time_pos_embed.2"}
_TOP = {"conv_in": "input_blocks.0.0", "time_embedding.linear_1": "time_embed.0",
        "time_embedding.linear_2": "time_embed.2", "add_embedding.linear_1": "label_emb.0.0",
        "add_embedding.linear_2": "label_emb.0.2", "conv_norm_out": "out.0", "conv_out": "out.2"}


def _rename(rest: str, table: dict[str, str]) -> str:
    for old, new in table.items():
        if rest == old or rest.startswith(old + "."):
            return new + rest[len(old):]
    return rest


def diffusers_to_sgm_key(key: str, layers_per_block: int, up_has_attention: list[bool]) -> str:
    """Return the sgm VideoUNet name (without `model.diffusion_model.`) of a diffusers UNetSpatioTemporal key."""
    L = layers_per_block
    for old, new in _TOP.items():
        if key.startswith(old + "."):
            return new + key[len(old):]
    m = re.match(r"down_blocks\.(\d+)\.(resnets|attentions)\.(\d+)\.(.*)", key)
    if m:
        i, kind, j, rest = int(m[1]), m[2], int(m[3]), m[4]
        n = 1 + i * (L + 1) + j
        return f"input_blocks.{n}.0.{_rename(rest, _RESNET)}" if kind == "resnets" \
            else f"input_blocks.{n}.1.{_rename(rest, _TRANSFORMER)}"
    m = re.match(r"down_blocks\.(\d+)\.downsamplers\.0\.conv\.(.*)", key)
    if m:
        return f"input_blocks.{1 + int(m[1]) * (L + 1) + L}.0.op.{m[2]}"
    m = re.match(r"mid_block\.(resnets|attentions)\.(\d+)\.(.*)", key)
    if m:
        index = {("resnets", 0): 0, ("attentions", 0): 1, ("resnets", 1): 2}[(m[1], int(m[2]))]
        table = _RESNET if m[1] == "resnets" else _TRANSFORMER
        return f"middle_block.{index}.{_rename(m[3], table)}"
    m = re.match(r"up_blocks\.(\d+)\.(resnets|attentions)\.(\d+)\.(.*)", key)
    if m:
        i, kind, j, rest = int(m[1]), m[2], int(m[3]), m[4]
        n = i * (L + 1) + j
        return f"output_blocks.{n}.0.{_rename(rest, _RESNET)}" if kind == "resnets" \
            else f"output_blocks.{n}.1.{_rename(rest, _TRANSFORMER)}"
    m = re.match(r"up_blocks\.(\d+)\.upsamplers\.0\.conv\.(.*)", key)
    if m:
        i = int(m[1])
        return f"output_blocks.{i * (L + 1) + L}.{2 if up_has_attention[i] else 1}.conv.{m[2]}"
    raise MotionCtrlError(f"no sgm name known for diffusers key {key!r}")


def _sgm_names(unet) -> dict[str, str]:
    """Return {sgm name: diffusers name} for every parameter and buffer of `unet`."""
    L = unet.config.layers_per_block
    L = L[0] if isinstance(L, (list, tuple)) else L
    up_attn = [hasattr(block, "attentions") for block in unet.up_blocks]
    return {diffusers_to_sgm_key(k, L, up_attn): k for k in unet.state_dict()}


def diffusers_to_sgm(unet) -> dict[str, torch.Tensor]:
    """Return `unet`'s weights under sgm names with the DiffusionEngine prefix (what motionctrl_svd.ckpt holds)."""
    names = _sgm_names(unet)
    state = unet.state_dict()
    return {SGM_UNET_PREFIX + sgm: state[d].clone() for sgm, d in names.items()}


def _missing_camera_control(names: list[str], source: str) -> MotionCtrlError | None:
    """The error for weights that lack cc_projection keys (a plain SVD UNet), or None when they have all of them."""
    missing = sorted(k for k in names if ".cc_projection." in k)
    if not missing:
        return None
    return MotionCtrlError(f"{source} has no camera-control weights for {len(missing)} cc_projection keys "
                           f"({missing[:4]}{' ...' if len(missing) > 4 else ''}): it is a plain SVD UNet, not "
                           "MotionCtrl's; point generation.motionctrl.checkpoint at motionctrl_svd.ckpt")


def sgm_to_diffusers(state_dict: dict[str, torch.Tensor], unet, source: str = "the MotionCtrl checkpoint"
                     ) -> dict[str, torch.Tensor]:
    """Convert a DiffusionEngine state dict's UNet (`model.diffusion_model.*`) to `unet`'s diffusers names.

    Other entries (first_stage_model, conditioner, ...) are ignored: those components come from the base SVD folder.
    Raises MotionCtrlError naming missing camera-control keys, or else unknown UNet keys and missing ones.
    """
    names = _sgm_names(unet)
    sgm = {k[len(SGM_UNET_PREFIX):]: v for k, v in state_dict.items() if k.startswith(SGM_UNET_PREFIX)}
    unknown = sorted(set(sgm) - set(names))
    missing = sorted(set(names) - set(sgm))
    no_control = _missing_camera_control(missing, source)
    if no_control is not None:
        raise no_control
    if unknown or missing:
        raise MotionCtrlError(
            f"{source} does not fit this UNet: "
            + (f"unknown keys {unknown[:8]}{' ...' if len(unknown) > 8 else ''} " if unknown else "")
            + (f"missing keys {missing[:8]}{' ...' if len(missing) > 8 else ''}" if missing else "")
        )
    return {names[k]: v for k, v in sgm.items()}


def load_state_dict(path: Path, allow_pickle: bool) -> dict[str, torch.Tensor]:
    """Load a checkpoint's tensors without pickle (safetensors or `torch.load(weights_only=True)`); a pickled one only
    with `allow_pickle`. A DiffusionEngine checkpoint's `state_dict` entry is unwrapped."""
    data = load_checkpoint(path, "generation.motionctrl.checkpoint", allow_pickle, "generation.motionctrl.allow_pickle")
    return data.get("state_dict", data) if isinstance(data, dict) else data


@dataclass(frozen=True)
class Precision:
    """How MotionCtrl's networks run: the dtype the weights load in, and the dtype the UNet runs under
    `torch.autocast` (None: no autocast). The VAE always runs outside autocast, in its weights' dtype."""

    weights: torch.dtype
    autocast: torch.dtype | None = None


def precision_of(settings: MotionCtrlSettings) -> Precision:
    """Return the precision `settings.dtype` chooses on `settings.device`.

    `auto` on CUDA is MotionCtrl's own: float32 weights, the UNet under float16 autocast and the VAE decoding in float32
    (main/inference/motionctrl_cmcm.py samples under `torch.autocast("cuda")`; its config sets
    `disable_first_stage_autocast`). `auto` elsewhere is float32 throughout. `float16` loads half-precision weights
    (half the memory; docs/generation.md), `float32` runs everything in float32.
    """
    if settings.dtype == "auto":
        on_cuda = torch.device(settings.device).type == "cuda"
        return Precision(torch.float32, torch.float16 if on_cuda else None)
    return Precision(getattr(torch, settings.dtype))


def _has_fp16_variant(folder: Path) -> bool:
    """True when every weight file under `folder` has an `.fp16.` sibling (diffusers' `variant="fp16"` layout)."""
    weights = [p for p in folder.rglob("*") if p.suffix in (".safetensors", ".bin") and ".fp16." not in p.name]
    variants = {p.name.replace(".fp16.", ".") for p in folder.rglob("*.fp16.*")}
    return bool(variants) and all(p.name in variants for p in weights)


def load_pipeline(settings: MotionCtrlSettings):
    """Return a StableVideoDiffusionPipeline with camera control, from local files only (see module docstring)."""
    try:
        from diffusers import StableVideoDiffusionPipeline, UNetSpatioTemporalConditionModel
    except ImportError:
        raise MotionCtrlError("the motionctrl backend needs the `models` extra: pip install -e '.[models]'") from None
    if not settings.base_dir:
        raise MotionCtrlError("generation.motionctrl.base_dir is not set; point it at a local diffusers folder of "
                              "stable-video-diffusion-img2vid (the base SVD that MotionCtrl was trained on)")
    base = Path(settings.base_dir).expanduser()
    if not (base / "model_index.json").is_file():
        raise MotionCtrlError(f"{base} is not a diffusers pipeline folder (no model_index.json); set "
                              "generation.motionctrl.base_dir to the SVD folder")
    dtype = precision_of(settings).weights
    variant = "fp16" if dtype == torch.float16 and _has_fp16_variant(base) else None
    pipe = StableVideoDiffusionPipeline.from_pretrained(str(base), local_files_only=True, torch_dtype=dtype,
                                                        variant=variant)
    if settings.unet_dir:
        unet_dir = Path(settings.unet_dir).expanduser()
        if not unet_dir.is_dir():
            raise MotionCtrlError(f"generation.motionctrl.unet_dir {unet_dir} does not exist")
        pipe.unet = UNetSpatioTemporalConditionModel.from_pretrained(str(unet_dir), local_files_only=True,
                                                                     torch_dtype=dtype)
        add_camera_control(pipe.unet)
        projection_file = unet_dir / "cc_projection.safetensors"
        projections = load_state_dict(projection_file, False) if projection_file.is_file() else {}
        missing, unexpected = pipe.unet.load_state_dict(projections, strict=False)
        no_control = _missing_camera_control(missing, str(projection_file))
        if no_control is not None:
            raise no_control
        if unexpected:
            raise MotionCtrlError(f"{projection_file}: unknown keys {unexpected[:8]}")
    else:
        if not settings.checkpoint:
            raise MotionCtrlError("set generation.motionctrl.checkpoint (motionctrl_svd.ckpt) or unet_dir")
        ckpt = Path(settings.checkpoint).expanduser()
        if not ckpt.is_file():
            raise MotionCtrlError(f"MotionCtrl checkpoint {ckpt} does not exist; put motionctrl_svd.ckpt there or "
                                  "change generation.motionctrl.checkpoint")
        add_camera_control(pipe.unet)
        pipe.unet.load_state_dict(sgm_to_diffusers(load_state_dict(ckpt, settings.allow_pickle), pipe.unet, str(ckpt)))
    return pipe.to(settings.device)


def save_unet(pipe, folder: str | Path) -> None:
    """Save a MotionCtrl UNet as a diffusers folder plus `cc_projection.safetensors` (loadable with `unet_dir`)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    controlled = {k: v for k, v in pipe.unet.state_dict().items() if ".cc_projection." in k}
    plain = type(pipe.unet).from_config(pipe.unet.config)
    plain.load_state_dict({k: v for k, v in pipe.unet.state_dict().items() if ".cc_projection." not in k})
    plain.save_pretrained(str(folder))
    save_file({k: v.contiguous() for k, v in controlled.items()}, str(folder / "cc_projection.safetensors"))


@contextmanager
def _unet_under_autocast(unet, device_type: str, dtype: torch.dtype | None):
    """Within the block, `unet` runs under `torch.autocast(device_type, dtype)` and returns float32, as in MotionCtrl's
    sampler, whose latents stay float32 (diffusers' scheduler would otherwise keep its output's half precision)."""
    if dtype is None:
        yield
        return
    forward = unet.forward

    def autocast_forward(*args, **kwargs):          # diffusers' pipeline calls it with return_dict=False: a tuple
        with torch.autocast(device_type, dtype=dtype):
            out = forward(*args, **kwargs)
        return tuple(x.float() for x in out)

    unet.forward = autocast_forward
    try:
        yield
    finally:
        del unet.forward              # the class's forward again


class MotionCtrlGenerator:
    """Generates a clip with MotionCtrl-SVD: the anchor as the conditioning image, the clip's poses as RT."""

    name = "motionctrl"
    weight_free = False

    def __init__(self, pipeline, settings: MotionCtrlSettings):
        if not hasattr(pipeline.unet, "_motionctrl_camera"):
            raise MotionCtrlError("the pipeline's UNet has no camera control; load it with load_pipeline()")
        self.pipe = pipeline
        self.settings = settings
        self.precision = precision_of(settings)

    def sample(self, image, rt: torch.Tensor, seed: int, latents: torch.Tensor | None = None,
               on_step: Callable[[int, int], None] | None = None) -> torch.Tensor:
        """Return the denoised latents [1, T, 4, h / 8, w / 8] float32 for the conditioning PIL `image` (w x h) and the
        camera rows `rt` [1, T, 12]: diffusers' SVD sampling (EDM sigmas, Euler steps, guidance linear across frames),
        which is MotionCtrl's EulerEDMSampler with LinearPredictionGuider (tests/test_motionctrl_upstream.py). The
        initial noise is drawn from `seed` unless `latents` gives it (unscaled, [1, T, 4, h / 8, w / 8])."""
        s = self.settings
        camera = self.pipe.unet._motionctrl_camera
        camera.rt = rt.to(s.device)

        def step_end(pipe, step, timestep, tensors):
            on_step(step + 1, s.steps)
            return tensors

        try:
            with _unet_under_autocast(self.pipe.unet, torch.device(s.device).type, self.precision.autocast):
                return self.pipe(
                    image, height=image.height, width=image.width, num_frames=rt.shape[1],
                    num_inference_steps=s.steps, min_guidance_scale=s.min_guidance, max_guidance_scale=s.max_guidance,
                    fps=s.fps + 1, motion_bucket_id=s.motion_bucket_id, noise_aug_strength=s.cond_aug,
                    generator=torch.Generator(device="cpu").manual_seed(seed), latents=latents, output_type="latent",
                    callback_on_step_end=step_end if on_step is not None else None,
                ).frames.float()
        finally:
            camera.rt = None

    def decode(self, latents: torch.Tensor) -> np.ndarray:
        """Return the frames [T, h, w, 3] uint8 of latents [1, T, 4, h / 8, w / 8]: the VAE, outside autocast and in
        its weights' dtype, decodes `decode_chunk` frames at a time (MotionCtrl's `decoding_t`)."""
        vae = self.pipe.vae
        with torch.autocast(torch.device(self.settings.device).type, enabled=False), torch.no_grad():
            video = self.pipe.decode_latents(latents.to(vae.dtype), latents.shape[1], self.settings.decode_chunk)
        frames = ((video[0].permute(1, 2, 3, 0).float() + 1.0) / 2.0).clamp(0.0, 1.0)
        return torch.round(frames * 255.0).to(torch.uint8).cpu().numpy()

    def generate(self, request: ClipRequest) -> np.ndarray:
        H, W = request.anchor.shape[:2]
        image = conditioning_image(request.anchor, self.settings)
        rt = torch.from_numpy(motionctrl_rt(request.c2w, self.settings.speed))[None]
        frames = self.decode(self.sample(image, rt, request.seed, on_step=request.on_step))
        out = [request.anchor]
        for frame in frames[1:]:              # back to the anchor's size: a whole-frame resize keeps its geometry
            shrink = frame.shape[1] > W
            out.append(cv2.resize(frame, (W, H), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC))
        return np.stack(out)
